"""Summarise the episodes flown in the original environment (run_original.py's CSV files in
this folder): episodes lost, when and why, and the payload RMSE of the completed episodes.

    python3 docs/results/reference-policy/original-env/summarise.py
"""
import csv
import statistics as st
from pathlib import Path

HERE = Path(__file__).resolve().parent
GROUPS = {
    "published, no payload": "published-nopayload-seed*.csv",
    "nopayload-86m, no payload": "np86-nopayload-seed*.csv",
    "published, 1 m / 0.2 kg": "published-payload-seed*.csv",
    "nopayload-86m, 1 m / 0.2 kg": "np86-payload-seed*.csv",
    "nopayload-86m, 1 m / 0.2 kg, delay queue cleared at each reset": "np86-payload-freshqueue-seed*.csv",
}
BINS = [(0.5, "< 0.5 s"), (1.0, "0.5–1 s"), (5.0, "1–5 s"), (20.0, "5–20 s"), (1e9, "≥ 20 s")]


def main():
    print("| policy, condition | episodes | lost | lost by time | causes | RMSE, completed: mean / median [cm] |")
    print("|---|---|---|---|---|---|")
    for name, pattern in GROUPS.items():
        rows = []
        for f in sorted(HERE.glob(pattern)):
            with open(f, newline="") as fh:
                rows += list(csv.DictReader(fh))
        if not rows:
            continue
        lost = [r for r in rows if r["end"] != "truncated"]
        done = [float(r["rmse"]) for r in rows if r["end"] == "truncated"]
        bins = {}
        for r in lost:
            t = float(r["end_time"])
            label = next(lab for hi, lab in BINS if t < hi)
            bins[label] = bins.get(label, 0) + 1
        causes = {}
        for r in lost:
            causes[r["end"]] = causes.get(r["end"], 0) + 1
        by_time = ", ".join(f"{bins[lab]} {lab}" for _, lab in BINS if lab in bins) or "none"
        why = ", ".join(f"{v} {k}" for k, v in sorted(causes.items())) or "none"
        print(
            f"| {name} | {len(rows)} | {len(lost)} ({100 * len(lost) / len(rows):.1f} %) | {by_time} | {why} | "
            f"{100 * st.mean(done):.2f} / {100 * st.median(done):.2f} |"
        )


if __name__ == "__main__":
    main()
