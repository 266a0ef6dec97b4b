#!/usr/bin/env python3
"""Summarises the precision-parity runs of run.sh: the deterministic evaluation's payload RMSE
and failure fraction per seed at 1, 2 and 4 M env steps, mean and spread per precision (a
Markdown table on stdout), and both learning curves in one PNG. Each figure is the mean of the
evaluations within ±0.2 M env steps of the mark (about 10 evaluations of 16 episodes; one
evaluation alone is noisy), the 4 M one over the last 0.4 M.

    python3 docs/results/precision-parity/summarise.py RUNS_DIR [OUT.png]

RUNS_DIR holds the run folders, or their `<run>.csv.gz` metrics (the committed
docs/results/precision-parity/metrics/).

Needs matplotlib for the PNG (pip install matplotlib)."""
import csv
import gzip
import os
import statistics
import sys


def read(run):
    """A run folder's metrics.csv (or .csv.gz), or a `<run>.csv.gz` file itself."""
    path = run if run.endswith(".csv.gz") else os.path.join(run, "metrics.csv")
    opener = gzip.open if path.endswith(".gz") else open
    if not os.path.exists(path):
        path += ".gz"
        opener = gzip.open
    series = {}
    with opener(path, "rt") as f:
        for row in csv.DictReader(f):
            series.setdefault(row["tag"], []).append(
                (int(row["step"]), float(row["wall_time"]), float(row["value"]))
            )
    return series


def at(points, step, half=200_000):
    """The mean value of the points within `half` env steps of `step` (the last 2·half when
    `step` is past the end), as a (step, wall, value) triple."""
    last = points[-1][0]
    lo, hi = (step - half, step + half) if step + half <= last else (last - 2 * half, last)
    w = [p for p in points if lo <= p[0] <= hi] or [min(points, key=lambda p: abs(p[0] - step))]
    return (step, w[-1][1], sum(p[2] for p in w) / len(w))


def main():
    runs_dir = sys.argv[1]
    out = sys.argv[2] if len(sys.argv) > 2 else os.path.join(os.path.dirname(__file__), "learning_curves.png")
    entries = sorted(d for d in os.listdir(runs_dir) if d.startswith("hover-"))
    data = {d.removesuffix(".csv.gz"): read(os.path.join(runs_dir, d)) for d in entries}
    runs = sorted(data)
    marks = [1_000_000, 2_000_000, 4_000_000]
    print("| run | " + " | ".join(f"RMSE at {m // 1_000_000} M (cm)" for m in marks)
          + " | " + " | ".join(f"failures at {m // 1_000_000} M" for m in marks) + " | wall (s) | env steps/s |")
    print("|---" * (2 + 2 * len(marks) + 1) + "|")
    table = {}
    for d in runs:
        s = data[d]
        rm = [at(s["eval/payload_rmse"], m) for m in marks]
        ff = [at(s["eval/failure_fraction"], m) for m in marks]
        sps = s["charts/SPS"]
        t0 = s["charts/SPS"][0][1]
        wall = sps[-1][1] - t0
        table[d] = ([p[2] * 100 for p in rm], [p[2] for p in ff])
        print(f"| {d} | " + " | ".join(f"{p[2] * 100:.2f}" for p in rm) + " | "
              + " | ".join(f"{p[2]:.3f}" for p in ff) + f" | {wall:.0f} | {sps[-1][0] / max(wall, 1e-9):.0f} |")
    for prec in ["f32", "bf16"]:
        rows = [v for k, v in table.items() if f"-{prec}-" in k]
        if len(rows) < 2:
            continue
        cells = []
        for i in range(len(marks)):
            xs = [r[0][i] for r in rows]
            cells.append(f"{statistics.mean(xs):.2f} ± {statistics.stdev(xs):.2f} [{min(xs):.2f}, {max(xs):.2f}]")
        for i in range(len(marks)):
            xs = [r[1][i] for r in rows]
            cells.append(f"{statistics.mean(xs):.3f} [{min(xs):.3f}, {max(xs):.3f}]")
        print(f"| **{prec}**, mean ± sd [min, max] of {len(rows)} seeds | " + " | ".join(cells) + " | | |")
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib missing: no PNG)", file=sys.stderr)
        return
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.5))
    colors = {"f32": "tab:blue", "bf16": "tab:orange"}
    for d in runs:
        prec = "bf16" if "-bf16-" in d else "f32"
        s = data[d]
        ev = s["eval/payload_rmse"]
        t0 = s["charts/SPS"][0][1]
        ax[0].plot([p[0] / 1e6 for p in ev], [p[2] * 100 for p in ev], color=colors[prec], alpha=0.8, label=d)
        ax[1].plot([(p[1] - t0) / 60 for p in ev], [p[2] * 100 for p in ev], color=colors[prec], alpha=0.8, label=d)
        ff = s["eval/failure_fraction"]
        ax[2].plot([p[0] / 1e6 for p in ff], [p[2] for p in ff], color=colors[prec], alpha=0.8, label=d)
    ax[0].set(xlabel="env steps (M)", ylabel="evaluation payload RMSE (cm)", yscale="log",
              title="hover.toml: deterministic evaluation")
    ax[1].set(xlabel="wall clock (min, 2-core VM)", ylabel="evaluation payload RMSE (cm)", yscale="log",
              title="the same against time")
    ax[2].set(xlabel="env steps (M)", ylabel="failure fraction", title="evaluation failures")
    for a in ax:
        a.grid(alpha=0.3)
    ax[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    print(f"\n{out}", file=sys.stderr)


if __name__ == "__main__":
    main()
