"""The results tables of docs/results.md and README's headline table, made from results/*.json (never by hand).

Command:   python -m experiments.readme_results            (rewrites both blocks between their markers)
           python -m experiments.readme_results --check    (exit 1 if either is out of date: CI-able)
Runtime:   well under a second. Writes: docs/results.md between RESULTS_BEGIN and RESULTS_END, README.md
           between HEADLINE_BEGIN and HEADLINE_END.

Every row names the device and the file it came from; each file's runs are listed as recorded (one
row per device + preset), so a CPU smoke number and an H100 number never share a row. A file that
does not exist yet leaves its table out. Targets from the issues are printed beside the measured
number with whether it is met.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
README = ROOT / "README.md"
RESULTS_DOC = ROOT / "docs" / "results.md"
# the blocks `python -m experiments.readme_results` generates: edit the script, not the blocks
BEGIN, END = "<!-- RESULTS_BEGIN -->", "<!-- RESULTS_END -->"  # docs/results.md: every table
HEAD_BEGIN, HEAD_END = "<!-- HEADLINE_BEGIN -->", "<!-- HEADLINE_END -->"  # README.md: one table


def _runs(name: str) -> list[dict]:
    path = RESULTS / name
    return json.loads(path.read_text())["runs"] if path.is_file() else []


def _dev(run: dict) -> str:
    d = run["device"]
    short = "H100" if "H100" in d else "H200" if "H200" in d else d
    jax = run.get("versions", {}).get("jax")
    return f"{short} (jax {jax})" if jax and short != d else short


def _k(v: float) -> str:
    """1234567 -> '1.23M', 12345 -> '12.3K'."""
    for div, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "K")):
        if abs(v) >= div:
            return f"{v / div:.3g}{suffix}"
    return f"{v:.3g}"


def _target(ok: bool, text: str, run: dict | None = None) -> str:
    """run: a row whose target is set on one H100; another device's row says so."""
    where = "" if run is None or "H100" in run.get("device", "") else " on this device (the target is an H100's)"
    return f"{text}: {'met' if ok else 'not met'}{where}"


def _table(head: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head), *("| " + " | ".join(r) + " |" for r in rows)]


