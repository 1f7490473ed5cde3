"""The one training loop of every model here (tokenizer, generator, evaluator, MDM): step, log,
evaluate, checkpoint, final save, barrier.

A model brings its state (already resumed and placed on the mesh: `start` is the step it resumed
at), `step_fn(state, step) -> (state, metrics)` (it draws step s's batch and key, so a run resumed
at s continues exactly as an uninterrupted one: the data and the randomness are functions of s),
and `save_fn(state, step)` (a checkpoint every process calls; process 0 writes). The loop owns the
schedule, as Brax's and big_vision's loops do:

  - metrics every `log_every` steps and at the last one, with `steps_per_s` since the loop began,
    passed to `log_fn` on process 0 only;
  - `eval_fn(state)` every `eval_every` steps and at the last one, on every process (its jitted work
    spans the global state), its metrics logged on process 0;
  - a checkpoint every `ckpt_every` steps, and at the end unless the last step was just saved (or
    the run directory holds none yet: a run resumed past its steps still leaves one);
  - a barrier at the end, so every process may read the final checkpoint next;
  - where the model names a `monitor` (a metric of `eval_fn`, lower is better) and a `patience`, an
    early stop: the run ends, with a checkpoint, once `patience` evaluations in a row have not
    lowered it. `history` holds the values logged before `start`, so a resumed run counts on (and a
    run that stopped stays stopped). The steps it ran are the same as a full run's first steps.

A period <= 0 turns that action off (the final checkpoint is always written). The schedule and the
other fields every run has (batch, seed, optimiser) are `LoopConfig`'s, which each model's training
config extends with its own.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import jax

from jaxschur.core import parallel
from jaxschur.core.optim import OptimConfig
from jaxschur.core.run import log_info


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """What every training run has: its length, batch, seed, optimiser and `fit`'s schedule
    (log/eval/ckpt_every <= 0 turns that action off; a final checkpoint is always written). A model's
    training config extends it (and may give other defaults)."""

    steps: int = 10_000
    batch: int = 32
    seed: int = 0
    log_every: int = 100
    eval_every: int = 1000
    ckpt_every: int = 1000
    optim: OptimConfig = dataclasses.field(default_factory=OptimConfig)


def root_keys(seed: int) -> tuple[jax.Array, jax.Array]:
    """(init_key, train_key) of a run's seed; step s uses fold_in(train_key, s)."""
    k_init, k_train = jax.random.split(jax.random.key(seed))
    return k_init, k_train


def _due(done: int, every: int, last: int) -> bool:
    return every > 0 and (done % every == 0 or done == last)


def fit(
    state,
    step_fn: Callable,
    save_fn: Callable[[object, int], None],
    *,
    start: int,
    cfg: LoopConfig,
    eval_fn: Callable[[object], dict] | None = None,
    log_fn: Callable[[int, dict], None] | None = None,
    has_checkpoint: Callable[[], bool] = lambda: True,
    name: str = "train",
    monitor: str | None = None,
    patience: int = 0,
    history: dict[int, float] | None = None,
) -> object:
    """Run steps [start, cfg.steps) of `step_fn` (module docstring) on cfg's schedule and return the
    final state.

    has_checkpoint() -> whether the run directory holds a checkpoint (asked only when the loop ran
    no step, e.g. a run resumed at or past `steps`). name: the barrier's name, for hang reports.
    monitor, patience, history: the early stop (module docstring; patience <= 0: off).
    """
    steps, log_every, eval_every, ckpt_every = cfg.steps, cfg.log_every, cfg.eval_every, cfg.ckpt_every
    log_fn = log_fn or log_info
    main = parallel.is_main()
    if patience > 0 and (monitor is None or eval_fn is None):
        raise ValueError(f"{name}: an early stop (patience {patience}) needs an evaluation and a metric to monitor")
    stall = _Stall(patience)
    for s in sorted(history or {}):
        stall.add(s, history[s])
    end = start if stall.stopped else steps
    t0, last_saved = time.perf_counter(), start
    for step in range(start, end):
        state, metrics = step_fn(state, step)
        done = step + 1
        if _due(done, log_every, steps) and main:
            m = {k: float(v) for k, v in parallel.to_host(metrics).items()}
            m["steps_per_s"] = (done - start) / max(time.perf_counter() - t0, 1e-9)
            log_fn(done, m)
        if eval_fn is not None and _due(done, eval_every, steps):
            m = eval_fn(state)
            if main and m:
                log_fn(done, m)
            if patience > 0:
                stall.add(done, float(m[monitor]))
        if ckpt_every > 0 and done % ckpt_every == 0:
            save_fn(state, done)
            last_saved = done
        if stall.stopped:
            end = done
            if main:
                log_fn(done, {"early_stop_best_step": float(stall.best_step)})
            break
    if (end > start and last_saved != end) or (end <= start and not has_checkpoint()):
        save_fn(state, max(end, start))
    parallel.barrier(f"{name}: final checkpoint written")
    return state


class _Stall:
    """Evaluations since the lowest value of the monitored metric (at best_step): stopped once
    `patience` in a row did not lower it (never, for patience <= 0)."""

    def __init__(self, patience: int):
        self.patience, self.best, self.best_step, self.since = patience, float("inf"), -1, 0

    def add(self, step: int, value: float) -> None:
        if value < self.best:
            self.best, self.best_step, self.since = value, step, 0
        else:
            self.since += 1

    @property
    def stopped(self) -> bool:
        return self.patience > 0 and self.since >= self.patience
