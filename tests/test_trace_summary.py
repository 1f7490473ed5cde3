"""experiments.probes.trace_summary: busy time is the union of a device's events, idle the rest of the span,
and a real jax.profiler trace is found and read."""

import jax
import jax.numpy as jnp

from experiments.probes import trace_summary as TS


def _meta(pid, name):
    return {"ph": "M", "pid": pid, "name": "process_name", "args": {"name": name}}


def test_busy_is_the_union_of_overlapping_events():
    ev = [
        _meta(1, "/device:GPU:0"),
        _meta(2, "/host:CPU"),
        {"ph": "X", "pid": 1, "tid": 7, "ts": 0.0, "dur": 10.0, "name": "gemv"},
        {"ph": "X", "pid": 1, "tid": 8, "ts": 5.0, "dur": 10.0, "name": "gemv"},  # overlaps on another stream
        {"ph": "X", "pid": 1, "tid": 7, "ts": 30.0, "dur": 10.0, "name": "fusion", "args": {"hlo_op": "add.3"}},
        {"ph": "X", "pid": 2, "tid": 1, "ts": 0.0, "dur": 99.0, "name": "host"},
    ]
    out = TS.summarise_events(ev, "/device:GPU")
    assert list(out) == ["/device:GPU:0"]
    s = out["/device:GPU:0"]
    assert s["span_us"] == 40.0 and s["busy_us"] == 25.0 and s["idle_us"] == 15.0 and s["events"] == 3
    assert [(t["name"], t["count"], t["total_us"]) for t in s["top"]] == [("gemv", 2, 20.0), ("fusion", 1, 10.0)]
    assert [(t["name"], t["count"]) for t in s["top_ops"]] == [("gemv", 2), ("add.3", 1)]
    assert s["gaps"]["10-100us"] == {"count": 1, "total_us": 15.0}  # 15..30: the one idle gap
    assert sum(g["count"] for g in s["gaps"].values()) == 1


def test_gaps_are_binned_by_length():
    gaps = TS._gaps_us([(0.0, 1.0), (2.0, 3.0), (8.0, 9.0), (50.0, 60.0), (55.0, 58.0), (400.0, 401.0)])
    assert gaps == {
        "<2us": {"count": 1, "total_us": 1.0},
        "2-10us": {"count": 1, "total_us": 5.0},
        "10-100us": {"count": 1, "total_us": 41.0},
        ">100us": {"count": 1, "total_us": 340.0},
    }


def test_reads_a_real_trace(tmp_path):
    f = jax.jit(lambda x: jnp.sin(x @ x).sum())
    x = jnp.ones((64, 64))
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path), create_perfetto_trace=True):
        f(x).block_until_ready()
    out = TS.summarise(tmp_path, "/host:CPU")
    (s,) = out.values()
    assert s["events"] > 0 and 0 < s["busy_us"] <= s["span_us"]
    assert any("PjitFunction" in t["name"] for t in s["top"])