def benchmarks() -> list[str]:
    rows = []
    for r in _runs("bench_kinematics.json"):
        rows.append(
            [
                f"batched FK (31 bodies + 17 keypoints), batch {r['batch']}",
                _dev(r),
                f"{_k(r['ours_frames_per_s'])} frames/s",
                f"`mj_kinematics` loop: {_k(r['mujoco_frames_per_s'])} frames/s",
                f"{r['ratio']:.3g}x",
                "bench_kinematics.json",
            ]
        )
    for r in _runs("bench_retarget.json"):
        ours = f"{_k(r['ours_frames_per_s'])} frames/s, {1000 * r['ours_mean_err_m']:.2f} mm, {r['ours_limit_violations']} limit violations"
        if r.get("mink_frames_per_s"):
            ref = f"mink: {_k(r['mink_frames_per_s'])} frames/s, {1000 * r['mink_mean_err_m']:.2f} mm"
            ratio = _target(r["ratio"] >= 30, f"{r['ratio']:.3g}x (target 30x)")
        else:
            ref = "-"
            ratio = (
                _target(r["ours_frames_per_s"] >= 1e6, "target 1M frames/s on one H100")
                if "H100" in r["device"]
                else "-"
            )
        rows.append(
            [
                f"retargeting IK, {r['lanes']} lanes, {r['iters']} LM iterations/frame, {_k(r['frames'])} frames",
                _dev(r),
                ours,
                ref,
                ratio,
                "bench_retarget.json",
            ]
        )
    for r in _runs("bench_data.json"):
        rows.append(
            [
                f"synthesiser: {r['hours']:.0f} h of motion ({r['clips']:,} clips)",
                _dev(r) + f", {r.get('workers', 1)} workers",
                f"{r['seconds']:.0f} s",
                "-",
                _target(r["seconds"] < 900, "target < 15 min"),
                "bench_data.json",
            ]
        )
    for r in _runs("bench_tokenizer.json"):
        what = f"tokenizer training, batch {r['batch']} x {r['window']} frames, {r['precision']}"
        if r.get("torch_frames_per_s"):
            rows.append(
                [
                    what,
                    _dev(r),
                    f"{_k(r['ours_frames_per_s'])} frames/s",
                    f"PyTorch {r.get('torch_version', '')} (best "
                    f"of eager / compile): {_k(r['torch_frames_per_s'])} frames/s",
                    _target(r["ratio"] >= 1.5, f"{r['ratio']:.3g}x (target 1.5x)"),
                    "bench_tokenizer.json",
                ]
            )
        if r.get("store_device_frames_per_s"):
            rows.append(
                [
                    f"{what}: `tokenizer train` on a store's {_k(r['store_frames'])} train frames",
                    _dev(r),
                    f"{_k(r['store_device_frames_per_s'])} frames/s (frames on the device; host windows "
                    f"{_k(r['store_host_frames_per_s'])})",
                    f"device-resident random batches: {_k(r['ours_frames_per_s'])} frames/s",
                    _target(r["store_device_vs_ours"] >= 0.9, f"{r['store_device_vs_ours']:.3g}x (target 0.9x)"),
                    "bench_tokenizer.json",
                ]
            )
    for r in _runs("bench_generator.json"):
        mfu = "-" if r.get("mfu") is None else f"{100 * r['mfu']:.1f}% MFU"
        t = []
        tag = r.get("preset", r["size"])[len(r["size"]) :].strip()
        judged = r["size"] == "343M" and not tag  # a --tag run is a side-by-side arm
        if judged and r.get("mfu") is not None:
            t.append(_target(r["mfu"] >= 0.4, "40% MFU", r))
        if judged:
            t.append(_target(r["latency_75_tokens_ms"] < 50, "< 50 ms", r))
        rows.append(
            [
                f"generator {r['size']} ({r['params'] / 1e6:.0f}M params){f' [{tag}]' if tag else ''}, "
                f"train batch {r['batch']}; sample 75 tokens",
                _dev(r),
                f"{mfu}, {_k(r['train_tokens_per_s'])} tokens/s; {r['latency_75_tokens_ms']:.1f} ms at batch 1, "
                f"{_k(r['sample_tokens_per_s_b256'])} tokens/s at batch 256",
                "-",
                "; ".join(t) or "-",
                "bench_generator.json",
            ]
        )
    for r in _runs("bench_curate.json"):
        share = r["curate_steps_per_s"] / r["bare_mjx_steps_per_s"]
        t = "-"
        if r["device"] != "cpu-2core":  # the targets are set for a GPU run (one H100)
            t = "; ".join(
                [
                    _target(share >= 0.85, f"{100 * share:.0f}% of bare MJX (target 85%)", r),
                    _target(r["curate_steps_per_s"] > r["cpu_steps_per_s"], "faster than C MuJoCo", r),
                    _target(r["hours_per_10_min"] >= 260, "260 h in < 10 min", r),
                ]
            )
        moving = r.get("bare_mjx_clip_states_steps_per_s")  # the same batch stepped from the clips' frames
        if moving:
            t += f"; {100 * r['curate_steps_per_s'] / moving:.0f}% of bare MJX from the clips' frames"
        rows.append(
            [
                f"curation rollout, {r['clips']} clips, {r.get('batch', r['clips'])} envs",
                _dev(r),
                f"{_k(r['curate_steps_per_s'])} physics steps/s, {r['hours_per_10_min']:.3g} h per 10 min",
                f"bare MJX {_k(r['bare_mjx_steps_per_s'])}"
                + (f" (from the clips' frames {_k(moving)})" if moving else "")
                + f"; C MuJoCo {r['cpu_threads']} threads {_k(r['cpu_steps_per_s'])}",
                t,
                "bench_curate.json",
            ]
        )
    for r in _runs("text_encoder_parity.json"):
        rows.append(
            [
                f"text encoder vs `transformers.BertModel`, {r['sentences']} sentences",
                _dev(r),
                f"max abs diff {r['max_abs_diff']:.2g}",
                "-",
                _target(r["max_abs_diff"] <= 1e-4, "target 1e-4"),
                "text_encoder_parity.json",
            ]
        )
    for r in _runs("captioner.json"):
        if "main_accuracy" in r:  # the real-motion set against its hand labels
            rows.append(
                [
                    f"kinematic captioner vs hand labels, real motion ({r['preset']}, {r['clips']} clips)",
                    _dev(r),
                    f"main action {r['main_accuracy']:.2f} of {r['main_scored']}, claim precision "
                    f"{r['claim_precision']:.2f} of {r['claims']}",
                    "-",
                    _target(r["main_accuracy"] >= 0.8, "main action 0.8"),
                    "captioner.json",
                ]
            )
            continue
        rows.append(
            [
                f"kinematic captioner vs the synthesiser's labels, {r['clips']} clips",
                _dev(r),
                f"{r['accuracy']:.3f} mean per-action accuracy",
                "-",
                "-",
                "captioner.json",
            ]
        )
    return _table(["benchmark", "device", "ours", "reference", "target / ratio", "file"], rows)


