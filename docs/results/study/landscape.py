#!/usr/bin/env python3
"""How far along the way from the policy's flight to the saving one a held-out payload start
has to go before it completes. Reads `demos/recover-heldout-idle42zen5-refine20/` (row
42-bf16's 60 held-out failures searched with `--refine 20`, each saved flight flown again with
its correction times 0, 0.1, ..., 1.5: `scaled.csv`) and splits the starts into the core that
every row 42 policy loses (`core.py`) and the others. Standard library only; run from the
repository root.

usage: landscape.py
"""
import collections
import csv
import gzip
import json
import math
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
import core  # noqa: E402

DIR = core.STUDY / "demos/recover-heldout-idle42zen5-refine20"


def main():
    fam = {k: core.lost(v) for k, v in core.family().items()}
    the_core = set.intersection(*fam.values())
    with open(DIR / "scaled.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    by = collections.defaultdict(dict)
    for r in rows:
        by[r["stream"]][float(r["scale"])] = r
    scales = sorted({float(r["scale"]) for r in rows})
    with gzip.open(DIR / "recoveries.json.gz", "rt") as f:
        recs = {str(r["stream"]): r for r in json.load(f)["recoveries"]}
    for label, keys in (
        ("core", sorted(s for s in by if s in the_core)),
        ("other", sorted(s for s in by if s not in the_core)),
    ):
        print(f"{label}: {len(keys)} saved starts")
        for a in scales:
            done = sum(by[s][a]["completed"] == "true" for s in keys)
            ends = [float(by[s][a]["end_time"]) for s in keys if by[s][a]["completed"] != "true"]
            margin = statistics.median(float(by[s][a]["window_margin"]) for s in keys)
            end = f"{statistics.median(ends):.2f} s" if ends else "-"
            print(f"  x{a:<4}: {done:2} of {len(keys)} complete; the others end at a median "
                  f"{end}; window margin median {margin:.3f}")
        smallest = [min([a for a in scales if by[s][a]["completed"] == "true"] or [math.inf])
                    for s in keys]
        q = statistics.quantiles(smallest, n=4)
        print(f"  smallest completing factor: median {statistics.median(smallest)}, "
              f"quartiles {q[0]:.2f}-{q[2]:.2f}")
        # The correction over the first 0.45 s (9 knots of 50 ms): its mean per entry.
        thrust, largest_rate = [], []
        for s in keys:
            c = recs[s]["correction"]
            k = min(9, len(c) // 4)
            mean = [statistics.mean(c[4 * i + j] for i in range(k)) for j in range(4)]
            thrust.append(mean[0])
            largest_rate.append(max(abs(x) for x in mean[1:]))
        print(f"  correction's mean over the first 0.45 s: thrust median {statistics.median(thrust):+.2f}; "
              f"largest body-rate entry median {statistics.median(largest_rate):.2f}")


if __name__ == "__main__":
    main()
