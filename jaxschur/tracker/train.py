"""Training the tracker with Brax PPO, as resumable chunks of bounded wall-clock time.

Our GPU jobs run at most 10 minutes (DESIGN.md), so a training run is a sequence of chunks: each
`train` call restores the latest checkpoint under `out_dir`, runs one `brax.training.agents.ppo.train`
of at most `chunk_steps` env steps, saves a checkpoint after every one of its `epochs_per_chunk`
epochs (Brax's `policy_params_fn`), and stops after the epoch that would take it past
`chunk_seconds`. Repeat the call until `total_steps` is reached.

What carries over between chunks: the policy and value networks and the observation normaliser
(`restore_params`), Adam's moments and step count (`PPOConfig.resume_optimizer`), the env-step count
and the chunk index (new env/epoch keys for every chunk: ppo's seed is `seed + chunk`). brax 0.14.2's
`ppo.train` has no way to pass the optimiser state in (`restore_checkpoint_path` and
`restore_params` restore only normaliser, policy and value; `TrainingState.optimizer_state` is always
`optimizer.init`ed), so every epoch's end copies the optimiser state to the host for the checkpoint,
and the next chunk's first epoch gets it back through the per-epoch hook (`brax_adapter`, which
holds every adaptation to Brax). Without
that, each chunk's first updates ran with Adam's second moments at zero: bias-corrected steps of
about the learning rate in every parameter at once. What does not carry over: every env restarts
from a fresh reset, so resume is not bit-exact, unlike the tokenizer's, and a chunk's first episode
means count only the episodes short enough to end early.

Domain randomisation draws one model per env slot from `seed` alone (not the chunk), so every
chunk traces the same program and later chunks hit JAX's persistent compilation cache.

Several JAX processes (jax.distributed, docs/multihost.md): `ppo.train` splits `num_envs` over
local devices x processes and pmeans the gradients over all of them; it calls `policy_params_fn`
and `progress_fn` after an epoch on process 0 only. So process 0 alone saves checkpoints (the
others read the latest one of the shared `out_dir` when a call starts), and the time budget, a
per-process clock, is process 0's decision broadcast to all: the stop after an epoch is taken at
the start of the next one, the one point of ppo's loop that every process passes (the adapter's
start-of-epoch hook), so that no process enters an epoch's collectives alone.
"""

from __future__ import annotations

import bisect
import dataclasses
import logging
import os
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from jaxschur.core import parallel
from jaxschur.core.ckpt import (
    META_FILE,
    latest_checkpoint,
    load_checkpoint,
    load_meta,
    prune_checkpoints,
    save_checkpoint,
    step_dir,
)
from jaxschur.core.compile_cache import cache_dir, enable_compile_cache
from jaxschur.core.config import from_dict, get_preset
from jaxschur.dataset.store import DatasetStore
from jaxschur.envs.g1 import randomize as rnd
from jaxschur.envs.g1.base import allow_rank_promotion
from jaxschur.envs.g1.reference import ReferenceClips
from jaxschur.envs.g1.tracking import TrackingConfig, TrackingEnv, actor_share, observation_size, wrap_for_training
from jaxschur.tracker import ASSET_DIR
from jaxschur.tracker.brax_adapter import StopTraining, ppo_session, unpmap, with_optimizer_state
from jaxschur.tracker.config import NetworkConfig, PPOConfig, TrackerConfig
from jaxschur.tracker.policy import (
    TrackerPolicy,
    init_params,
    load_policy,
    network_factory,
    params_from_tree,
    params_to_tree,
    save_policy,
)

log = logging.getLogger(__name__)

_clock = time.perf_counter  # wall clock of the chunk budget (tests replace it)


def _smoke_env() -> TrackingConfig:
    # In a few thousand steps PPO can only learn what the reward shows at once: a 10x action-rate
    # penalty makes smoother actions (lower noise, actions following the last one) the visible gain.
    env = TrackingConfig()
    scales = dataclasses.replace(env.reward.scales, action_rate=-0.2)
    return dataclasses.replace(env, reward=dataclasses.replace(env.reward, scales=scales))


