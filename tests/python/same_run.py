#!/usr/bin/env python3
"""Checks that two training runs (and optionally two evaluations) are the same run: every
metrics.csv row but the wall-clock ones (time/*, charts/SPS, eval/wall_seconds, the wall_time
column) equal, every checkpoint's weights and optimiser state byte-identical, and the
evaluations' episodes.csv, summary.csv and grid.csv byte-identical.

Usage: same_run.py RUN_A RUN_B [EVAL_A EVAL_B]   (exit 1 on the first difference)
Used to show that a refactoring leaves behaviour bitwise unchanged: train and evaluate the
smoke configuration with the old build and the new one, then compare.
"""
import csv
import filecmp
import pathlib
import sys

WALL_CLOCK_TAGS = ("charts/SPS", "eval/wall_seconds")


def rows(run):
    with open(run / "metrics.csv", newline="") as f:
        r = csv.reader(f)
        next(r)
        return [(step, tag, value) for step, _wall, tag, value in r
                if not tag.startswith("time/") and tag not in WALL_CLOCK_TAGS]


def main(argv):
    if len(argv) not in (3, 5):
        sys.exit(__doc__)
    a, b = pathlib.Path(argv[1]), pathlib.Path(argv[2])
    ra, rb = rows(a), rows(b)
    if ra != rb:
        first = next((i for i, (x, y) in enumerate(zip(ra, rb)) if x != y), min(len(ra), len(rb)))
        print(f"metrics differ at row {first}: {ra[first:first + 1]} vs {rb[first:first + 1]} "
              f"({len(ra)} vs {len(rb)} rows)")
        return 1
    checked = [f"{len(ra)} metrics rows"]
    cks = sorted(p.name for p in (a / "checkpoints").iterdir() if p.name.startswith("update-"))
    for ck in cks:
        for f in ("policy.safetensors", "optimizer.safetensors"):
            pa, pb = a / "checkpoints" / ck / f, b / "checkpoints" / ck / f
            if not filecmp.cmp(pa, pb, shallow=False):
                print(f"{ck}/{f} differs")
                return 1
    checked.append(f"{len(cks)} checkpoints")
    if len(argv) == 5:
        ea, eb = pathlib.Path(argv[3]), pathlib.Path(argv[4])
        for f in ("episodes.csv", "summary.csv", "grid.csv"):
            if not filecmp.cmp(ea / f, eb / f, shallow=False):
                print(f"evaluation {f} differs")
                return 1
            checked.append(f)
    print("same run: " + ", ".join(checked) + " identical")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
