"""Reads a run's TensorBoard event files with the real TensorBoard and checks them against
metrics.csv: every scalar tag of the CSV is there, with the same steps and values.

Usage: python read_tensorboard.py RUN_DIR
"""

import csv
import math
import sys
from collections import defaultdict

from tensorboard.backend.event_processing.event_accumulator import EventAccumulator


def main(run_dir: str) -> int:
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    want = defaultdict(list)
    with open(f"{run_dir}/metrics.csv", newline="") as f:
        for row in csv.DictReader(f):
            want[row["tag"]].append((int(row["step"]), float(row["value"])))
    missing = sorted(set(want) - tags)
    if missing:
        print(f"tags in metrics.csv but not in TensorBoard: {missing}")
        return 1
    for tag, points in want.items():
        got = [(e.step, e.value) for e in acc.Scalars(tag)]
        if len(got) != len(points):
            print(f"{tag}: {len(got)} events in TensorBoard, {len(points)} rows in metrics.csv")
            return 1
        for (s1, v1), (s2, v2) in zip(got, points):
            if s1 != s2 or not math.isclose(v1, v2, rel_tol=1e-6, abs_tol=1e-6):
                print(f"{tag}: TensorBoard ({s1}, {v1}) vs CSV ({s2}, {v2})")
                return 1
    print(f"TensorBoard reads {len(tags)} scalar tags, {sum(map(len, want.values()))} points: all match metrics.csv")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
