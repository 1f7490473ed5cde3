"""Tests of the kinematic captioner (labels, sides, order, invariances, scoring) and the LLM client."""

import dataclasses
import http.server
import json
import threading
import time

import numpy as np
import pytest

from jaxschur.human import captioner, llm_caption, synth
from jaxschur.human.skeleton import MIRROR, HumanClip

CLEAN = synth.SynthConfig(seed=3, infeasible_share=0.0)


def _forced(index, actions):
    clip, labels, _ = synth._build(CLEAN, index, actions=actions)
    return clip, labels


def _found(res, name, side="none"):
    return [s for s in res.segments if s.synth_name == name and (side == "none" or s.side == side)]


@pytest.mark.parametrize("index", range(3))
@pytest.mark.parametrize(
    "actions",
    [
        ("walk", "wave"),
        ("squat", "kick"),
        ("jump_in_place", "raise_arm"),
        ("sidestep", "punch"),
        ("hop", "clap"),
        ("turn_in_place", "lean"),
    ],
)
def test_known_actions_found_with_sides_in_order(actions, index):
    clip, labels = _forced(100 + index, list(actions))
    res = captioner.describe(clip)
    assert all(captioner.match(res.segments, labels.segments, clip.fps)), (labels.segments, res.segments)
    starts = []
    for g in labels.segments:
        hit = [s for s in _found(res, g.name, g.side) if s.end > g.start and s.start < g.end]
        assert hit, (g, res.segments)
        if g.name in ("sidestep", "turn_in_place", "lean"):
            assert hit[0].direction == g.direction
        starts.append(hit[0].start)
    assert starts == sorted(starts)
    # the caption names the actions in order, joined by "then", with the side words
    text = res.caption.lower()
    assert text.startswith("a person ") and " then " in text
    words = {
        "walk": "walks",
        "wave": "waves",
        "squat": "squats",
        "kick": "kicks",
        "jump_in_place": "jumps",
        "raise_arm": "raises",
        "sidestep": "sidesteps",
        "punch": "punches",
        "hop": "hops",
        "clap": "claps",
        "turn_in_place": "turns",
        "lean": "leans",
    }
    pos = [text.index(words[g.name]) for g in labels.segments]
    assert pos == sorted(pos), text
    for g in labels.segments:
        if g.side in ("left", "right") or g.direction in ("left", "right"):
            assert (g.side if g.side != "none" else g.direction) in text


def test_standing_still_is_idle():
    clip, _ = _forced(7, ["walk"])
    still = np.repeat(clip.joints[:1], 90, axis=0)  # (90, 22, 3): the first frame held for 3 s
    res = captioner.describe(HumanClip(joints=still))
    assert {s.label for s in res.segments} == {"idle"}
    assert res.caption == "A person stands still."
    assert captioner.caption_clips([HumanClip(joints=still), clip])[0] == "A person stands still."


def _mirror(joints):
    """Reflect through the sagittal plane (y -> -y) and swap left / right joints: (T, 22, 3)."""
    out = joints[:, list(MIRROR)].copy()
    out[..., 1] *= -1.0
    return out


def _yaw(joints, angle, shift):
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return joints @ R.T + np.asarray(shift)


@pytest.mark.parametrize("actions", [("kick",), ("wave",), ("sidestep",), ("turn_in_place",), ("hop",)])
def test_mirroring_swaps_sides_and_ground_rotation_changes_nothing(actions):
    clip, labels = _forced(40, list(actions))
    res = captioner.describe(clip)
    flip = {"left": "right", "right": "left"}
    g = labels.segments[0]
    mirrored = captioner.describe(dataclasses.replace(clip, joints=_mirror(clip.joints)))
    want_side = flip.get(g.side, g.side)
    want_dir = flip.get(g.direction, g.direction)
    hits = _found(mirrored, g.name, want_side)
    assert hits, (g, mirrored.segments)
    if g.name in ("sidestep", "turn_in_place"):
        assert hits[0].direction == want_dir
    moved = captioner.describe(dataclasses.replace(clip, joints=_yaw(clip.joints, 2.1, (3.0, -1.5, 0.0))))
    key = lambda r: [(s.label, s.side, s.direction) for s in r.segments]  # noqa: E731
    assert key(moved) == key(res)