PRESETS: dict[str, TrackerConfig] = {
    # CPU smoke test (tests/test_tracker_train.py): 8192 env steps on 16 envs, tiny networks, no
    # observation normaliser (its early jumps dominate so short a run), a large learning rate.
    "mu": TrackerConfig(
        env=_smoke_env(),
        ppo=PPOConfig(
            num_envs=16,
            episode_length=100,
            unroll_length=8,
            batch_size=16,
            num_minibatches=8,
            num_updates_per_batch=4,
            learning_rate=3e-3,
            entropy_cost=1e-3,
        ),
        network=NetworkConfig(policy_hidden=(32, 32), value_hidden=(32, 32), normalize_observations=False),
        total_steps=8192,
        chunk_steps=8192,
        epochs_per_chunk=4,
        chunk_seconds=1e9,
    ),
    # One GPU, 9-minute chunks (mujoco_playground's G1 PPO settings; 8192 envs). Brax's separate
    # evaluation is off (its sequential evaluation rollouts and their compile cost more than a training
    # epoch), and the training-episode metrics come from the on-device totals (log_episode_metrics
    # off): no host callback, so a later chunk loads the training program from the persistent
    # compilation cache. 16 epochs per chunk: a checkpoint every ~2M steps. The training pool is an
    # HLO constant (1024 clips of ~10 s are ~180 MB). The actor sees its own pelvis velocity and the
    # critic the privileged extras, the shipped policy's layout (measurements: docs/tracker.md), so a
    # chunk --init from assets/tracker fits without --set.
    "h100": TrackerConfig(
        env=TrackingConfig(observe_root_lin_vel=True, privileged_critic=True),
        ppo=PPOConfig(log_episode_metrics=False, num_eval_envs=0),
        max_clips=1024,
        epochs_per_chunk=16,
    ),
}


def get_config(name: str) -> TrackerConfig:
    return get_preset(PRESETS, name)


# --------------------------------------------------------------------------------- checkpoints


def _save(
    out_dir: str,
    cfg: TrackerConfig,
    params,
    env_steps: int,
    chunk: int,
    obs_size: int,
    action_size: int,
    history: list,
    train_seconds: float = 0.0,
    data: dict | None = None,
    opt_state: list | None = None,
) -> str:
    """opt_state: the optimiser state's leaves (host arrays, jax.tree.leaves order), or None."""
    path = step_dir(out_dir, env_steps)
    extra = {
        "obs_size": obs_size,
        "action_size": action_size,
        "chunk": chunk,
        "kind": "jaxschur-tracker",
        "train_seconds": float(train_seconds),
        "history": thin_history(history),
        "data": data or {},
    }
    save_checkpoint(path, params_to_tree(params), config=cfg, step=env_steps, extra_state=extra, opt_state=opt_state)
    prune_checkpoints(out_dir, cfg.keep_checkpoints)  # by step: past 1e8 steps the names' order is not
    return path


HISTORY_LIMIT = 300  # metric rows a checkpoint keeps (~0.6 KB each): the curve of a run of any length


def thin_history(history: list, limit: int = HISTORY_LIMIT) -> list:
    """`history` cut to at most `limit` rows so that it still spans the whole run: while it is too
    long, every other row of each kind (its first metric key) in the older half is dropped, so the
    newest rows stay in full and older ones grow sparser, the first row of each kind kept, and every
    row that marks a chunk's first epoch kept."""
    rows = list(history)
    while len(rows) > limit:
        half = len(rows) // 2
        seen: dict = {}
        old = []
        for r in rows[:half]:
            kind = min((k for k in r if k != "step"), default="")
            seen[kind] = seen.get(kind, -1) + 1
            if seen[kind] % 2 == 0 or r.get("train/compiled_in_epoch"):  # a chunk start stays (`chunk_starts`)
                old.append(r)
        if len(old) == half:  # nothing to drop (one row per kind): keep the newest
            return rows[-limit:]
        rows = old + rows[half:]
    return rows


def load_state(ckpt_dir: str):
    """(params, env_steps, chunk, history, train_seconds) of a training checkpoint; train_seconds
    is the wall clock of all chunks so far, compiles included."""
    tree, meta = load_checkpoint(ckpt_dir)
    extra = meta["extra"]
    return (
        params_from_tree(tree),
        int(meta["step"]),
        int(extra.get("chunk", 0)),
        list(extra.get("history", [])),
        float(extra.get("train_seconds", 0.0)),
    )


LINEAGE_KEYS = ("init_widened",)  # where a run came from: kept in `data` by every chunk after the one that set it


def _with_lineage(data: dict | None, ckpt_dir: str) -> dict | None:
    """`data` (this chunk's training-pool record) with the lineage entries of the checkpoint it
    resumes, which the chunk that set them alone knew."""
    old = (load_meta(ckpt_dir).get("extra") or {}).get("data") or {}  # config.json alone, not the arrays
    kept = {k: old[k] for k in LINEAGE_KEYS if k in old and k not in (data or {})}
    return {**(data or {}), **kept} if kept else data