def tracker() -> list[str]:
    rows = []
    for r in _runs("tracker.json"):
        sps = "-" if r.get("ppo_env_steps_per_s") is None else f"{_k(r['ppo_env_steps_per_s'])}"
        rows.append(
            [
                r["preset"],
                _dev(r),
                f"{r['env_steps']:,}",
                "-" if r.get("train_seconds") is None else f"{r['train_seconds']:.0f}",
                sps,
                f"{r['heldout_success_rate']:.3f} ({r['heldout_clips']} clips)",
                f"{r['heldout_mpjpe']:.3f}",
                f"{r['heldout_mpkpe']:.3f}",
                "-"
                if r.get("sim2sim_success_rate") is None
                else f"{r['sim2sim_success_rate']:.3f} ({r['sim2sim_clips']})"
                + (f"; MJX {r['sim2sim_mjx_success_rate']:.3f}" if "sim2sim_mjx_success_rate" in r else ""),
            ]
        )
    out = (
        _table(
            [
                "policy on store",
                "device",
                "PPO env steps",
                "train s",
                "env steps/s",
                "held-out success",
                "MPJPE m",
                "MPKPE m",
                "sim-to-sim success (clips; MJX on them)",
            ],
            rows,
        )
        if rows
        else []
    )
    cur = [
        [
            r["preset"],
            _dev(r),
            str(r["clips"]),
            f"{r['success_rate']:.3f}",
            f"{r['dropped_share']:.3f}",
            f"{r['infeasible_recall']:.3f}",
            f"{r['clean_false_rejection']:.3f}",
            f"{r['mpjpe']:.3f}",
        ]
        for r in _runs("curation.json")
    ]
    if cur:
        out += [
            "",
            *_table(
                [
                    "curation (`curate`)",
                    "device",
                    "clips",
                    "success",
                    "dropped",
                    "infeasible-tag recall",
                    "clean clips dropped",
                    "MPJPE m",
                ],
                cur,
            ),
        ]
    skills = []
    for r in _runs("tracker_skills.json"):
        cats = {c["category"]: c for c in r["per_category"]}
        weak = sorted(
            (a for a in r["per_action"] if a["success_rate"] < 0.5),
            key=lambda a: (a["success_rate"], a["tracked_fraction"]),
        )
        skills.append(
            [
                r["preset"],
                _dev(r),
                f"{r['env_steps']:,}" if "env_steps" in r else "-",
                r["engine"],
                f"{r['overall']['success_rate']:.3f} ({r['overall']['clips']})",
                *(f"{cats[c]['success_rate']:.3f}" if c in cats else "-" for c in ("locomotion", "whole_body", "arms")),
                ", ".join(f"{a['action']} {a['success_rate']:.2f}" for a in weak) or "-",
            ]
        )
    if skills:
        out += [
            "",
            "Single-action probe (`python -m experiments.tracker_skills`, `results/tracker_skills.json`; "
            "success per category, and every action tracked to the end in under half its clips):",
            "",
            *_table(
                [
                    "policy",
                    "device",
                    "PPO env steps",
                    "engine",
                    "success (clips)",
                    "locomotion",
                    "whole body",
                    "arms",
                    "actions under 0.5 (success)",
                ],
                skills,
            ),
        ]
    from experiments.tracker_skills import band_names

    speed = [
        [
            r["preset"],
            _dev(r),
            *(
                f"{b['success_rate']:.3f} ({b['clips']})" if b else "-"
                for b in ({b["band"]: b for b in r["per_speed"]}.get(band) for band in band_names())
            ),
        ]
        for r in _runs("tracker_skills.json")
        if r.get("per_speed")
    ]
    if speed:
        out += [
            "",
            "The same probe by how fast a clip travels (`per_speed`: median speed over the ground of its "
            "moving 1 s windows; clips that stay in place are left out), success (clips):",
            "",
            *_table(["policy", "device", *(f"{b} m/s" for b in band_names())], speed),
        ]
    tab = []
    for run in _runs("tracker_table.json"):
        for r in run["rows"]:
            tab.append(
                [
                    run["preset"],
                    _dev(run),
                    r["setting"],
                    *(
                        ("-",) * 4
                        if "not_scored" in r
                        else (f"{r['success_rate']:.3f}", f"{r['mpjpe']:.3f}", f"{r['mpkpe']:.3f}", str(r["clips"]))
                    ),
                    r.get("not_scored", ""),
                ]
            )
    if tab:
        out += [
            "",
            "Table III (`python -m experiments.tracker_table`):",
            "",
            *_table(["run", "device", "setting", "success", "MPJPE m", "MPKPE m", "clips", "note"], tab),
        ]
    return out


