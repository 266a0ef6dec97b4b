#!/usr/bin/env python3
"""Side-by-side protocol table from `roverfly-eval run` folders (their summary.csv).

usage: table.py NAME=EVAL_DIR ...
Rows: tracking and impulses (total payload RMSE over all episodes, completed of N), hover
(e_ss over completed episodes, settled within the band of N). Standard library only.
"""
import csv
import sys
from pathlib import Path

ROWS = [
    ("tracking, no payload", "tracking/no_payload"),
    ("impulses, no payload", "impulses/no_payload"),
    ("tracking, l = 1 m, m_P = 0.2 kg", "tracking/payload"),
    ("impulses, payload", "impulses/payload"),
    ("hover, no payload: e_ss, settled", "hover/no_payload"),
    ("hover, payload: e_ss, settled", "hover/payload"),
]


def main(argv):
    cols = []
    for spec in argv:
        name, d = spec.split("=", 1)
        with open(Path(d) / "summary.csv", newline="") as f:
            cols.append((name, {r["suite"]: r for r in csv.DictReader(f)}))
    print("| | " + " | ".join(n for n, _ in cols) + " |")
    print("|---|" + "---|" * len(cols))
    for label, suite in ROWS:
        cells = []
        for _, s in cols:
            r = s.get(suite)
            if r is None:
                cells.append("n/a")
            elif suite.startswith("hover"):
                e = r["steady_state_error"]
                e = f"{float(e) * 100:.2f} cm" if e else "n/a"
                cells.append(f"{e}, {r['settled']}/{r['episodes']}")
            else:
                cells.append(f"{float(r['rmse']) * 100:.2f} cm, {r['completed']}/{r['episodes']}")
        print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