def load_optimizer_state(ckpt_dir: str) -> list[np.ndarray] | None:
    """The optimiser state's leaves a training checkpoint saved (jax.tree.leaves order), or None (an
    exported policy, or a checkpoint from before they were saved)."""
    _, meta = load_checkpoint(ckpt_dir)
    flat = meta["opt_state"]
    return None if flat is None else [np.asarray(flat[str(i)]) for i in range(len(flat))]


def load_latest_policy(out_dir: str) -> TrackerPolicy:
    ckpt = latest_checkpoint(out_dir)
    if ckpt is None:
        raise FileNotFoundError(f"{out_dir}: no tracker checkpoint (step_XXXXXXXX/config.json)")
    return load_policy(ckpt)


def export_policy(out_dir: str, dest: str | Path = ASSET_DIR) -> Path:
    """Copy the latest checkpoint's policy and config to `dest` (assets/tracker/ by default)."""
    policy = load_latest_policy(out_dir)
    dest = Path(dest)
    save_policy(dest, policy)
    plot_curve(policy.meta.get("history", []), dest / "curve.png", title=f"tracker: {policy.env_steps:,} env steps")
    return dest


CURVE_KEYS = ("eval/episode_reward", "episode/sum_reward", "eval/episode_length", "episode/length")


def chunk_starts(history: list) -> list[int]:
    """The env step at the end of each chunk's first epoch: where our per-epoch record marks one, or
    where Brax's training/sps of the epoch is under 3/4 of the run's median (that epoch compiled or
    loaded its program: histories from before the record, or whose marking row was thinned out)."""
    marked = {int(h["step"]) for h in history if h.get("train/compiled_in_epoch")}
    sps = [(int(h["step"]), float(h["training/sps"])) for h in history if "training/sps" in h]
    slow = {s for s, v in sps if v < 0.75 * float(np.median([v for _, v in sps]))} if sps else set()
    return sorted(marked | slow)


CURVE_SKIP_EPOCHS = 2  # episode totals left out at each chunk start (an epoch is ~240 control steps an env)


def curve_points(history: list, key: str, starts: list[int] | None = None) -> list[tuple[int, float]]:
    """(step, value) of `key`, in step order. The `episode/*` totals of a chunk's first
    CURVE_SKIP_EPOCHS epochs are left out: every env restarts with the chunk, so those epochs count
    only episodes shorter than the time since the restart (the first a third of the curve, the
    second three quarters), not what the policy can do. starts: `chunk_starts(history)`, if known."""
    pts = sorted((int(h["step"]), float(h[key])) for h in history if key in h)
    if not key.startswith("episode/"):
        return pts
    steps = [s for s, _ in pts]
    skip: set[int] = set()
    for c in chunk_starts(history) if starts is None else starts:
        i = bisect.bisect_left(steps, c)
        skip.update(steps[i : i + CURVE_SKIP_EPOCHS])
    return [p for p in pts if p[0] not in skip]


def plot_curve(history: list, path, title: str = "tracker") -> Path | None:
    """Reward and episode length against env steps (whichever of Brax's metrics the run logged),
    with the chunk starts dotted."""
    keys = [k for k in CURVE_KEYS if any(k in h for h in history)]
    if not keys:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 3), squeeze=False)
    starts = chunk_starts(history)
    for ax, k in zip(axes[0], keys):
        pts = curve_points(history, k, starts)
        for s in starts:
            ax.axvline(s, color="0.8", lw=0.6, ls=":", zorder=0)
        ax.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", ms=3)
        ax.set_xlabel("env steps")
        ax.set_title(k, fontsize=9)
        ax.grid(alpha=0.3)
    if starts:
        title += f" (dotted: chunk starts; episode totals of a chunk's first {CURVE_SKIP_EPOCHS} epochs left out)"
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    tmp = Path(path).with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)
    return Path(path)


# --------------------------------------------------------------------------------- training


def make_env(cfg: TrackerConfig, clips: ReferenceClips) -> TrackingEnv:
    return TrackingEnv(clips, cfg.env)


