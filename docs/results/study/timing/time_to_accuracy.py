#!/usr/bin/env python3
"""Protocol accuracy against env steps and wall-clock minutes, from one timed run's kept
checkpoints: the run's `metrics.csv[.gz]` gives each update's time since the learner started
(env steps / `charts/SPS`, the learner's own rate since its start), and one evaluation folder
per checkpoint (`roverfly-eval run RUN/checkpoints/update-N --suites tracking --out
EVALS/update-N`) gives its tracking RMSE at the paper's two conditions.

    python3 docs/results/study/timing/time_to_accuracy.py RUN[,RUN2...] EVALS OUT.png [BATCH]

BATCH is the env steps per update (the default recipe's 4 096). RUN2... are other timed runs of
the same training (same seed, configuration and update threads, so the same policies to the
bit): their clocks are printed beside the first's, which the plot uses. Prints a Markdown
table, the first checkpoint at or under the paper's no-payload figure with every episode
completed, and the first from which every later one is. Needs matplotlib (pip install
matplotlib)."""
import csv
import gzip
import os
import sys


def seconds_at(run):
    path = os.path.join(run, "metrics.csv")
    if not os.path.exists(path):
        path += ".gz"
    opener = gzip.open if path.endswith(".gz") else open
    out = {}
    with opener(path, "rt") as f:
        for row in csv.DictReader(f):
            if row["tag"] == "charts/SPS":
                step = int(row["step"])
                out[step] = step / float(row["value"])
    return out


def evaluations(evals, batch):
    rows = []
    for name in sorted(os.listdir(evals)):
        summary = os.path.join(evals, name, "summary.csv")
        if not name.startswith("update-") or not os.path.exists(summary):
            continue
        step = int(name.split("-")[1]) * batch
        with open(summary) as f:
            by = {r["suite"]: r for r in csv.DictReader(f)}
        np_, p = by["tracking/no_payload"], by["tracking/payload"]
        rows.append(
            (
                step,
                float(np_["rmse"]),
                int(np_["completed"]),
                float(p["rmse"]),
                int(p["completed"]),
                float(p["rmse_after_start"] or "nan"),
                int(np_["episodes"]),
            )
        )
    return rows


def main():
    runs, evals, out = sys.argv[1:4]
    batch = int(sys.argv[4]) if len(sys.argv) > 4 else 4096
    clocks = [seconds_at(r) for r in runs.split(",")]
    secs = clocks[0]
    rows = evaluations(evals, batch)
    if not rows:
        sys.exit(f"no update-N/summary.csv under {evals}")
    print("| update | env steps [M] | wall clock [min] | no payload [cm] (completed) "
          "| 1 m / 0.2 kg [cm] (completed) | the same after 5 s [cm] |")
    print("|---|---|---|---|---|---|")
    first = None
    since = None
    pts = []
    for step, r0, c0, r1, c1, a1, n in rows:
        minutes = " / ".join(f"{c[step] / 60:.1f}" for c in clocks)
        pts.append((step / 1e6, secs[step] / 60, 100 * r0, 100 * r1, 100 * a1))
        print(f"| {step // batch} | {step / 1e6:.2f} | {minutes} | {100 * r0:.2f} ({c0}/{n}) "
              f"| {100 * r1:.2f} ({c1}/{n}) | {100 * a1:.2f} |")
        met = r0 <= 0.016 and c0 == n
        if met and first is None:
            first = (step, minutes)
        if met and since is None:
            since = (step, minutes)
        if not met:
            since = None
    for what, at in (("first checkpoint", first), ("every checkpoint from", since)):
        if at:
            print(f"\n{what} at or under 1.6 cm without payload, all completed: "
                  f"{at[0] / 1e6:.2f} M env steps, {at[1]} min")
        else:
            print(f"\n{what}: none at or under 1.6 cm without payload, all completed")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharey=True)
    for ax, k, xlabel in (
        (axes[0], 0, "env steps [M]"),
        (axes[1], 1, "wall clock [min] since the learner started, idle 2-core VM"),
    ):
        x = [p[k] for p in pts]
        ax.plot(x, [p[2] for p in pts], "o-", ms=3, label="no payload")
        ax.plot(x, [p[3] for p in pts], "o-", ms=3, label="l = 1 m, 0.2 kg")
        ax.plot(x, [p[4] for p in pts], "o-", ms=3, label="l = 1 m, 0.2 kg, after 5 s")
        ax.axhline(1.6, color="k", ls=":", lw=1)
        ax.axhline(3.4, color="k", ls="--", lw=1)
        ax.set_xlabel(xlabel)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("protocol tracking RMSE [cm], 16 episodes")
    axes[0].set_ylim(0, 25)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(out, dpi=110)


if __name__ == "__main__":
    main()
