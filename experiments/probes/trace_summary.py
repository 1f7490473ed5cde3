"""Where a device's time goes in one profiled call: a summary of a `jax.profiler.trace` directory.

Command:   python -m experiments.probes.trace_summary LOG_DIR [--device /device:GPU] [--top 30]
Writes:    nothing; prints the summary as JSON. `summarise` is what the benchmarks call (gen_probe's
           `_prof` variants put it in their result row).

A trace written with `create_perfetto_trace=True` holds `perfetto_trace.json.gz`: complete events
("ph": "X") on threads of processes named like "/device:GPU:0" (a GPU's streams) or "/host:CPU".
Summarised per process whose name contains --device: the span from the first event's start to the
last one's end, the busy time (the union of the events' intervals, so overlapping streams count
once), the idle rest (launch gaps, host round trips), the event count, and the events grouped by
kernel name ("top") and by the XLA op in `args.hlo_op` where the trace records one ("top_ops"; the
kernels of one command buffer share its name there), largest total first.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
from pathlib import Path


def latest_trace(log_dir) -> Path:
    """The newest perfetto_trace.json.gz under log_dir (jax writes plugins/profile/<timestamp>/)."""
    found = sorted(Path(log_dir).rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {log_dir} (trace with create_perfetto_trace=True)")
    return found[-1]


def _merged(intervals: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The union of [start, end) intervals as disjoint spans, in order."""
    out: list[list[float]] = []
    for s, e in sorted(intervals):
        if out and s <= out[-1][1]:
            out[-1][1] = max(out[-1][1], e)
        else:
            out.append([s, e])
    return [(s, e) for s, e in out]


def _busy_us(intervals: list[tuple[float, float]]) -> float:
    """Length of the union of [start, end) intervals."""
    return sum(e - s for s, e in _merged(intervals))


GAP_BINS_US = (2.0, 10.0, 100.0)


def _gaps_us(intervals: list[tuple[float, float]]) -> dict:
    """The idle gaps between the union of [start, end) intervals, binned by length:
    {"<2us": {"count", "total_us"}, "2-10us", "10-100us", ">100us"}."""
    labels = (
        [f"<{GAP_BINS_US[0]:g}us"]
        + [f"{a:g}-{b:g}us" for a, b in zip(GAP_BINS_US, GAP_BINS_US[1:])]
        + [f">{GAP_BINS_US[-1]:g}us"]
    )
    out = {k: {"count": 0, "total_us": 0.0} for k in labels}
    spans = _merged(intervals)
    for (_, prev_end), (s, _) in zip(spans, spans[1:]):
        gap = s - prev_end
        b = out[labels[sum(gap >= t for t in GAP_BINS_US)]]
        b["count"] += 1
        b["total_us"] = round(b["total_us"] + gap, 1)
    return out


def summarise_events(events: list[dict], device: str = "/device:GPU", top: int = 30) -> dict:
    """{process name: summary} for the processes whose name contains `device` (see the module doc)."""
    names = {
        e["pid"]: e["args"]["name"]
        for e in events
        if e.get("ph") == "M" and e.get("name") == "process_name" and "pid" in e
    }
    by_pid = collections.defaultdict(list)
    for e in events:
        if e.get("ph") == "X" and device in names.get(e.get("pid"), ""):
            by_pid[e["pid"]].append(e)
    out = {}
    for pid, evs in sorted(by_pid.items()):
        spans = [(float(e["ts"]), float(e["ts"]) + float(e.get("dur", 0.0))) for e in evs]
        start, end = min(s for s, _ in spans), max(e for _, e in spans)
        busy = _busy_us(spans)
        gaps = _gaps_us(spans)
        out[names[pid]] = {
            "span_us": round(end - start, 1),
            "busy_us": round(busy, 1),
            "idle_us": round(end - start - busy, 1),
            "busy_frac": round(busy / (end - start), 4) if end > start else None,
            "events": len(evs),
            "mean_event_us": round(sum(float(e.get("dur", 0.0)) for e in evs) / len(evs), 2),
            "gaps": gaps,  # the idle time by gap length: in-graph launch gaps vs host round trips
            "top": _ranked(evs, lambda e: e.get("name", "?"), top),  # kernels
            # the XLA op each kernel ran for (a command buffer's kernels share its name)
            "top_ops": _ranked(evs, lambda e: (e.get("args") or {}).get("hlo_op") or e.get("name", "?"), top),
        }
    return out


def _ranked(evs: list[dict], key, top: int) -> list[dict]:
    """Events grouped by key(event): count, total and mean duration, largest total first."""
    groups = collections.defaultdict(lambda: [0, 0.0])
    for e in evs:
        g = groups[key(e)]
        g[0] += 1
        g[1] += float(e.get("dur", 0.0))
    ranked = sorted(groups.items(), key=lambda kv: -kv[1][1])
    return [
        {"name": k[:160], "count": c, "total_us": round(t, 1), "mean_us": round(t / c, 2)} for k, (c, t) in ranked[:top]
    ]


def summarise(log_dir, device: str = "/device:GPU", top: int = 30) -> dict:
    """summarise_events of the newest trace under log_dir."""
    with gzip.open(latest_trace(log_dir), "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    return summarise_events(events, device, top)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log_dir")
    p.add_argument("--device", default="/device:GPU", help="substring of the process names to summarise")
    p.add_argument("--top", type=int, default=30)
    args = p.parse_args(argv)
    print(json.dumps(summarise(args.log_dir, args.device, args.top), indent=1))


if __name__ == "__main__":
    main()