def tokenizer() -> list[str]:
    out = []
    for r in _runs("tokenizer_runs.json"):
        body = [
            [
                x["name"],
                str(x["frame_format"]),
                x["preset"],
                str(x["codebook"]),
                str(x["steps"]),
                x["split"],
                f"{x['mpjpe']:.4f}",
                f"{x['mpkpe']:.4f}",
                "-" if x.get("mpjpe_aligned") is None else f"{x['mpjpe_aligned']:.4f}",
                f"{x['l1']:.4f}",
                f"{x['usage']:.3f}",
            ]
            for x in r["rows"]
        ]
        out += [
            f"Trained tokenizers ({r['preset']}, {_dev(r)}, {r['store']['hours']:.1f} h store, `results/tokenizer_runs.json`; "
            f"targets MPJPE <= 0.03 m, MPKPE <= 0.035 m on test):",
            "",
            *_table(
                [
                    "run",
                    "frame format",
                    "preset",
                    "codes",
                    "steps",
                    "split",
                    "MPJPE m",
                    "MPKPE m",
                    "aligned MPJPE m",
                    "L1",
                    "usage",
                ],
                body,
            ),
            "",
        ]
    for r in _runs("scale_sweep/results.json"):
        cells = sorted((c for c in r["cells"] if c["stage"] == 1), key=lambda c: (c["quantizer"], c["codebook"]))
        body = [
            [
                c["quantizer"],
                str(c["codebook"]),
                *(_f(c["metrics"], k, ".4f") for k in ("mpjpe", "mpkpe", "mpjpe_aligned", "l1")),
                *(_f(c["metrics"], k, ".3f") for k in ("usage", "usage_ceiling", "train_usage")),
                _f(c["metrics"], "perplexity", ".0f"),
            ]
            for c in cells
        ]
        if body:
            out += [
                f"Fig. 3, stage 1 of `experiments.scale_sweep` ({r['preset']}, {_dev(r)}, `results/scale_sweep/results.json`; "
                "test split; ceiling: the usage of uniformly drawn codes at the split's token count):",
                "",
                *_table(
                    [
                        "quantizer",
                        "codes",
                        "MPJPE m",
                        "MPKPE m",
                        "aligned MPJPE m",
                        "L1",
                        "usage",
                        "usage ceiling",
                        "train usage",
                        "perplexity",
                    ],
                    body,
                ),
                "",
            ]
    for r in _runs("tokenizer_ablation.json"):
        body = [
            [x["setting"], f"{x['mpjpe']:.4f}", f"{x['mpkpe']:.4f}", _f(x, "mpjpe_aligned", ".4f"), _f(x, "l1", ".3f")]
            for x in r["rows"]
        ]
        body += [[name.removeprefix("ablation_"), "pending", "-", "-", "-"] for name in r.get("pending", [])]
        out += [
            f"Table I ablations ({r['preset']}, {_dev(r)}, `results/tokenizer_ablation.json`; L1 is on each layout's own "
            "normalised frames, so it compares rows of one layout only):",
            "",
            *_table(["setting", "MPJPE m", "MPKPE m", "aligned MPJPE m", "L1"], body),
            "",
        ]
    return out


def _f(d: dict, key: str, fmt: str) -> str:
    return "-" if d.get(key) is None else format(d[key], fmt)


