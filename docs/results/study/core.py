#!/usr/bin/env python3
"""The held-out payload starts that every policy of row 42's family loses, and whether the
search saves them. Reads the committed held-out evaluations (seed 7300001, 1 000 payload starts,
4 s) of the 21 policies named below and row 42-bf16's `recover` output on the same starts.
Standard library only; run from the repository root.

usage: core.py [NAME=EVAL_DIR ...]   (extra policies: how many of the core each one loses)
"""
import collections
import csv
import gzip
import statistics
import sys
from pathlib import Path

STUDY = Path("docs/results/study")
HELD = STUDY / "demos/heldout-seed7300001"
RECOVER = STUDY / "demos/recover-heldout-idle42zen5/recoveries.csv"


def lost(d):
    d = Path(d)
    p = d / "episodes.csv.gz"
    f = gzip.open(p, "rt", newline="") if p.exists() else open(d / "episodes.csv", newline="")
    with f:
        rows = [r for r in csv.DictReader(f) if r["suite"] == "tracking/payload"]
    if len(rows) != 1000:
        sys.exit(f"{d}: {len(rows)} payload episodes, not the 1 000 held-out starts")
    return {r["stream"] for r in rows if r["end"] != "truncated"}


def family():
    ablation = Path("docs/results/eval/ablation-final/row41/heldout")
    p = {f"c-h1-s{i}": ablation / f"c-h1-s{i}" for i in (1, 2, 3)}
    for n in [
        "b42bf16-s2", "b42bf16-s3", "c42zen5-s1", "dagger42-s1", "dagger42-s2", "dagger42-s3",
        "rt42-s1", "rt42-s2", "rt42-s3", "lr6-s1", "ep10-s1", "clip2-s1", "mb512-s1",
        "lam95-s1", "ent01-s1", "long42-24m-s1",
    ]:
        p[n] = HELD / n
    p["idle-42"] = STUDY / "timing/idle-42/heldout"
    p["idle-42-zen5"] = STUDY / "timing/idle-42-zen5/heldout"
    return p


def describe(label, keys, rec):
    med = lambda k: statistics.median(float(rec[s][k]) for s in keys)
    print(
        f"{label}: {len(keys)} starts, median tilt {med('cable_tilt_deg'):.1f} deg "
        f"(min {min(float(rec[s]['cable_tilt_deg']) for s in keys):.1f}), quad offset "
        f"{100 * med('quad_horizontal_offset'):.0f} cm, end {med('end_time'):.2f} s, "
        f"saved {sum(rec[s]['recovered'] == 'true' for s in keys)}"
    )


def main(argv):
    fam = {k: lost(v) for k, v in family().items()}
    core = set.intersection(*fam.values())
    count = collections.Counter(s for v in fam.values() for s in v)
    sizes = sorted(len(v) for v in fam.values())
    print(f"{len(fam)} policies, each losing {sizes[0]}-{sizes[-1]} of 1 000")
    print(f"lost by all: {len(core)}; by at least three quarters: "
          f"{sum(c >= 0.75 * len(fam) for c in count.values())}; by any: {len(count)}")
    with open(RECOVER, newline="") as f:
        rec = {r["stream"]: r for r in csv.DictReader(f)}
    describe("core, among row 42-bf16's failures", sorted(core & rec.keys()), rec)
    describe("its other failures", sorted(rec.keys() - core), rec)
    it = [int(r["iterations"]) for r in rec.values() if r["recovered"] == "true"]
    print(f"saved {len(it)} of {len(rec)}, {sum(i <= 3 for i in it)} within 3 iterations (max {max(it)})")
    for spec in argv:
        name, d = spec.split("=", 1)
        mine = lost(d)
        print(f"{name}: loses {len(mine)}, of them {len(mine & core)} of the core's {len(core)}")


if __name__ == "__main__":
    main(sys.argv[1:])