def test_compose_orders_actions_and_nests_arms_in_locomotion():
    S = captioner.CaptionSegment
    segs = [
        S("walk", 0, 100, speed="slow", turning="left"),
        S("wave", 20, 80, track="arms", side="right"),
        S("idle", 100, 120),
        S("kick", 120, 160, side="left", direction="side", reps=2),
        S("clap", 170, 220, track="arms", side="both"),
    ]
    assert captioner.compose(segs) == (
        "A person walks forward slowly while turning left and waving with the right "
        "hand, then kicks to the side with the left leg twice, then claps the hands."
    )
    assert captioner.compose([S("idle", 0, 50)]) == "A person stands still."


def test_match_requires_label_side_and_overlap():
    clip, labels = _forced(11, ["kick"])
    g = labels.segments[0]
    seg = captioner.CaptionSegment("kick", g.start, g.end, side=g.side)
    assert captioner.match([seg], [g]) == [True]
    other = {"left": "right", "right": "left"}[g.side]
    assert captioner.match([dataclasses.replace(seg, side=other)], [g]) == [False]
    assert captioner.match([dataclasses.replace(seg, label="stomp")], [g]) == [False]
    assert captioner.match([dataclasses.replace(seg, start=g.end, end=g.end + 30)], [g]) == [False]
    both = captioner.CaptionSegment("raise_arm", 0, 10, track="arms", side="both")
    assert both.synth_name == "raise_arms"


def test_evaluate_small():
    score = captioner.evaluate(clips=12, seed=2)
    assert set(score["per_action"]) <= set(synth.ACTION_NAMES)
    assert 0.0 <= score["accuracy"] <= 1.0 and score["unsupported"] == []
    assert score["segment_accuracy"] > 0.8 and score["precision"] > 0.6


def test_busy_stretches_say_less():
    """Five short body segments in a row become one "move_around" (its net turn and side from the
    heading), the arm segments inside it go unless they are held poses; four in a row, or a long
    segment between, stay as they are."""
    cfg = captioner.CaptionerConfig()
    fps, n = 30.0, int(1.5 * 30)  # every piece 1.5 s, under busy_seconds
    T = 12 * n
    F = {"fps": np.array(fps), "heading": np.linspace(0.0, 2 * np.pi, T)}  # a full turn to the left
    labels = ("step", "march", "crouch_walk", "tiptoe", "step", "walk")
    body = [captioner.CaptionSegment(lab, i * n, (i + 1) * n) for i, lab in enumerate(labels)]
    body.append(captioner.CaptionSegment("walk", 6 * n, 12 * n))  # long: ends the run
    arms = [
        captioner.CaptionSegment("conduct", n, 3 * n, track="arms", side="left"),
        captioner.CaptionSegment("raise_arm", 2 * n, 4 * n, track="arms", side="both", direction="up"),
        captioner.CaptionSegment("wave", 7 * n, 9 * n, track="arms", side="right"),
    ]
    out = captioner._say_less(F, body, arms, cfg)
    moved = [s for s in out if s.label == "move_around"]
    assert len(moved) == 1 and (moved[0].start, moved[0].end) == (0, 6 * n) and moved[0].direction == "left"
    assert moved[0].value == pytest.approx(360.0 * (6 * n - 1) / (T - 1), abs=0.5)
    assert [s.label for s in out if s.track == "body"] == ["move_around", "walk"]
    assert {s.label for s in out if s.track == "arms"} == {"raise_arm", "wave"}  # the conducting went
    assert captioner.compose(out).startswith("A person moves around, turning around to the left, then ")
    few = captioner._say_less(F, body[2:], arms, cfg)  # four short ones: under busy_segments
    assert [s.label for s in few if s.track == "body"] == [s.label for s in body[2:]] and len(few) == 8


def test_score_labelled_main_action_and_claims():
    clip, _ = _forced(100, ["walk", "wave"])
    labels = {s.label for s in captioner.describe(clip).segments} - {"idle"}
    assert {"walk", "wave"} <= labels
    ok = captioner.score_labelled([(clip, ["walk"], labels)])
    assert ok["main_accuracy"] == 1.0 and ok["claim_precision"] == 1.0 and ok["per_clip"][0]["wrong"] == []
    strict = captioner.score_labelled([(clip, ["walk"], labels - {"wave"})])
    assert strict["per_clip"][0]["wrong"] == ["wave"] and strict["claim_precision"] < 1.0
    off = captioner.score_labelled([(clip, ["squat"], labels), (clip, [], labels)])
    assert off["main_accuracy"] == 0.0 and off["main_scored"] == 1  # a clip without actions is not scored
    assert [r["main_ok"] for r in off["per_clip"]] == [False, None]


