"""The shared training loop: when it logs, evaluates and saves, the final save rule, and that a run
resumed at step s ends where an uninterrupted one does."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxschur.core.loop import LoopConfig, fit


def _run(start, steps, state=0.0, saved=None, has_checkpoint=True, stop=None, **periods):
    """A toy model: the state adds the step number each step (so the result depends on every step).
    Its eval_value is lowest at state 15 (step 6), so an early stop has something to find.
    stop: fit's (monitor, patience, history)."""
    calls = {"log": [], "eval": [], "save": [] if saved is None else saved}

    def step_fn(st, step):
        return st + step, {"loss": jnp.float32(step)}

    def eval_fn(st):
        calls["eval"].append(float(st))
        return {"eval_value": abs(float(st) - 15.0)}

    cfg = LoopConfig(steps=steps, **(dict(log_every=2, eval_every=3, ckpt_every=4) | periods))
    out = fit(
        state,
        step_fn,
        lambda st, s: calls["save"].append((s, float(st))),
        start=start,
        cfg=cfg,
        eval_fn=eval_fn,
        log_fn=lambda s, m: calls["log"].append((s, sorted(m))),
        has_checkpoint=lambda: has_checkpoint,
        **(dict(zip(("monitor", "patience", "history"), stop)) if stop else {}),
    )
    return out, calls


def test_schedule_and_final_save():
    out, calls = _run(0, 10)
    assert out == sum(range(10))
    logged = [s for s, _ in calls["log"]]
    assert logged == [2, 3, 4, 6, 6, 8, 9, 10, 10]  # every 2 steps, evals (3, 6, 9) and the last step
    assert [k for s, k in calls["log"] if s == 2] == [["loss", "steps_per_s"]]
    assert [s for s, _ in calls["save"]] == [4, 8, 10]  # every 4, then the final one
    assert len(calls["eval"]) == 4  # 3, 6, 9 and the last step


def test_no_double_final_save_and_periods_off():
    _, calls = _run(0, 8)
    assert [s for s, _ in calls["save"]] == [4, 8]  # the last step was just saved
    _, calls = _run(0, 5, log_every=0, eval_every=0, ckpt_every=0)
    assert calls["log"] == [] and calls["eval"] == [] and [s for s, _ in calls["save"]] == [5]


def test_resume_ends_where_an_uninterrupted_run_does():
    full, _ = _run(0, 10)
    part, calls = _run(0, 6)
    resumed, more = _run(6, 10, state=part)
    assert resumed == full
    assert [s for s, _ in more["save"]] == [8, 10]
    # resumed at or past its steps: no step, a checkpoint only if the run has none
    again, calls = _run(10, 10, state=resumed)
    assert again == full and calls["save"] == [] and calls["log"] == []
    _, calls = _run(10, 10, state=resumed, has_checkpoint=False)
    assert [s for s, _ in calls["save"]] == [10]
    np.testing.assert_equal(calls["eval"], [])


def test_early_stop_ends_after_patience_evals_without_a_new_low():
    full, full_calls = _run(0, 30, eval_every=2)
    # evals at 2, 4, ...: |state - 15| falls to 0 at step 6, then rises: two evals later (10) it stops
    out, calls = _run(0, 30, eval_every=2, stop=("eval_value", 2, {}))
    assert out == sum(range(10))  # the same steps as the full run's first ten
    assert calls["eval"] == full_calls["eval"][:5]
    assert [s for s, _ in calls["save"]] == [4, 8, 10]  # a checkpoint where it stopped
    assert (10, ["early_stop_best_step"]) in calls["log"]
    # resumed after the stop, with the evals it logged: it stays stopped and saves nothing
    history = {2 * (i + 1): abs(v - 15.0) for i, v in enumerate(calls["eval"])}
    again, more = _run(10, 30, state=out, eval_every=2, stop=("eval_value", 2, history))
    assert again == out and more["save"] == [] and more["eval"] == []
    # resumed at step 8 (one eval past the low): it counts on and stops at the same step
    part, _ = _run(0, 8, eval_every=2)
    resumed, more = _run(8, 30, state=part, eval_every=2, stop=("eval_value", 2, {k: history[k] for k in (2, 4, 6, 8)}))
    assert resumed == out and [s for s, _ in more["save"]] == [10]
    # patience 0 (the default) runs every step; an early stop without a metric is an error
    assert _run(0, 30, eval_every=2, stop=("eval_value", 0, {}))[0] == full
    with pytest.raises(ValueError, match="early stop"):
        _run(0, 30, eval_every=2, stop=(None, 2, {}))