def _wrap_fn(cfg: TrackerConfig, n_devices: int):
    """wrap_env_fn for ppo.train: the real-reset wrappers, domain randomisation from cfg.seed alone.
    `n_devices` is ppo's device count, local devices x processes (its envs per device are
    num_envs // that); every process draws the same per-device models.

    ppo.train wraps its training env first and its evaluation env second; the evaluation env gets
    the nominal model (no per-env models: its batch differs)."""
    per_device = cfg.ppo.num_envs // n_devices
    calls = []

    def wrap(env, episode_length, action_repeat, randomization_fn=None):
        del randomization_fn  # ours, below, keyed by cfg.seed only
        calls.append(1)
        fn = None
        if cfg.env.randomize.model and len(calls) == 1:
            keys = jax.random.split(jax.random.PRNGKey(cfg.seed + 7919), per_device)
            fn = lambda sys: rnd.randomize_model(sys, keys, cfg.env.randomize)  # noqa: E731
        return wrap_for_training(env, episode_length, action_repeat, fn)

    return wrap


def _from_main(value):
    """Process 0's `value` (a number or bool) on every process: a collective, so every process calls it
    at the same point. The value itself on one process."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    out = multihost_utils.broadcast_one_to_all(np.asarray(value, np.int32))  # bools and step counts < 2**31
    return type(value)(np.asarray(out).item())


def _local_sum(x) -> float:
    """The sum of a (pmapped) array over the shards this process holds."""
    shards = getattr(x, "addressable_shards", None)
    if shards is None:
        return float(np.sum(np.asarray(x, np.float64)))
    return float(sum(np.sum(np.asarray(s.data, np.float64)) for s in shards))


def episode_totals(env_state) -> dict[str, float] | None:
    """The env state's `episode_totals` (TrackingEpisodeWrapper) summed over this process's envs."""
    totals = getattr(env_state, "info", {}).get("episode_totals")
    return None if totals is None else {k: _local_sum(v) for k, v in totals.items()}


def episode_means(before: dict | None, after: dict) -> dict[str, float]:
    """Brax's "episode/<metric>" means over the episodes finished between two `episode_totals`
    readings ({} when none finished); "episode/count" is how many."""
    before = before or {k: 0.0 for k in after}
    n = after["episodes"] - before["episodes"]
    if n < 0.5:
        return {}
    out = {f"episode/{k}": (after[k] - before[k]) / n for k in after if k != "episodes"}
    out["episode/count"] = n
    return out


def train(
    cfg: TrackerConfig,
    clips: ReferenceClips,
    out_dir: str,
    *,
    chunks: int | None = 1,
    log_fn: Callable[[int, dict], None] | None = None,
    data: dict | None = None,
    init: str | None = None,
) -> dict:
    """Run up to `chunks` chunks (None: until total_steps or the time budget) from the latest
    checkpoint in out_dir; where out_dir has none and `init` names a checkpoint or an exported policy
    folder (`export_policy`'s, e.g. assets/tracker), from that one: its networks, normaliser, env-step
    count, chunk index and history go on in out_dir (a lost run continued from its shipped policy). Returns {"env_steps", "chunks_run", "seconds", "history", "checkpoint",
    "ppo_env_steps_per_s", "params"}; params are the final (normaliser, policy, value); history is a list of {"step", metric: value} from Brax's training metrics
    (episode/sum_reward, episode/reward_per_step, episode/length, episode/reward/<term>, ...).
    `data` (what the pool is: store, split, clip count) is written into every checkpoint.
    Under jax.distributed every process calls it alike (see the module docstring); history is
    process 0's, and only process 0 writes."""
    from brax.training.agents.ppo import train as ppo

    os.makedirs(out_dir, exist_ok=True)
    if cfg.compile_cache and not getattr(jax.config, "jax_compilation_cache_dir", None):
        enable_compile_cache(cache_dir(cfg.compile_cache))
    log_fn = log_fn or (lambda s, m: log.info("step %d %s", s, " ".join(f"{k}={v:.4g}" for k, v in m.items())))
    t0 = _clock()
    env = make_env(cfg, clips)
    obs_size, action_size = observation_size(cfg.env), env.action_size
    n_dev = min(jax.local_device_count(), cfg.ppo.max_devices or jax.local_device_count())  # per process
    n_proc, main = jax.process_count(), jax.process_index() == 0
    lr_schedule = _lr_schedule(cfg.ppo.learning_rate_schedule)
    if cfg.ppo.num_envs % (n_dev * n_proc):
        raise ValueError(
            f"num_envs {cfg.ppo.num_envs} must be divisible by the {n_dev * n_proc} devices "
            f"({n_dev} per process x {n_proc} processes)"
        )

    ckpt = latest_checkpoint(out_dir)
    if init is not None and not os.path.isfile(os.path.join(init, META_FILE)):
        init = latest_checkpoint(init) or init  # a training run dir: its latest checkpoint
    old_env = _init_to_widen(init, cfg, obs_size, action_size) if ckpt is None and init is not None else None
    if ckpt is None and init is not None:
        ckpt = init
    if old_env is not None:  # --init reads a subset of this env's observation: the new inputs start with zero weights
        params, env_steps, chunk, history, seconds_before = load_state(ckpt)
        params, gained = widen_params(params, old_env, cfg.env)
        opt_leaves = None  # Adam's moments have the old shapes
        data = {**(data or {}), "init_widened": {"from": str(ckpt), "env_steps": env_steps, "gained": gained}}
        log.info(
            "continuing from %s (%d env steps, chunk %d) with new inputs %s at zero weight, a fresh Adam",
            ckpt,
            env_steps,
            chunk,
            ", ".join(gained),
        )
    elif ckpt is not None:  # the run's own checkpoint or --init: either must fit this env (say, the same --set env.*)
        ckpt = _checked_init(ckpt, obs_size, action_size)
        params, env_steps, chunk, history, seconds_before = load_state(ckpt)
        opt_leaves = load_optimizer_state(ckpt) if cfg.ppo.resume_optimizer else None
        data = _with_lineage(data, ckpt)
        log.info(
            "resuming from %s (%d env steps, chunk %d, %s)",
            ckpt,
            env_steps,
            chunk,
            "its Adam state" if opt_leaves is not None else "a fresh Adam",
        )
    else:
        params = init_params(jax.random.PRNGKey(cfg.seed), obs_size, action_size, cfg.network, actor_share(cfg.env))
        env_steps, chunk, history, seconds_before, opt_leaves = 0, 0, [], 0.0, None
    chunks_run, last_ckpt, train_seconds, trained, n_hist = 0, ckpt, 0.0, 0, len(history)

    while env_steps < cfg.total_steps and (chunks is None or chunks_run < chunks):
        if _from_main(bool(_clock() - t0 > cfg.chunk_seconds)):  # process 0's clock decides for all
            break
        steps = int(min(cfg.chunk_steps, cfg.total_steps - env_steps))
        start, state = (
            env_steps,
            {
                "params": params,
                "epoch_t": _clock(),
                "epoch_s": 0.0,
                "steps": 0,
                "stop": False,
                "epochs_begun": 0,
                "opt": opt_leaves,
            },
        )
        t_chunk, timed_out, spent_before = _clock(), False, seconds_before + train_seconds

        def progress(step, metrics, start=start):
            m = {k: float(np.asarray(v)) for k, v in metrics.items() if np.size(v) == 1}
            m = {"step": start + int(step), **m}
            history.append(m)
            log_fn(start + int(step), {k: v for k, v in m.items() if k != "step"})

        def on_params(
            step, make_policy, p, start=start, chunk=chunk, state=state, t_chunk=t_chunk, spent_before=spent_before
        ):
            if step == 0:
                state["epoch_t"] = _clock()
                return
            now = _clock()
            state["epoch_s"], state["epoch_t"] = now - state["epoch_t"], now
            # our own throughput record (Brax's training/sps needs its episode metrics on): the
            # first epoch of a chunk includes compiling the training step
            history.append(
                {
                    "step": start + int(step),
                    "train/epoch_seconds": state["epoch_s"],
                    "train/env_steps_per_s": (int(step) - state["steps"]) / max(state["epoch_s"], 1e-9),
                    "train/compiled_in_epoch": float(state.get("epochs", 0) == 0),
                }
            )
            state["params"], state["steps"], state["epochs"] = p, int(step), state.get("epochs", 0) + 1
            if state.get("episode"):  # this epoch's episodes (after_epoch), where Brax's logger is off
                episode = state.pop("episode")
                history.append({"step": start + int(step), **episode})
                log_fn(start + int(step), episode)
            nonlocal last_ckpt
            spent = spent_before + (now - t_chunk)
            if main:  # with several processes this runs on process 0 only (ppo.train), as it should
                last_ckpt = _save(
                    out_dir,
                    cfg,
                    p,
                    start + int(step),
                    chunk + 1,
                    obs_size,
                    action_size,
                    history,
                    spent,
                    data,
                    opt_state=state["opt"],
                )  # None unless resume_optimizer
            # the next epoch is expected to take as long as the last one (the first one also compiled)
            expect = state["epoch_s"] if state["epochs"] > 1 else 0.0
            if now - t0 + expect > cfg.chunk_seconds and start + int(step) < cfg.total_steps:
                if n_proc == 1:
                    raise StopTraining
                state["stop"] = True  # taken by every process at the next epoch's start (before_epoch)

        def before_epoch(ts, state=state):
            # every process, before each epoch: the first one gets the last chunk's Adam state; after
            # it, process 0's stop decision for all (several processes); a stopping process takes
            # params and steps from ppo's state, the same on every process
            state["epochs_begun"] += 1
            if state["epochs_begun"] == 1:
                return with_optimizer_state(ts, state["opt"])
            if n_proc == 1 or not _from_main(bool(state["stop"])):
                return None
            state["params"] = unpmap((ts.normalizer_params, ts.params.policy, ts.params.value))
            state["steps"] = int(unpmap(ts.env_steps))
            raise StopTraining

        p = cfg.ppo

        def after_epoch(ts, env_state, state=state):
            if p.resume_optimizer:  # for the checkpoint policy_params_fn saves next
                state["opt"] = [np.asarray(x) for x in jax.tree.leaves(unpmap(ts.optimizer_state))]
            if p.log_episode_metrics:
                return
            # the training curve without Brax's host callback: episodes finished during this epoch
            totals = episode_totals(env_state)
            if totals is not None:
                state["episode"], state["totals"] = episode_means(state.get("totals"), totals), totals

        start_fn = before_epoch if n_proc > 1 or p.resume_optimizer else None
        end_fn = after_epoch if p.resume_optimizer or not p.log_episode_metrics else None
        try:
            with allow_rank_promotion(), ppo_session(start_fn, end_fn):
                _, params_out, _ = ppo.train(
                    environment=env,
                    num_timesteps=steps,
                    max_devices_per_host=n_dev,
                    wrap_env=True,
                    wrap_env_fn=_wrap_fn(cfg, n_dev * n_proc),
                    num_envs=p.num_envs,
                    episode_length=p.episode_length,
                    learning_rate=p.learning_rate,
                    learning_rate_schedule=lr_schedule,
                    desired_kl=p.desired_kl,
                    learning_rate_schedule_min_lr=p.lr_min,
                    learning_rate_schedule_max_lr=p.lr_max,
                    entropy_cost=p.entropy_cost,
                    discounting=p.discounting,
                    unroll_length=p.unroll_length,
                    batch_size=p.batch_size,
                    num_minibatches=p.num_minibatches,
                    num_updates_per_batch=p.num_updates_per_batch,
                    normalize_observations=cfg.network.normalize_observations,
                    normalize_observations_std_eps=cfg.network.obs_std_eps,
                    reward_scaling=p.reward_scaling,
                    clipping_epsilon=p.clipping_epsilon,
                    gae_lambda=p.gae_lambda,
                    max_grad_norm=p.max_grad_norm,
                    network_factory=network_factory(cfg.network, actor_share(cfg.env)),
                    seed=cfg.seed + chunk,
                    num_evals=cfg.epochs_per_chunk + 1,
                    run_evals=p.num_eval_envs > 0,
                    num_eval_envs=max(p.num_eval_envs, 1),
                    deterministic_eval=True,
                    log_training_metrics=p.log_episode_metrics,
                    training_metrics_steps=max(1, steps // (4 * cfg.epochs_per_chunk)),
                    progress_fn=progress,
                    policy_params_fn=on_params,
                    restore_params=params,
                )
            state["steps"] = _from_main(state["steps"])  # only process 0 saw the epochs end (on_params)
        except StopTraining:
            params_out, timed_out = state["params"], True
        if not main and state["steps"]:
            last_ckpt = step_dir(out_dir, start + state["steps"])  # process 0 saved it
        train_seconds += _clock() - t_chunk
        params, env_steps, chunk, opt_leaves = params_out, start + state["steps"], chunk + 1, state["opt"]
        trained += state["steps"]
        chunks_run += 1
        if timed_out:  # no time for another chunk (each one starts with a compile)
            break
    parallel.barrier("tracker train: checkpoints saved")  # on return, every process sees process 0's files
    sps = steady_env_steps_per_s(history[n_hist:])
    return {
        "env_steps": env_steps,
        "chunks_run": chunks_run,
        "seconds": _clock() - t0,
        "train_seconds": seconds_before + train_seconds,  # all chunks so far (tracker.json's train_seconds)
        "ppo_env_steps_per_s": sps if sps is not None else trained / max(train_seconds, 1e-9),
        "history": history,
        "checkpoint": last_ckpt,
        "done": env_steps >= cfg.total_steps,
        "params": params,  # (normaliser, policy, value), the same on every process
    }


def _lr_schedule(name: str):
    """PPOConfig.learning_rate_schedule as brax's LRSchedule, with a clear error for another name."""
    from brax.training.agents.ppo import optimizer as ppo_optimizer

    names = {s.value.lower(): s for s in ppo_optimizer.LRSchedule}
    if name.lower() not in names:
        raise ValueError(f"ppo.learning_rate_schedule {name!r}: choose from {sorted(names)}")
    return names[name.lower()]


def _checked_init(path: str, obs_size: int, action_size: int) -> str:
    """path (a checkpoint or exported policy folder: --init, or the run dir's latest) if its networks
    fit this env, else a clear error."""
    policy = load_policy(path)
    if (policy.obs_size, policy.action_size) != (obs_size, action_size):
        raise ValueError(
            f"{path}: its networks take {policy.obs_size} observations and give "
            f"{policy.action_size} actions; this env has {obs_size} and {action_size} (a run dir's own "
            "checkpoint must fit its env; an --init whose observation is a subset of this env's, e.g. "
            "without env.observe_root_lin_vel or env.privileged_critic, is widened; any other change "
            "starts from scratch, in a run dir of its own and without --init)"
        )
    return str(path)


def _init_to_widen(path: str, cfg: TrackerConfig, obs_size: int, action_size: int) -> TrackingConfig | None:
    """The env config of --init `path` where it is to be widened to this env: its observation differs
    from this env's but each of its pieces is one of this env's, with the same actions and hidden
    layers (else None, and `_checked_init` says what does not fit)."""
    policy = load_policy(path)
    if policy.obs_size == obs_size or policy.action_size != action_size:
        return None
    old_net = getattr(policy.config, "network", None)
    if old_net is None or (tuple(old_net.policy_hidden), tuple(old_net.value_hidden)) != (
        tuple(cfg.network.policy_hidden),
        tuple(cfg.network.value_hidden),
    ):
        return None
    try:
        _source_rows(policy.config.env, cfg.env)
    except ValueError:
        return None
    return policy.config.env


def observation_rows(env_cfg: TrackingConfig) -> dict[str, tuple[int, int]]:
    """Each named piece of the env's full observation (the actor's `observation_layout`, then the
    critic's `privileged` block where env.privileged_critic): name -> (offset, size)."""
    from jaxschur.envs.g1.tracking import PRIVILEGED_SIZE, actor_observation_size
    from jaxschur.tracker.deploy import observation_layout

    rows = {p["name"]: (p["offset"], p["size"]) for p in observation_layout(env_cfg)}
    actor = actor_observation_size(env_cfg)
    if sum(size for _, size in rows.values()) != actor:
        raise AssertionError(f"observation_layout covers {sum(s for _, s in rows.values())} of {actor} entries")
    if env_cfg.privileged_critic:
        rows["privileged"] = (actor, PRIVILEGED_SIZE)
    return rows


def _source_rows(old_env: TrackingConfig, new_env: TrackingConfig) -> tuple[np.ndarray, list[str]]:
    """For each entry of new_env's full observation, the entry of old_env's it copies (-1: new), and
    the names of the new pieces; a ValueError where an old piece is missing or resized."""
    old, new = observation_rows(old_env), observation_rows(new_env)
    lost = [n for n in old if n not in new or new[n][1] != old[n][1]]
    if lost:
        raise ValueError(f"the new observation lacks or resizes {lost}: an --init can only gain inputs")
    src = np.full(sum(size for _, size in new.values()), -1, np.int64)
    for name, (off, size) in new.items():
        if name in old:
            src[off : off + size] = np.arange(old[name][0], old[name][0] + size)
    return src, [n for n in new if n not in old]


def widen_params(params, old_env: TrackingConfig, new_env: TrackingConfig):
    """(normalizer, policy, value) of a policy trained on old_env's observation, for new_env's, which
    holds each of old_env's pieces and more: the new entries get zero input weights in both networks
    (so policy and value compute exactly what they did), normaliser mean 0 and std 1 (their summed
    variance is the count, so the running statistics treat the prior as `count` samples of unit
    variance); every other weight and statistic is copied. Returns (params, the new pieces' names)."""
    from jaxschur.envs.g1.tracking import actor_observation_size

    norm, pol, val = params
    src, gained = _source_rows(old_env, new_env)
    have = src >= 0
    take = lambda x, fill: np.where(have, np.asarray(x)[np.maximum(src, 0)], fill).astype(np.asarray(x).dtype)
    count = float(np.asarray(norm.count.hi)) * 2.0**32 + float(np.asarray(norm.count.lo))
    norm = norm.replace(
        mean=jnp.asarray(take(norm.mean, 0.0)),
        std=jnp.asarray(take(norm.std, 1.0)),
        summed_variance=jnp.asarray(take(norm.summed_variance, max(count, 1.0))),
    )

    def first_layer(net, rows):  # the kernel's input rows, in order: new zero rows where rows < 0
        net = jax.tree.map(np.asarray, net)
        k = net["params"]["hidden_0"]["kernel"]
        kept = np.where((rows >= 0)[:, None], k[np.maximum(rows, 0)], 0)
        net["params"]["hidden_0"]["kernel"] = kept.astype(k.dtype)
        return jax.tree.map(jnp.asarray, net)

    actor_src = src[: actor_observation_size(new_env)]  # old actor rows only: `privileged` is never an actor input
    return (norm, first_layer(pol, actor_src), first_layer(val, src)), gained


def steady_env_steps_per_s(history: list) -> float | None:
    """Mean PPO env steps/s over the epochs that did not compile: our per-epoch record, which marks
    the first epoch of every chunk (it compiles, or loads its program); else, for histories from
    before that record, Brax's training/sps after the first; None when every epoch compiled."""
    sps = [
        h["train/env_steps_per_s"]
        for h in history
        if "train/env_steps_per_s" in h and not h.get("train/compiled_in_epoch")
    ]
    if not sps:
        sps = [h["training/sps"] for h in history if "training/sps" in h][1:]  # after the compiling epoch
    return float(np.mean(sps)) if sps else None


def config_from_checkpoint(ckpt_dir: str) -> TrackerConfig:
    _, meta = load_checkpoint(ckpt_dir)
    return from_dict(TrackerConfig, meta["config"])


POOL_SPLITS = ("train", "val", "test", "all")


def pool_source(spec: str, split: str = "train") -> tuple[str, str]:
    """A `tracker train --data` entry, "STORE" or "STORE:SPLIT" (SPLIT one of POOL_SPLITS), as
    (store_dir, split); a bare STORE takes `split`."""
    head, sep, tail = str(spec).rpartition(":")
    if sep and head and tail in POOL_SPLITS:
        return head, tail
    return str(spec), split


def train_from_store(
    store_dir,
    cfg: TrackerConfig,
    out_dir: str,
    *,
    split: str = "train",
    chunks: int | None = 1,
    log_fn=None,
    init: str | None = None,
) -> dict:
    """`tracker train`: the training pool of one dataset store or several (`store_dir` a path or a list
    of `pool_source` entries, e.g. a synthetic store's train split beside a real-motion store's
    ":all"): each store's `split` clips with a robot stream and no infeasible tag, at most
    cfg.max_clips in all (a seeded sample of the first store, the others kept whole), then `train`.
    `data` records every store's share."""
    from jaxschur.curate.select import capped, load_motions, training_pool

    specs = [store_dir] if isinstance(store_dir, (str, os.PathLike)) else list(store_dir)
    sources = []
    for spec in specs:
        path, sp = pool_source(spec, split)
        store = DatasetStore.open(path)
        ids = training_pool(store, split=sp)
        if not ids:
            raise ValueError(
                f"{path}: no clips for the tracker's training pool (split {sp!r}, robot stream, no 'infeasible' tag)"
            )
        sources.append((path, sp, store, ids))
    # the cap falls on the first store: the others (a few real clips beside a large synthetic store)
    # are kept whole, and sampled too only where they alone pass it
    rest = [(k, i) for k, (*_, ids) in enumerate(sources) if k > 0 for i in ids]
    room = None if cfg.max_clips is None else max(cfg.max_clips - len(rest), 0)
    picks = [(0, i) for i in capped(sources[0][3], room, cfg.seed)] + capped(rest, cfg.max_clips, cfg.seed)
    motions, shares = [], []
    for k, (path, sp, store, _) in enumerate(sources):
        mine = load_motions(store, [i for j, i in picks if j == k])
        motions += mine
        shares.append(
            {
                "store": os.path.basename(os.path.normpath(path)),
                "split": sp,
                "clips": len(mine),
                "hours": round(sum(m.duration for m in mine) / 3600, 3),
            }
        )
    clips = ReferenceClips.from_motions(motions, cfg.env.ctrl_dt)
    data = {
        "store": "+".join(s["store"] for s in shares),
        "split": "+".join(s["split"] for s in shares),
        "pool_clips": len(motions),
        "pool_hours": round(sum(m.duration for m in motions) / 3600, 3),
        "rule": "clips of the split with a robot stream and no 'infeasible' tag",
    }
    if len(shares) > 1:
        data["sources"] = shares
    out = train(cfg, clips, out_dir, chunks=chunks, log_fn=log_fn, data=data, init=init)
    out["pool_clips"] = len(motions)
    return out