def generation() -> list[str]:
    from jaxschur.evaluate.report import markdown_table

    out = []
    for r in _runs("generator_runs.json"):
        m = r["model"]
        head = f"Generator {m['preset']} ({m['params'] / 1e6:.2f}M parameters) on {r['store']['hours']:g} h, {_dev(r)}"
        if "arms" in r:  # arms side by side: one row per evaluation of each
            out += [
                f"{head}, `results/generator_runs.json` (val split; shipped: arm {r['shipped']['arm']} at step "
                f"{r['shipped']['step']}, the lowest val loss over the arms):",
                "",
                *_table(
                    ["arm", "token noise", "step", "val loss", "val accuracy", "ended"],
                    [
                        [
                            a["arm"],
                            f"{a['token_noise']:g}",
                            str(x["step"]),
                            f"{x['val_loss']:.3f}",
                            f"{x['val_accuracy']:.3f}",
                        ]
                        + [a["ended"] if x is a["rows"][-1] else ""]
                        for a in r["arms"]
                        for x in a["rows"]
                    ],
                ),
                "",
            ]
            continue
        out += [
            f"{head}, `results/generator_runs.json` (val split; exported at step {r['shipped']['step']}, the lowest val loss):",
            "",
            *_table(
                ["step", "val loss", "val accuracy", "train loss", "train accuracy"],
                [
                    [
                        str(x["step"]),
                        f"{x['val_loss']:.3f}",
                        f"{x['val_accuracy']:.3f}",
                        f"{x['train_loss']:.3f}",
                        f"{x['train_accuracy']:.3f}",
                    ]
                    for x in r["rows"]
                ],
            ),
            "",
        ]
    for r in _runs("generation_eval.json"):
        out += [
            f"Table II ({r['preset']}, {_dev(r)}, `results/generation_eval.json`; mean ± 95% interval):",
            "",
            markdown_table(r["rows"]),
            "",
        ]
    for r in _runs("scale_sweep/results.json"):
        if any(c["stage"] == 2 for c in r["cells"]):
            out += [
                f"Fig. 4, stage 2 of the scale sweep ({r['preset']}, {_dev(r)}): `results/scale_sweep/table.md`",
                "",
            ]
    return out


