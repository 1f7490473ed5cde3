"""Text -> motion end to end: training data from a store + tokenizer run, and generation from prompts.

Generator run directory (`python -m jaxschur generator train --out RUN`):
  RUN/run.json       {"train": generate.TrainConfig dict, "tokenizer": tokenizer run path,
                      "text_encoder": TextEncoderConfig dict, "data": {...}}
  RUN/tokens.npz     the store's clips tokenised by that tokenizer (tokenizer/cli.py's token file), made once
  RUN/log.jsonl      one JSON object per logged step / evaluation
  RUN/step_XXXXXXXX/ checkpoints (generate/train.py)

Training examples are (caption, clip) pairs: every caption of a clip is one example with the clip's
tokens, its text states read from the store's text cache (jaxschur.text.cache, built once per
dataset version). Generation: the prompt is split at ", then" (long horizon: each part conditioned on
its text and the previous parts' tokens), sampled with the KV cache, decoded by the tokenizer, and the
root + DoF are re-solved by the retargeting IK against the decoded keypoints (warm-started, within
joint limits), so the written motion's root, DoF and keypoints agree (keypoints recomputed by FK).
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path

import jax
import numpy as np

from jaxschur.core.ckpt import load_meta
from jaxschur.core.compile_cache import rows_bucket
from jaxschur.core.config import from_dict, to_dict
from jaxschur.core.run import LOG_FILE, export_run_dir, log_writer, open_run, write_run_json
from jaxschur.dataset.store import DatasetStore
from jaxschur.generate import train as G
from jaxschur.generate.sample import SampleConfig, generate_long, generate_tokens, split_horizon
from jaxschur.generate.train import CachedText, TokenSet, load_generator
from jaxschur.retarget import ik
from jaxschur.retarget.pipeline import RetargetConfig, solve_targets
from jaxschur.robot.motion import Motion
from jaxschur.robot.representation import unpack
from jaxschur.text import TextEncoderConfig, build_text_cache, load_text_encoder
from jaxschur.tokenizer.cli import load_tokens, save_tokens
from jaxschur.tokenizer.data import motion_frames
from jaxschur.tokenizer.run import Tokenizer, frames_to_motion
from jaxschur.tokenizer.shards import want_stream

log = logging.getLogger(__name__)

TOKENS_FILE = "tokens.npz"


# ------------------------------------------------------------------------------------ data


def tokenize_store(tokenizer, store, out_path, stream: str = "robot", chunk: int = 1024) -> dict:
    """Every robot clip of the store -> token file (reused when it exists and matches the tokenizer),
    `chunk` clips encoded at a time (`Tokenizer.encode_many`). A human-motion tokenizer encodes the
    same clips' canonical human joints instead."""

    out_path = Path(out_path)
    if out_path.exists():
        tf = load_tokens(out_path)
        if (
            tf["codebook"] == tokenizer.num_codes
            and tf["run"] == str(tokenizer.path)
            and tf.get("stream", "robot") == stream
        ):
            return tf
    human = tokenizer.layout.name == "human"  # the human route: canonical joints of the same clips
    if human:
        from jaxschur.tokenizer.human import human_frames_of

    if stream not in store.streams:
        raise ValueError(
            f"{store.root}: no {stream!r} stream (streams: {sorted(store.streams)}); "
            + ("run `python -m jaxschur curate` first" if stream == "curated" else "retarget the store first")
        )
    ids, toks, splits = [], [], []
    rows = list(store.clips(stream=stream))
    for start in range(0, len(rows), chunk):  # frames of `chunk` clips in memory at a time
        part, frames = [], []
        for r in rows[start : start + chunk]:
            try:
                frames.append(
                    human_frames_of(store, r.id)
                    if human
                    else motion_frames(store.load_robot(r.id, stream), tokenizer.layout)
                )
            except Exception as e:  # noqa: BLE001 -- a bad clip is reported and skipped
                log.warning("skipped %s: %s", r.id, e)
                continue
            part.append(r)
        toks.extend(tokenizer.encode_many(frames))
        ids.extend(r.id for r in part)
        splits.extend(r.split for r in part)
    save_tokens(out_path, ids, toks, splits, tokenizer.num_codes, tokenizer.stride, str(tokenizer.path), stream=stream)
    return load_tokens(out_path)


