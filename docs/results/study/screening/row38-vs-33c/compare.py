#!/usr/bin/env python3
"""Row 38 against row 33c, three training seeds each, on the two larger evaluations in this
folder: the full (m_P, l) grid at 16 episodes per cell (seed 9400001) and the tracking and
hover suites at 64 episodes per condition (seed 9500003). Standard library only.

usage: compare.py   (run from anywhere)
"""
import csv
from pathlib import Path

HERE = Path(__file__).resolve().parent


def read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def grid(name):
    g = read(HERE / name / "grid.csv")
    tr = [r for r in g if r["suite"].startswith("grid_tracking")]
    hv = [r for r in g if r["suite"].startswith("grid_hover")]
    fails = sum(int(r["failures"]) for r in tr)
    hfails = sum(int(r["failures"]) for r in hv)
    cells = sum(1 for r in tr + hv if int(r["failures"]) > 0)
    rmse = 100 * sum(float(r["rmse"]) for r in tr) / len(tr)
    settled = sum(int(r["settled"] or 0) for r in hv)
    return fails, hfails, cells, rmse, settled


def protocol(name):
    s = {r["suite"]: r for r in read(HERE / name / "summary.csv")}
    hp, hn = s["hover/payload"], s["hover/no_payload"]
    tp, tn = s["tracking/payload"], s["tracking/no_payload"]
    return (
        int(hp["settled"]), float(hp["settling_ratio"]), 100 * float(hp["steady_state_error"]),
        int(hn["settled"]), 100 * float(tp["rmse"]), int(tp["completed"]),
        100 * float(tp["rmse_after_start"]), 100 * float(tn["rmse"]), int(tn["completed"]),
    )


def main():
    print("| policy | grid tracking failures of 400 | grid hover failures of 400 | cells with a failure of 50 | mean cell tracking RMSE [cm] | grid hovers settled of 400 |")
    print("|---|---|---|---|---|---|")
    for k in ("33c", "38"):
        for s in (1, 2, 3):
            f, hf, c, r, st = grid(f"{k}-s{s}")
            print(f"| {k} seed {s} | {f} | {hf} | {c} | {r:.2f} | {st} |")
    print()
    print("| policy | payload hover settled of 64 | T_s/T_n | e_ss [cm] | no-payload hover settled | payload tracking [cm] (completed) | after 5 s [cm] | no-payload tracking [cm] (completed) |")
    print("|---|---|---|---|---|---|---|---|")
    for k in ("33c", "38"):
        for s in (1, 2, 3):
            p = protocol(f"th64-{k}-s{s}")
            print(f"| {k} seed {s} | {p[0]} | {p[1]:.2f} | {p[2]:.2f} | {p[3]} | {p[4]:.2f} ({p[5]}) | {p[6]:.2f} | {p[7]:.2f} ({p[8]}) |")


if __name__ == "__main__":
    main()
