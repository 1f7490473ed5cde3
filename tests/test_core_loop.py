"""The shared training loop: when it logs, evaluates and saves, the final save rule, and that a run
resumed at step s ends where an uninterrupted one does."""

import jax.numpy as jnp
import numpy as np

from jaxschur.core.loop import LoopConfig, fit


def _run(start, steps, state=0.0, saved=None, has_checkpoint=True, **periods):
    """A toy model: the state adds the step number each step (so the result depends on every step)."""
    calls = {"log": [], "eval": [], "save": [] if saved is None else saved}

    def step_fn(st, step):
        return st + step, {"loss": jnp.float32(step)}

    def eval_fn(st):
        calls["eval"].append(float(st))
        return {"eval_value": float(st)}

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