def token_sets(
    store, tokens: dict, cache, pad_id: int, max_len: int, fraction: float | None = None, stream: bool | None = None
) -> dict:
    """{"train", "val", "test": TokenSet | None}: one example per (caption, clip); `fraction`
    keeps the store's nested train subset of that size (the 20%-data ablation), test untouched.
    stream: keep the text states in the memory-mapped text cache and gather them per batch
    (`CachedText`; None: when a split's padded states would exceed `shards.memory_budget()`)."""

    keep = {r.id for r in store.clips(fraction=fraction)} if fraction is not None else None
    by_split: dict[str, tuple[list, list]] = {}
    for cid, split in zip(tokens["ids"], tokens["splits"]):
        if keep is not None and split == "train" and cid not in keep:
            continue
        for row in cache.rows(cid):
            rows, seqs = by_split.setdefault(split, ([], []))
            rows.append(row)
            seqs.append(tokens["clips"][cid])
    out = {}
    for split in ("train", "val", "test"):
        if split not in by_split:
            out[split] = None
            continue
        rows, seqs = by_split[split]
        states = CachedText(cache, rows, "states")
        if want_stream(stream, 4 * int(np.prod(states.shape))):
            out[split] = TokenSet.from_sequences(
                states, CachedText(cache, rows, "mask", states.pad_to), seqs, pad_id, max_len
            )
            continue
        states, mask = cache.batch(rows)
        out[split] = TokenSet.from_sequences(states.astype(np.float32), mask, seqs, pad_id, max_len)
    return out


def write_run(out_dir, tcfg, tokenizer_run: str, text_cfg, data: dict) -> None:
    meta = {
        "train": to_dict(tcfg),
        "tokenizer": str(Path(tokenizer_run).resolve()),
        "text_encoder": to_dict(text_cfg),
        "data": data,
    }

    def clips(m):  # which clips the run trains on (runs written before these fields: all, robot)
        return m.get("data", {}).get("fraction"), m.get("data", {}).get("stream", "robot")

    def config(m):  # as the dataclass reads it: a field added since the run began takes its default
        return to_dict(from_dict(type(tcfg), m["train"])) if m.get("train") is not None else None

    same = {"config": config, "tokenizer": lambda m: m.get("tokenizer"), "data": clips}
    write_run_json(out_dir, meta, same, what="a generator run")


def train_from_store(
    tcfg,
    store_dir,
    tokenizer_run,
    out_dir,
    text_cfg=None,
    max_tokens: int | None = None,
    fraction: float | None = None,
    stream: str = "robot",
    stream_data: bool | None = None,
    tokens_file=None,
) -> dict:
    """Tokenise the store, cache its text states, train the generator (resumable; its periodic
    evaluation on the val split). Returns the test split's metrics.
    tokens_file: where the store's tokens are kept (default: the run's own tokens.npz); runs that share
    a tokenizer and a store may share one (a sweep's cells tokenise the store once per tokenizer).

    fraction: train on the nested train subset of that share (Table II's 20% data); stream: "robot"
    (the retargeted clips) or "curated" (the tracker's replays of the clips it kept, `curate`);
    stream_data: read text states from the cache per batch (None: when too big for memory)."""

    text_cfg = text_cfg or TextEncoderConfig()
    tok = Tokenizer.load(tokenizer_run)
    if tok.num_codes != tcfg.model.codebook_size:
        raise ValueError(
            f"the tokenizer has {tok.num_codes} codes but the generator's codebook_size is {tcfg.model.codebook_size}"
        )
    data = {"store": str(Path(store_dir).resolve()), "fraction": fraction, "stream": stream}
    write_run(out_dir, tcfg, tokenizer_run, text_cfg, data)
    with DatasetStore.open(store_dir) as store:
        tokens = tokenize_store(tok, store, tokens_file or Path(out_dir) / TOKENS_FILE, stream=stream)
        enc = load_text_encoder(text_cfg)
        cache = build_text_cache(store, enc)
        longest = max((len(t) for t in tokens["clips"].values()), default=1)
        sets = token_sets(
            store, tokens, cache, tcfg.model.pad_id, max_tokens or longest, fraction=fraction, stream=stream_data
        )
    if sets["train"] is None or len(sets["train"]) == 0:
        raise ValueError(f"{store_dir}: no captioned train clips with robot motion")
    log.info(
        "generator data: %d train examples, %d val, %d test; %d tokens max",
        len(sets["train"]),
        *(len(sets[k]) if sets[k] is not None else 0 for k in ("val", "test")),
        sets["train"].tokens.shape[1],
    )
    state = G.train(tcfg, sets["train"], str(out_dir), sets["val"], log_fn=log_writer(out_dir))
    return G.evaluate(tcfg, state["params"], sets["test"]) if sets["test"] is not None else {}


