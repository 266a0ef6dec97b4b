#!/usr/bin/env python3
"""One row per evaluated run: the headline figures of `roverfly-eval run` (summary.csv and
grid.csv of each EVAL_DIR), as a Markdown table. Standard library only.

usage: summarise.py NAME=EVAL_DIR [NAME=EVAL_DIR ...]
"""
import csv
import sys
from pathlib import Path


def read(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def num(x):
    return float(x) if x not in ("", None) else None


def row(name, d):
    s = {r["suite"]: r for r in read(d / "summary.csv")}
    g = read(d / "grid.csv")
    out = [name]
    for suite in ("tracking/no_payload", "tracking/payload", "impulses/payload"):
        r = s[suite]
        out.append(f"{100 * num(r['rmse']):.2f} ({r['completed']}/{r['episodes']})")
    for suite in ("hover/no_payload", "hover/payload"):
        r = s[suite]
        ess = num(r["steady_state_error"])
        ratio = num(r["settling_ratio"])
        out.append(
            f"{100 * ess:.2f}, {r['settled'] or 0}/{r['episodes']}"
            + (f", {ratio:.2f}" if ratio is not None else "")
        )
    cells = [r for r in g if r["suite"].startswith("grid_tracking")]
    bad = [r for r in cells if int(r["failures"]) > 0]
    fails = sum(int(r["failures"]) for r in cells)
    worst = max(cells, key=lambda r: num(r["rmse"]))
    out.append(f"{len(bad)} cells, {fails} eps")
    out.append(f"{100 * num(worst['rmse']):.1f} ({worst['suite'].split('/')[1]})")
    return out


def main():
    head = [
        "run",
        "track no payload [cm]",
        "track payload [cm]",
        "impulses payload [cm]",
        "hover no payload e_ss [cm], settled, T_s/T_n",
        "hover payload e_ss [cm], settled, T_s/T_n",
        "grid failures",
        "worst grid cell [cm]",
    ]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for arg in sys.argv[1:]:
        name, _, d = arg.partition("=")
        print("| " + " | ".join(row(name, Path(d))) + " |")


if __name__ == "__main__":
    main()