def headline() -> list[str]:
    """README's one table: the number each stage is judged by, from the same files as docs/results.md."""
    rows = []
    gpu = [r for r in _runs("bench_retarget.json") if r["device"] != "cpu-2core"]
    if gpu:
        r = max(gpu, key=lambda r: r["ours_frames_per_s"])
        rows.append(
            [
                "retargeting IK solve (`bench_retarget`)",
                f"{_k(r['ours_frames_per_s'])} frames/s, {1000 * r['ours_mean_err_m']:.2f} mm "
                f"keypoint error, {r['ours_limit_violations']} limit violations",
                _dev(r),
            ]
        )
    for r in [r for r in _runs("bench_retarget.json") if r.get("store_frames_per_s")][-1:]:
        rows.append(
            [
                f"`data retarget` of a {r['store_hours']:g} h store",
                f"{_k(r['store_frames_per_s'])} frames/s ({r['bench_vs_store']:.3g}x below the solve of the same run)",
                _dev(r),
            ]
        )
    runs = _runs("tracker.json")
    # the rows of the policy in assets/tracker (an A/B arm's rows, scored but not shipped, have other steps)
    shipped = json.loads((ROOT / "assets" / "tracker" / "config.json").read_text())["step"]
    for store, what in (
        ("synth5h", "held-out test clips"),
        ("synth5h_style1", "held-out clips of a `--style 1` store"),
    ):
        rows_of = [r for r in runs if r["preset"].endswith(store) and r["env_steps"] == shipped]
        if rows_of:
            r = rows_of[-1]
            rows.append(
                [
                    f"tracker: {what} tracked ({r['env_steps'] / 1e6:.1f}M PPO env steps)",
                    f"{r['heldout_success_rate']:.3f} of {r['heldout_clips']} (MPKPE {100 * r['heldout_mpkpe']:.1f} cm)",
                    _dev(r),
                ]
            )
    real = [r for r in _runs("real_motion_tracking.json") if r["preset"] == "tracker-real-heldout"]  # its held-out set
    if real:
        r = real[-1]
        rows.append(
            [
                f"tracker on real people's motion (held-out real set, {r['env_steps'] / 1e6:.1f}M-step policy)",
                f"{r['heldout_success_rate']:.3f} of {r['heldout_clips']} clips (median fall after "
                f"{r['heldout_failure_s_median']:.1f} s)",
                _dev(r),
            ]
        )
    for r in _runs("tokenizer_runs.json"):
        for x in r["rows"]:
            if x["name"] == "shipped" and x["split"] == "test":
                rows.append(
                    [
                        f"shipped tokenizer ({x['preset']}, FSQ {x['codebook']} codes), test split",
                        f"MPJPE {100 * x['mpjpe']:.1f} cm, MPKPE {100 * x['mpkpe']:.1f} cm, usage {x['usage']:.2f}",
                        _dev(r),
                    ]
                )
    for r in _runs("scale_sweep/results.json"):
        s1 = [c for c in r["cells"] if c["stage"] == 1]
        best = {
            q: max((c for c in s1 if c["quantizer"] == q), key=lambda c: c["codebook"])
            for q in ("fsq", "vq")
            if any(c["quantizer"] == q for c in s1)
        }
        if best:
            rows.append(
                [
                    f"Fig. 3 at the largest codebook ({r['preset']} preset)",
                    "; ".join(
                        f"{q.upper()} {c['codebook']}: MPJPE {100 * c['metrics']['mpjpe']:.1f} cm, test usage {c['metrics']['usage']:.2f}"
                        for q, c in best.items()
                    ),
                    _dev(r),
                ]
            )
    for r in _runs("bench_generator.json"):
        if r["size"] == "343M" and r.get("preset", "343M") == "343M" and "H100" in r["device"]:
            rows.append(
                [
                    "generator 343M: training MFU, 75 tokens at batch 1",
                    f"{100 * r['mfu']:.1f}% MFU, {r['latency_75_tokens_ms']:.1f} ms",
                    _dev(r),
                ]
            )
    for r in _runs("generator_runs.json")[-1:]:
        x = r["shipped"]
        rows.append(
            [
                f"shipped generator ({r['model']['preset']}), val split",
                f"next-token loss {x['val_loss']:.2f}, accuracy {x['val_accuracy']:.2f} (step {x['step']}, {x['selected_by']})",
                _dev(r),
            ]
        )
    with_gen = [r for r in _runs("tracker_table.json") if any(x["setting"] == "generator" for x in r["rows"])]
    for r in with_gen[-1:]:  # the latest generator row
        by = {x["setting"]: x for x in r["rows"]}
        if "success_rate" in by.get("generator", {}):
            g, d = by["generator"], by.get("dataset", {})
            vs = f" (the same captions' dataset clips: {d['success_rate']:.3f})" if "success_rate" in d else ""
            rows.append(
                [
                    "shipped generator's motion tracked by the shipped tracker",
                    f"{g['success_rate']:.3f} of {g['clips']} test captions{vs}",
                    _dev(r),
                ]
            )
    for r in _runs("generation_eval.json")[-1:]:
        by = {x["setting"]: x for x in r["rows"]}
        if "real" in by and "ours" in by:
            rows.append(
                [
                    f"Table II R@1 ({r['preset']})",
                    f"ours {by['ours']['r1']:.3f} against the ground-truth clips' {by['real']['r1']:.3f} (chance 1/32)",
                    _dev(r),
                ]
            )
    return _table(["what", "result", "device"], rows)


def render() -> str:
    parts = [
        "### Benchmarks",
        "",
        *benchmarks(),
        "",
        "### Tokenizer",
        "",
        *tokenizer(),
        "### Generation",
        "",
        *generation(),
        "### Tracker and curation",
        "",
        *tracker(),
    ]
    return "\n".join([BEGIN, *parts, END])


def _between(text: str, begin: str, end: str, block: str, where) -> str:
    if begin not in text or end not in text:
        raise SystemExit(f"{where}: no markers ({begin!r} ... {end!r}); add them where the tables go")
    head, rest = text.split(begin, 1)
    _, tail = rest.split(end, 1)
    return head + block + tail


def targets() -> dict:
    """{file: (its text now, its text with the generated blocks)}."""
    out = {}
    for path, begin, end, block in (
        (RESULTS_DOC, BEGIN, END, render()),
        (README, HEAD_BEGIN, HEAD_END, "\n".join([HEAD_BEGIN, *headline(), HEAD_END])),
    ):
        text = path.read_text()
        out[path] = (text, _between(text, begin, end, block, path))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="exit 1 if the generated tables differ from results/")
    args = p.parse_args(argv)
    files = targets()
    stale = [path for path, (text, new) in files.items() if new != text]
    if args.check:
        for path in stale:
            print(f"{path}'s results block is out of date: run `python -m experiments.readme_results`", file=sys.stderr)
        return 1 if stale else 0
    from jaxschur.core.io import atomic_write_text

    for path in stale:
        atomic_write_text(path, files[path][1])
    for path in files:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