# ------------------------------------------------------------------------------------ generation


@dataclasses.dataclass
class TextToMotion:
    """A trained generator with its tokenizer and text encoder, ready to sample."""

    params: dict
    cfg: object  # GeneratorConfig
    tokenizer: object  # tokenizer.run.Tokenizer
    encoder: object  # text encoder
    path: str = ""

    @classmethod
    def load(cls, run_dir, step: int | None = None, tokenizer_run: str | None = None) -> TextToMotion:
        run, ckpt, meta = open_run(run_dir, step, "a generator run")
        params, cfg = load_generator(str(ckpt), stored_dtype=meta.get("params_dtype", "float32"))
        tok = Tokenizer.load(
            tokenizer_run or os.path.normpath(run / meta["tokenizer"])
        )  # an export names it relative to itself
        enc = load_text_encoder(from_dict(TextEncoderConfig, meta.get("text_encoder", {})))
        return cls(params, cfg, tok, enc, str(ckpt))

    def tokens(
        self,
        prompts: list[str],
        *,
        seconds: float = 10.0,
        seed: int = 0,
        temperature: float = 1.0,
        top_k: int = 0,
        top_p: float = 1.0,
        cfg_scale: float = 1.0,
        batch: int = 64,
    ) -> list[np.ndarray]:
        """Prompts -> token arrays (END/PAD stripped). A prompt with ", then" is generated part by part.

        Prompts with the same number of parts are sampled together, `batch` rows a call, a short
        chunk padded with copies of its last prompt to a power of two (`rows_bucket`), so calls of
        any size (an evaluation's redraws of a few prompts, set after set) reuse a few compiled
        samplers; rows sample independently (padding rows changes no other row's sample), and a
        prompt's sample depends on `seed` and its position in `prompts`."""

        if batch < 1:
            raise ValueError(f"batch must be >= 1, got {batch}")
        max_len = max(1, int(round(seconds * 30.0 / self.tokenizer.stride)))
        sc = SampleConfig(max_len=max_len, temperature=temperature, top_k=top_k, top_p=top_p, cfg_scale=cfg_scale)
        parts = [split_horizon(p) or [p] for p in prompts]
        groups: dict[int, list[int]] = {}
        for i, ps in enumerate(parts):
            groups.setdefault(len(ps), []).append(i)
        out: list[np.ndarray | None] = [None] * len(prompts)
        for n_parts, rows in sorted(groups.items()):
            per = dataclasses.replace(sc, max_len=max(1, max_len // n_parts))
            for start in range(0, len(rows), batch):
                chunk = rows[start : start + batch]
                padded = chunk + [chunk[-1]] * (rows_bucket(len(chunk), batch) - len(chunk))
                key = jax.random.fold_in(jax.random.PRNGKey(seed), chunk[0])
                if n_parts > 1:
                    encoded = [self.encoder.encode([parts[r][k] for r in padded]) for k in range(n_parts)]
                    toks, lengths = generate_long(self.params, self.cfg, encoded, key=key, sample_cfg=per)
                else:
                    states, mask = self.encoder.encode([prompts[r] for r in padded])
                    toks, lengths = generate_tokens(self.params, self.cfg, states, mask, key=key, sample_cfg=sc)
                toks, lengths = np.asarray(toks), np.asarray(lengths).reshape(-1)
                for j, r in enumerate(chunk):
                    t = toks[j, : int(lengths[j])]
                    out[r] = t[t < self.tokenizer.num_codes].astype(np.int32)
        return out

    @property
    def human(self) -> bool:
        """True for the human route: the tokens decode to human joints, retargeted afterwards."""
        return self.tokenizer.layout.name == "human"

    def motion(self, tokens, text=(), fps: float = 30.0, consistent: bool = True, retarget: bool = True):
        """Tokens -> robot Motion; consistent=True re-solves root + DoF against the decoded keypoints.
        The human route decodes a HumanClip, retargeted to the G1 by #5's IK (retarget=False: the
        HumanClip itself)."""
        if len(tokens) == 0:
            raise ValueError("the generator produced no motion tokens (END came first); try another seed")
        frames = self.tokenizer.decode_frames(tokens)
        if self.human:
            from jaxschur.retarget.pipeline import RetargetConfig, retarget_clip
            from jaxschur.tokenizer.human import frames_to_human_clip

            clip = frames_to_human_clip(frames, fps, text)
            return retarget_clip(clip, RetargetConfig(lanes=1)).motion if retarget else clip
        if consistent and self.tokenizer.layout.keypoints:
            return consistent_motion(frames, self.tokenizer.layout, fps, text)

        return frames_to_motion(frames, self.tokenizer.layout, fps, text)


def export_run(run_or_ckpt, out, step: int | None = None, dtype: str = "bfloat16", tokenizer: str | None = None):
    """A generator run's checkpoint (latest, or `step`) -> a loadable run directory `out` holding only it,
    its arrays cast to `dtype` (no optimiser state), run.json ("params_dtype", "source") and log.jsonl.
    tokenizer: the tokenizer run it names, absolute or relative to `out` (e.g. "../tokenizer" for a
    generator shipped beside assets/tokenizer); default the run's. The token file is left behind."""
    run_dir, ckpt, meta = open_run(run_or_ckpt, step, "a generator run")
    params, _ = load_generator(str(ckpt), stored_dtype=meta.get("params_dtype", "float32"))
    step = int(load_meta(str(ckpt))["step"])
    ref = tokenizer or str(run_dir / meta["tokenizer"])
    if not Path(os.path.normpath(Path(out) / ref)).exists():
        raise FileNotFoundError(f"tokenizer {ref!r} not found (relative to {out}): pass the path the export will use")
    meta["train"]["model"]["compute_dtype"] = "auto"  # sampled in bf16 on a GPU, float32 on the CPU
    meta.update(tokenizer=ref, params_dtype=dtype, source={"run": str(run_dir), "step": step})
    cast = jax.tree.map(lambda x: np.asarray(x, dtype), params)
    return export_run_dir(out, cast, config=meta["train"], step=step, meta=meta, copy_from=run_dir, files=(LOG_FILE,))


def consistent_motion(frames, layout, fps: float = 30.0, text=(), retarget_cfg=None):
    """Decoded frames (T, E) -> Motion whose root + DoF best reproduce the decoded keypoints: the
    retargeting IK (#5) with exact keypoint targets (positions, pelvis/thorax frames, feet headings),
    then retargeting's height correction, so the motion meets the floor as the training clips do: in
    frames where a G1 ankle is low and still the lowest sole point is put on the ground (interpolated
    between them), and no frame goes below it (decoded motion otherwise sinks a few centimetres)."""
    import jax.numpy as jnp

    from jaxschur.retarget.postprocess import correct_height, foot_contacts, keypoints_and_lowest
    from jaxschur.robot.keypoints import KEYPOINT_NAMES

    parts = unpack(jnp.asarray(frames), layout)
    cfg = retarget_cfg or RetargetConfig(lanes=1)
    targets = ik.targets_from_keypoints(parts["kpos"], parts["kquat"], cfg.ik.rot_keypoints)
    targets = {k: np.asarray(v, np.float32) for k, v in targets.items()}
    ((qpos, _),) = solve_targets([targets], cfg)
    kpos, _, low = keypoints_and_lowest(qpos)  # one FK pass: the ankles' contacts and the lowest sole point
    ankles = kpos[:, [KEYPOINT_NAMES.index(k) for k in ("left_ankle", "right_ankle")]]
    qpos = correct_height(qpos, foot_contacts(ankles, np.float32(fps)), low=low)
    return Motion.from_qpos(qpos, fps=fps, text=text)
