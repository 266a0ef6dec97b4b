#!/usr/bin/env python3
"""Failure rates on a large held-out set of starts, and the paired comparison of two policies
flown from the same starts. Each EVAL_DIR is a `roverfly-eval run` output folder (its
episodes.csv, or episodes.csv.gz). Standard library only.

usage: heldout.py [--suite tracking/payload] NAME=EVAL_DIR ... [--pair A B ...]
"""
import csv
import gzip
import math
import sys
from pathlib import Path


def episodes(d):
    d = Path(d)
    plain = d / "episodes.csv"
    if plain.exists():
        f = open(plain, newline="")
    else:
        f = gzip.open(d / "episodes.csv.gz", "rt", newline="")
    with f:
        return list(csv.DictReader(f))


def main(argv):
    suite = "tracking/payload"
    if argv[:1] == ["--suite"]:
        suite, argv = argv[1], argv[2:]
    pairs = []
    if "--pair" in argv:
        i = argv.index("--pair")
        rest = argv[i + 1 :]
        pairs = list(zip(rest[::2], rest[1::2]))
        argv = argv[:i]
    failed = {}
    print(f"| policy | {suite}: failed | rate ± binomial s.e. |")
    print("|---|---|---|")
    for spec in argv:
        name, d = spec.split("=", 1)
        rows = [r for r in episodes(d) if r["suite"] == suite]
        if not rows:
            sys.exit(f"{d}: no episodes of suite {suite}")
        failed[name] = {int(r["stream"]) for r in rows if r["end"] != "truncated"}
        q = len(failed[name]) / len(rows)
        se = math.sqrt(q * (1 - q) / len(rows))
        print(f"| {name} | {len(failed[name])} of {len(rows)} | {100 * q:.1f} ± {100 * se:.1f} % |")
    for a, b in pairs:
        fa, fb = failed[a], failed[b]
        print(
            f"\n{b} against {a} (same starts): lost by both {len(fa & fb)}, "
            f"completed by {b} only {len(fa - fb)}, by {a} only {len(fb - fa)}"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
