"""Optional captions from a language model: a client for an OpenAI-compatible chat endpoint.

For users who run a language (or vision-language) model behind an OpenAI-style server (vLLM,
llama.cpp's server, Ollama, LM Studio, the OpenAI API itself). The motion is not sent as frames:
`motion_summary` turns the kinematic captioner's segments and a few whole-clip numbers into a compact
text (times, actions, sides, speeds, distance, turning, height changes, plus the rule-based draft
caption), and the model is asked to rewrite it as one or two natural HumanML3D-style sentences. So a
text-only model suffices, and the model can only rephrase what the kinematics found.

The request follows the OpenAI chat-completions schema (POST `{url}/v1/chat/completions` with
`model`, `messages` = [system, user], `temperature`, `max_tokens`; the answer is
`choices[0].message.content`), sent with the standard library only (urllib, json). Nothing is sent
unless the config is enabled and names a URL and a model: `LLMCaptionConfig()` is off, and calling
it raises. An API key, when the server needs one, is read from the environment variable
`api_key_env` at call time and never stored in the config. Every failure (HTTP error status,
connection error, timeout, a body that is not the expected JSON) raises `LLMCaptionError`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import urllib.error
import urllib.request

import numpy as np

from jaxschur.human import captioner as _cap
from jaxschur.human.skeleton import HumanClip

SYSTEM_PROMPT = (
    "You write captions for human motion clips in the style of the HumanML3D dataset: third person, "
    "present tense, starting with 'A person', one or two sentences, actions in the order they happen, "
    "joined with 'then' or 'while'. You are given a kinematic summary of the clip measured from its "
    "joint trajectories. Describe only what the summary supports: keep every action, side (left / "
    "right) and direction it states, add no objects, emotions or intentions, and do not mention "
    "numbers, frames or the summary itself. Answer with the caption only."
)


class LLMCaptionError(RuntimeError):
    """The language-model caption could not be obtained (disabled, HTTP error, timeout, bad reply)."""


@dataclasses.dataclass(frozen=True)
class LLMCaptionConfig:
    url: str = ""  # server root, e.g. "http://127.0.0.1:8000" (a trailing "/v1" is accepted)
    model: str = ""  # model name as the server knows it
    api_key_env: str = "OPENAI_API_KEY"  # environment variable holding the bearer token, if any
    timeout: float = 30.0  # seconds for the whole request
    enabled: bool = False
    temperature: float = 0.2
    max_tokens: int = 120


def endpoint(cfg: LLMCaptionConfig) -> str:
    """The chat-completions URL for the configured server root."""
    root = cfg.url.rstrip("/")
    if root.endswith("/chat/completions"):
        return root
    return (root if root.endswith("/v1") else root + "/v1") + "/chat/completions"


def motion_summary(clip_or_result, cfg: _cap.CaptionerConfig | None = None) -> str:
    """A compact textual description of a clip's motion for a text-only language model.

    Accepts a `HumanClip` (captioned here, with whole-clip path and height numbers added) or a
    `captioner.CaptionResult` (its segments and caption only).
    """
    if isinstance(clip_or_result, HumanClip):
        clip = clip_or_result
        res = _cap.describe(clip, cfg)
        stats = _clip_stats(clip)
    elif isinstance(clip_or_result, _cap.CaptionResult):
        res, stats = clip_or_result, []
    else:
        raise TypeError(f"expected a HumanClip or CaptionResult, got {type(clip_or_result).__name__}")
    fps = res.fps
    lines = stats[:]
    body = [s for s in res.segments if s.track == "body"]
    arms = [s for s in res.segments if s.track == "arms" and s.label != "idle"]
    lines.append("Body, in time order:")
    lines += [f"- {_seg_line(s, fps)}" for s in body] or ["- stands still"]
    if arms:
        lines.append("Arms and head:")
        lines += [f"- {_seg_line(s, fps)}" for s in arms]
    lines.append(f"Draft caption from rules: {res.caption}")
    return "\n".join(lines)


def _seg_line(s: _cap.CaptionSegment, fps: float) -> str:
    words = [f"{s.start / fps:.1f}-{s.end / fps:.1f} s: {s.label.replace('_', ' ')}"]
    if s.side != "none":
        words.append(f"side {s.side}")
    if s.direction != "none":
        words.append(f"direction {s.direction}")
    if s.speed:
        words.append(f"{s.speed} for this gait")
    if s.turning != "none":
        words.append(f"turning {s.turning}")
    if s.reps > 1:
        words.append(f"{s.reps} repetitions")
    if s.label in ("turn_in_place", "spin") and s.value:
        words.append(f"turns {s.value:.0f} degrees")
    elif s.label in _cap.LOCOMOTION and s.value:
        words.append(f"{s.value:.1f} m/s")
    return ", ".join(words) + f" ({_cap.phrase(s)})"


def _clip_stats(clip: HumanClip) -> list[str]:
    F = _cap.features(clip.joints, clip.fps)
    xy = F["hip_xy"]
    path = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()) if len(xy) > 1 else 0.0
    net = float(np.linalg.norm(xy[-1] - xy[0]))
    turn = float(np.degrees(F["heading"][-1] - F["heading"][0]))
    leg = float(F["leg"])
    low = max(0.0, float(F["drop"].max()) * leg)
    high = max(0.0, float(-F["drop"].min()) * leg)
    return [
        f"Clip: {clip.duration:.1f} s at {clip.fps:g} fps.",
        f"Pelvis path {path:.1f} m, net displacement {net:.1f} m, net heading change {turn:+.0f} degrees "
        f"(+ is to the left).",
        f"Hips at most {low:.2f} m below and {high:.2f} m above standing height.",
    ]


def _content(reply) -> str:
    try:
        text = reply["choices"][0]["message"]["content"]
    except (KeyError, IndexError, TypeError) as e:
        raise LLMCaptionError(f"malformed chat-completion reply (no choices[0].message.content): {e!r}") from e
    if not isinstance(text, str) or not text.strip():
        raise LLMCaptionError("the chat-completion reply has an empty message")
    return " ".join(text.strip().strip('"').split())


def caption_with_llm(cfg: LLMCaptionConfig, clip_or_summary) -> str:
    """The model's caption for a clip, a captioner result, or a ready summary string."""
    if not cfg.enabled:
        raise LLMCaptionError("LLM captions are disabled: pass LLMCaptionConfig(enabled=True, url=..., model=...)")
    if not cfg.url or not cfg.model:
        raise LLMCaptionError("LLMCaptionConfig needs both url and model")
    summary = clip_or_summary if isinstance(clip_or_summary, str) else motion_summary(clip_or_summary)
    body = {
        "model": cfg.model,
        "messages": [
            {"role": "system", "content": SYSTEM_PROMPT},
            {"role": "user", "content": f"Kinematic summary of the clip:\n{summary}\n\nCaption:"},
        ],
        "temperature": cfg.temperature,
        "max_tokens": cfg.max_tokens,
    }
    headers = {"Content-Type": "application/json", "Accept": "application/json"}
    key = os.environ.get(cfg.api_key_env, "") if cfg.api_key_env else ""
    if key:
        headers["Authorization"] = f"Bearer {key}"
    url = endpoint(cfg)
    req = urllib.request.Request(url, data=json.dumps(body).encode(), headers=headers, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=cfg.timeout) as resp:
            raw = resp.read()
    except urllib.error.HTTPError as e:
        detail = e.read()[:300].decode("utf-8", "replace") if e.fp is not None else ""
        raise LLMCaptionError(f"HTTP {e.code} from {url}: {detail}".rstrip(": ")) from e
    except (socket.timeout, TimeoutError) as e:
        raise LLMCaptionError(f"no reply from {url} within {cfg.timeout:g} s") from e
    except urllib.error.URLError as e:
        if isinstance(e.reason, (socket.timeout, TimeoutError)):
            raise LLMCaptionError(f"no reply from {url} within {cfg.timeout:g} s") from e
        raise LLMCaptionError(f"cannot reach {url}: {e.reason}") from e
    try:
        reply = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise LLMCaptionError(f"reply from {url} is not JSON: {raw[:200]!r}") from e
    return _content(reply)


def caption_clips_with_llm(cfg: LLMCaptionConfig, clips) -> list[str]:
    """One model caption per clip, in order (raises on the first failure)."""
    return [caption_with_llm(cfg, c) for c in clips]
