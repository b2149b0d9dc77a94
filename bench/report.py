"""Tables and plot of a benchmark run: results.json, results.md, psnr_vs_time.png (and stdout)."""

from __future__ import annotations

import datetime
import json
import math
import os
import platform
from pathlib import Path

#: training seconds at which every configuration is evaluated and reported
REPORT_TIMES = (15.0, 30.0, 60.0, 120.0, 300.0)
#: test PSNRs (dB) whose time-to-reach is reported
THRESHOLDS = (25.0, 28.0, 30.0)


def time_to(series: list[dict], thr: float):
    """Training seconds at which test PSNR first reaches ``thr`` (log-time interpolation)."""
    prev = None
    for p in series:
        if p["psnr"] >= thr:
            if prev is None:
                return {"s": p["wall"], "bound": "<="}
            lw0, lw1 = math.log(max(prev["wall"], 1e-3)), math.log(max(p["wall"], 1e-3))
            f = (thr - prev["psnr"]) / max(p["psnr"] - prev["psnr"], 1e-9)
            return {"s": math.exp(lw0 + f * (lw1 - lw0)), "bound": "="}
        prev = p
    return None


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _cpu_flags() -> list[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                f = set(line.split(":", 1)[1].split())
                return sorted(f & {"avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile"})
    except OSError:
        pass
    return []


def _f(x, fmt="{:.2f}", none="-"):
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return none
    return fmt.format(x)


def _tt(t):
    if t is None:
        return "not reached"
    pre = "<=" if t["bound"] == "<=" else ""
    return pre + (f"{t['s']:.0f} s" if t["s"] >= 10 else f"{t['s']:.1f} s")


def _table(head: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" for _ in head) + "|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def summarize(results: list[dict], budget: float) -> dict:
    train = [r for r in results if r.get("job", {}).get("kind") == "train" and "error" not in r]
    dense = [r for r in results if r.get("job", {}).get("kind") == "dense" and "error" not in r]
    failed = [r["job"] | {"error": r["error"]} for r in results if "error" in r]
    times = [t for t in REPORT_TIMES if t <= budget] + ([budget] if budget not in REPORT_TIMES else [])
    rows = []
    for r in train:
        j = r["job"]
        by_t = {p["t"]: p for p in r["series"]}
        rows.append(
            {
                "scene": j["scene"],
                "config": j["config"],
                "psnr_at": {str(t): (by_t[t]["psnr"] if t in by_t else None) for t in times},
                "final_psnr": r["final"]["psnr"],
                "final_full_images": r["final"]["full_images"],
                "final_pixels": r["final"]["pixels"],
                "time_to": {str(th): time_to(r["series"], th) for th in THRESHOLDS},
                "test_evals_per_ray": r["final"]["evals_per_ray"],
                "train_evals_per_ray": r.get("train_evals_per_ray"),
                "samples_per_s": r.get("samples_per_s"),
                "steps_per_s": r.get("steps_per_s"),
                "steps": r["steps"],
                "peak_rss_mb": r.get("peak_rss_mb"),
                "train_rss_delta_mb": r["rss_peak_train_mb"] - r["rss_baseline_mb"],
                "probe": r["probes"][-1] if r.get("probes") else None,
                "mesh": r.get("mesh"),
            }
        )
    dense_rows = []
    by_scene: dict[str, dict] = {}
    for r in dense:
        by_scene.setdefault(r["job"]["scene"], {})[r["job"]["config"]] = r
    for s, d in by_scene.items():
        if "grid-dense" in d and "default" in d:
            a, b = d["grid-dense"], d["default"]
            dense_rows.append(
                {
                    "scene": s,
                    "iters": b["steps"],
                    "dense_psnr": a["psnr"],
                    "default_psnr": b["psnr"],
                    "psnr_loss_db": a["psnr"] - b["psnr"],
                    "dense_evals_per_ray": a["evals_per_ray"],
                    "default_evals_per_ray": b["evals_per_ray"],
                    "ratio": b["evals_per_ray"] / max(a["evals_per_ray"], 1e-9),
                    "ratio_vs_nominal": b["evals_per_ray"] / a["nominal_dense"],
                    "nominal_dense": a["nominal_dense"],
                    "hit_fraction": a["hit_fraction"],
                    "dense_train_s": a["wall"],
                    "default_train_s": b["wall"],
                }
            )
    return {"rows": rows, "dense": dense_rows, "failed": failed, "times": times}


def plot(summary_rows: list[dict], results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    train = [r for r in results if r.get("job", {}).get("kind") == "train" and "error" not in r]
    scenes = list(dict.fromkeys(r["job"]["scene"] for r in train))
    if not scenes:
        return
    n = len(scenes)
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(6.5 * cols, 4.5 * rows), squeeze=False)
    configs = list(dict.fromkeys(r["job"]["config"] for r in train))
    cmap = plt.get_cmap("tab10")
    for k, s in enumerate(scenes):
        ax = axes[k // cols][k % cols]
        for r in train:
            if r["job"]["scene"] != s or not r["series"]:
                continue
            c = r["job"]["config"]
            xs = [max(p["wall"], 1e-2) for p in r["series"]]
            ys = [p["psnr"] for p in r["series"]]
            ax.plot(xs, ys, "o-", ms=3, label=c, color=cmap(configs.index(c) % 10))
        for th in (25, 28, 30):
            ax.axhline(th, color="0.8", lw=0.8, zorder=0)
        ax.set_xscale("log")
        ax.set_title(s)
        ax.set_xlabel("training wall-clock time [s] (evaluation excluded)")
        ax.set_ylabel("test PSNR [dB] (fixed pixel subset)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    for k in range(n, rows * cols):
        axes[k // cols][k % cols].axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(summary: dict, args, cmd: str, elapsed: float) -> str:
    """results.md: the run's facts and PSNR table, then kornia, dense, throughput, mesh, failures."""
    md = _md_psnr(summary, args, cmd, elapsed)
    md += _md_kornia(summary, args) + _md_dense(summary) + _md_probe(summary) + _md_mesh(summary)
    md += _md_failed(summary)
    return "\n".join(md) + "\n"


def _md_psnr(summary: dict, args, cmd: str, elapsed: float) -> list[str]:
    """The header (date, CPU, command, scenes) and the PSNR-against-time table."""
    import torch

    times = summary["times"]
    head = (
        ["scene", "config"]
        + [f"PSNR@{t:g}s" for t in times]
        + ["final PSNR (test)"]
        + [f"t→{th:g} dB" for th in THRESHOLDS]
        + ["evals/ray test", "evals/ray train", "Msamples/s", "steps/s", "steps", "peak RSS MB", "Δ train MB"]
    )
    rows = []
    for r in summary["rows"]:
        cfg = r["config"] + (" (= +color-skip)" if r["config"] == "default" else "")
        fin = _f(r["final_psnr"]) + ("" if r["final_full_images"] else "*")
        rows.append(
            [r["scene"], cfg]
            + [_f(r["psnr_at"][str(t)]) for t in times]
            + [fin]
            + [_tt(r["time_to"][str(th)]) for th in THRESHOLDS]
            + [
                _f(r["test_evals_per_ray"], "{:.1f}"),
                _f(r["train_evals_per_ray"], "{:.1f}"),
                _f(r["samples_per_s"] / 1e6 if r["samples_per_s"] else None, "{:.3f}"),
                _f(r["steps_per_s"], "{:.2f}"),
                str(r["steps"]),
                _f(r["peak_rss_mb"], "{:.0f}"),
                _f(r["train_rss_delta_mb"], "{:.0f}"),
            ]
        )
    md = [
        "# Benchmark: run time against error\n",
        f"- date: {datetime.datetime.now().strftime('%Y-%m-%d %H:%M')}",
        f"- CPU: {_cpu_model()} ({os.cpu_count()} cores visible; flags {', '.join(_cpu_flags()) or '-'}); "
        f"torch {torch.__version__}, {args.threads} threads",
        f"- command: `{cmd}`",
        f"- scenes {args.size}x{args.size}, {args.views} train / {args.test_views} test views; "
        f"budget {args.budget:g} s "
        f"per configuration; total wall time of the run {elapsed / 60:.1f} min",
        "- the machine was shared with other jobs: absolute speeds are noisy, configurations ran one after "
        "another in the same session\n",
        "## PSNR against training time\n",
        f"PSNR@T: mean over {args.eval_views} test views of the PSNR on a fixed random subset of "
        f"{args.eval_pixels} pixels (the same for every configuration), at the first step whose training "
        "time reaches T. Final: all test views (whole images; * = a random pixel subset of all test "
        "views, where whole images would take too long). t→X dB: interpolated in log-time between "
        "evaluations.\n",
        _table(head, rows),
        "",
    ]
    return md


def _md_kornia(summary: dict, args) -> list[str]:
    """default against kornia.nerf at the largest report time within the budget."""
    md: list[str] = []
    # kornia vs default
    kk = []
    by = {(r["scene"], r["config"]): r for r in summary["rows"]}
    tk = str(max(t for t in summary["times"] if t <= args.budget))
    for (s, c), r in by.items():
        if c == "kornia" and (s, "default") in by:
            d = by[(s, "default")]
            a, b = d["psnr_at"].get(tk), r["psnr_at"].get(tk)
            kk.append(
                [
                    s,
                    _f(a),
                    _f(b),
                    _f(a - b if a is not None and b is not None else None),
                    _f(d["final_psnr"]),
                    _f(r["final_psnr"]),
                ]
            )
    if kk:
        md += [
            f"## default vs kornia.nerf at {float(tk):g} s\n",
            _table(
                [
                    "scene",
                    f"default PSNR@{float(tk):g}s",
                    f"kornia PSNR@{float(tk):g}s",
                    "difference dB",
                    "default final",
                    "kornia final",
                ],
                kk,
            ),
            "",
        ]
    return md


def _md_dense(summary: dict) -> list[str]:
    """Dense marching against default at equal iterations."""
    md: list[str] = []
    if summary["dense"]:
        md += [
            "## Dense marching at equal iterations\n",
            "grid-dense (every sample of every ray inside the box: 64 coarse + 128 fine) against default "
            "(occupancy, early stop, colour skip), both trained for the same iterations with the same seed; "
            "all test views. Evaluations are density evaluations (coarse + fine passes) per ray, over all "
            "test rays (rays that miss the box count 0 in both). Target: ratio <= 8 %, loss <= 0.2 dB.\n",
            _table(
                [
                    "scene",
                    "iters",
                    "PSNR dense",
                    "PSNR default",
                    "loss dB",
                    "evals/ray dense",
                    "evals/ray default",
                    "ratio",
                    "ratio vs 192/ray",
                    "train s dense",
                    "train s default",
                ],
                [
                    [
                        d["scene"],
                        str(d["iters"]),
                        _f(d["dense_psnr"]),
                        _f(d["default_psnr"]),
                        _f(d["psnr_loss_db"]),
                        _f(d["dense_evals_per_ray"], "{:.1f}"),
                        _f(d["default_evals_per_ray"], "{:.1f}"),
                        _f(100 * d["ratio"], "{:.1f} %"),
                        _f(100 * d["ratio_vs_nominal"], "{:.1f} %"),
                        _f(d["dense_train_s"], "{:.0f}"),
                        _f(d["default_train_s"], "{:.0f}"),
                    ]
                    for d in summary["dense"]
                ],
            ),
            "",
        ]
    return md


def _md_probe(summary: dict) -> list[str]:
    """Train-step throughput against the bare field."""
    md: list[str] = []
    pr = [r for r in summary["rows"] if r["probe"]]
    if pr:
        md += [
            "## Train-step throughput against the bare field\n",
            "At the last evaluation time, inside the callback (clock stopped): the bare field is one "
            "forward+backward of `model.fine` (density and colour) on N uniform points in the box, N = the "
            "mean density evaluations per step over the last 20 steps; the step time is the mean of the last "
            "32 training steps (occupancy updates included). ratio = bare time / step time = step "
            "throughput / bare-field throughput on the same N. Target: >= 60 %.\n",
            _table(
                ["scene", "config", "N samples/step", "step ms", "bare field ms", "ratio"],
                [
                    [
                        r["scene"],
                        r["config"],
                        str(r["probe"]["samples_per_step"]),
                        _f(1e3 * r["probe"]["step_s"], "{:.0f}"),
                        _f(1e3 * r["probe"]["bare_s"], "{:.0f}"),
                        _f(100 * r["probe"]["ratio"], "{:.0f} %"),
                    ]
                    for r in pr
                ],
            ),
            "",
        ]
    return md


def _md_mesh(summary: dict) -> list[str]:
    """Mesh extraction of the default config."""
    md: list[str] = []
    mr = [(r["scene"], k, v) for r in summary["rows"] if r["mesh"] for k, v in r["mesh"].items()]
    if mr:
        md += [
            "## Mesh extraction (default config: `eval mesh` with its defaults)\n",
            _table(
                ["scene", "res", "total s", "faces", "F-score (1 %)", "Chamfer-L1"],
                [
                    [
                        s,
                        k,
                        _f(v.get("total_s"), "{:.1f}"),
                        str(v.get("faces", v.get("error", "-"))),
                        _f(v.get("fscore"), "{:.3f}"),
                        _f(v.get("chamfer_l1"), "{:.4f}"),
                    ]
                    for s, k, v in mr
                ],
            ),
            "",
        ]
    return md


def _md_failed(summary: dict) -> list[str]:
    """The jobs that failed, one line each."""
    md: list[str] = []
    if summary["failed"]:
        md += (
            ["## Failed jobs\n"]
            + [f"- {f['kind']} {f['scene']} {f['config']}: {f['error']}" for f in summary["failed"]]
            + [""]
        )
    return md


def write_all(results: list[dict], args, out: Path, cmd: str, elapsed: float) -> None:
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(results, args.budget)
    meta = {
        "command": cmd,
        "args": {k: v for k, v in vars(args).items() if k != "worker"},
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "elapsed_s": elapsed,
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
    }
    (out / "results.json").write_text(json.dumps({"meta": meta, "summary": summary, "jobs": results}, indent=1))
    md = markdown(summary, args, cmd, elapsed)
    (out / "results.md").write_text(md)
    plot(summary["rows"], results, out / "psnr_vs_time.png")
    print(md)
