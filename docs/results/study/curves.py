#!/usr/bin/env python3
"""The in-training evaluation (`eval/payload_rmse`: 16 held-out episodes of the training
distribution, deterministic policy, every 10 updates) of several runs against env steps and
against wall-clock seconds, in one PNG; each curve is a moving mean over 5 evaluations. The
wall clock leaves out the time a run stood stopped before a `--resume`.

    python3 docs/results/study/curves.py OUT.png LABEL=RUN_DIR_OR_METRICS_CSV_GZ ...

Needs matplotlib (pip install matplotlib)."""
import csv
import gzip
import os
import sys

# Longer than this without a metrics row, a run was stopped (and later resumed).
PAUSE_SECONDS = 120


def read(src):
    path = src if src.endswith((".csv", ".csv.gz")) else os.path.join(src, "metrics.csv")
    if not os.path.exists(path) and os.path.exists(path + ".gz"):
        path += ".gz"
    opener = gzip.open if path.endswith(".gz") else open
    t0 = None
    prev = None
    paused = 0.0
    pts = []
    with opener(path, "rt") as f:
        for row in csv.DictReader(f):
            t = float(row["wall_time"])
            t0 = t if t0 is None else t0
            # A run stopped and resumed later writes nothing in between: the gap is not
            # training time (rows come several times a second while a run trains).
            if prev is not None and t - prev > PAUSE_SECONDS:
                paused += t - prev
            prev = t
            if row["tag"] == "eval/payload_rmse":
                pts.append((int(row["step"]), t - t0 - paused, float(row["value"])))
    return pts


def smooth(v, k=5):
    out = []
    for i in range(len(v)):
        w = v[max(0, i - k + 1) : i + 1]
        out.append(sum(w) / len(w))
    return out


def main():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = sys.argv[1]
    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for arg in sys.argv[2:]:
        label, _, src = arg.partition("=")
        pts = read(src)
        steps = [p[0] / 1e6 for p in pts]
        secs = [p[1] / 60 for p in pts]
        rmse = smooth([100 * p[2] for p in pts])
        a.plot(steps, rmse, label=label)
        b.plot(secs, rmse, label=label)
    xlabel = "wall clock [min], 2-core VM, two runs sharing it"
    for ax, x in ((a, "env steps [M]"), (b, xlabel)):
        ax.set_xlabel(x)
        ax.grid(alpha=0.3)
        ax.axhline(1.6, color="k", ls=":", lw=1)
        ax.axhline(3.4, color="k", ls="--", lw=1)
    a.set_ylabel("in-training evaluation payload RMSE [cm]")
    a.set_ylim(0, 25)
    a.legend()
    b.text(0.01, 1.7, "paper, no payload (1.6 cm)", fontsize=8)
    b.text(0.01, 3.5, "paper, l = 1 m, 0.2 kg (3.4 cm)", fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main()