# ---------------------------------------------------------------------------------- LLM client


class _Server:
    """A local HTTP server in a thread that answers chat completions with a canned reply."""

    def __init__(self, status=200, body=None, delay=0.0):
        self.requests = []
        outer = self

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_POST(self):  # noqa: N802 (http.server's name)
                n = int(self.headers.get("Content-Length", 0))
                outer.requests.append((self.path, dict(self.headers), json.loads(self.rfile.read(n))))
                time.sleep(delay)
                data = body if isinstance(body, bytes) else json.dumps(body).encode()
                try:
                    self.send_response(status)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                except (BrokenPipeError, ConnectionResetError):  # the timeout test's client has gone
                    pass

            def log_message(self, *args):
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(timeout=5)


def _reply(text):
    choice = {"index": 0, "message": {"role": "assistant", "content": text}, "finish_reason": "stop"}
    return {"id": "x", "object": "chat.completion", "model": "tiny", "choices": [choice]}


def test_llm_caption_sends_openai_request_and_returns_content(monkeypatch):
    clip, _ = _forced(5, ["walk", "wave"])
    monkeypatch.setenv("TEST_LLM_KEY", "sk-test")
    with _Server(body=_reply("  A person walks forward, then waves with the right hand.\n")) as srv:
        cfg = llm_caption.LLMCaptionConfig(
            url=srv.url, model="tiny-lm", api_key_env="TEST_LLM_KEY", enabled=True, timeout=5.0
        )
        text = llm_caption.caption_with_llm(cfg, clip)
    assert text == "A person walks forward, then waves with the right hand."
    ((path, headers, body),) = srv.requests
    assert path == "/v1/chat/completions"
    assert headers.get("Authorization") == "Bearer sk-test"
    assert body["model"] == "tiny-lm" and isinstance(body["temperature"], float)
    roles = [m["role"] for m in body["messages"]]
    assert roles == ["system", "user"]
    user = body["messages"][1]["content"]
    assert "walk" in user and "wave" in user and "Draft caption" in user


def test_llm_caption_accepts_a_summary_and_a_v1_url():
    with _Server(body=_reply("A person jumps.")) as srv:
        cfg = llm_caption.LLMCaptionConfig(url=srv.url + "/v1/", model="m", api_key_env="", enabled=True)
        assert llm_caption.caption_with_llm(cfg, "Body: 0-1 s jump in place") == "A person jumps."
    ((path, headers, body),) = srv.requests
    assert path == "/v1/chat/completions" and "Authorization" not in headers
    assert "jump in place" in body["messages"][1]["content"]


@pytest.mark.parametrize(
    "status,body",
    [
        (500, {"error": {"message": "boom"}}),
        (200, b"not json {"),
        (200, {"choices": []}),
        (200, {"choices": [{"message": {}}]}),
    ],
)
def test_llm_caption_errors(status, body):
    with _Server(status=status, body=body) as srv:
        cfg = llm_caption.LLMCaptionConfig(url=srv.url, model="m", enabled=True, timeout=5.0)
        with pytest.raises(llm_caption.LLMCaptionError):
            llm_caption.caption_with_llm(cfg, "summary")


def test_llm_caption_timeout_and_unreachable():
    with _Server(body=_reply("late"), delay=1.0) as srv:
        cfg = llm_caption.LLMCaptionConfig(url=srv.url, model="m", enabled=True, timeout=0.2)
        with pytest.raises(llm_caption.LLMCaptionError, match="within"):
            llm_caption.caption_with_llm(cfg, "summary")
    with _Server() as srv:
        url = srv.url
    cfg = llm_caption.LLMCaptionConfig(url=url, model="m", enabled=True, timeout=2.0)  # the server is closed
    with pytest.raises(llm_caption.LLMCaptionError):
        llm_caption.caption_with_llm(cfg, "summary")


def test_llm_caption_disabled_by_default():
    assert llm_caption.LLMCaptionConfig().enabled is False
    with pytest.raises(llm_caption.LLMCaptionError, match="disabled"):
        llm_caption.caption_with_llm(llm_caption.LLMCaptionConfig(url="http://127.0.0.1:9", model="m"), "x")
    with pytest.raises(llm_caption.LLMCaptionError, match="url and model"):
        llm_caption.caption_with_llm(llm_caption.LLMCaptionConfig(enabled=True), "x")
