#!/usr/bin/env python3
"""One row per evaluated run: the headline figures of `roverfly-eval run` (summary.csv and
grid.csv of each EVAL_DIR), as a Markdown table. Standard library only.

usage: summarise.py NAME=EVAL_DIR [NAME=EVAL_DIR ...]
       summarise.py --aggregate EVAL_DIR ...   (mean ± sd of each headline figure)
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
        after = num(r.get("rmse_after_start"))
        out.append(
            f"{100 * num(r['rmse']):.2f} ({r['completed']}/{r['episodes']})"
            + (f"; {100 * after:.2f}" if after is not None else "")
        )
    for suite in ("hover/no_payload", "hover/payload"):
        r = s[suite]
        ess = num(r["steady_state_error"])
        ratio = num(r["settling_ratio"])
        out.append(
            (f"{100 * ess:.2f}" if ess is not None else "—")
            + f", {r['settled'] or 0}/{r['episodes']}"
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
        "track no payload [cm] (completed); after 5 s",
        "track payload [cm] (completed); after 5 s",
        "impulses payload [cm] (completed); after 5 s",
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



def headline(d):
    """The headline figures of one evaluation, as numbers."""
    s = {r["suite"]: r for r in read(d / "summary.csv")}
    g = [r for r in read(d / "grid.csv") if r["suite"].startswith("grid_tracking")]
    f = {}
    for key, suite in (("no payload", "tracking/no_payload"), ("payload", "tracking/payload")):
        r = s[suite]
        f[f"tracking {key}, RMSE [cm]"] = 100 * num(r["rmse"])
        f[f"tracking {key}, completed of 16"] = int(r["completed"])
        f[f"tracking {key}, RMSE after 5 s (completed) [cm]"] = 100 * num(r["rmse_after_start"])
    for key, suite in (("no payload", "hover/no_payload"), ("payload", "hover/payload")):
        r = s[suite]
        f[f"hover {key}, e_ss [cm]"] = 100 * num(r["steady_state_error"])
        f[f"hover {key}, settled within 1 cm of 16"] = int(r["settled"] or 0)
        if num(r["settling_ratio"]) is not None:
            f[f"hover {key}, T_s/T_n"] = num(r["settling_ratio"])
    f["grid cells with failures of 25"] = sum(1 for r in g if int(r["failures"]) > 0)
    return f


def aggregate(dirs):
    """Mean ± sample standard deviation (min–max) of every headline figure over `dirs`."""
    import statistics

    rows = [headline(Path(d)) for d in dirs]
    print(f"| figure | mean ± sd over {len(rows)} evaluations | min | max |")
    print("|---|---|---|---|")
    for k in rows[0]:
        v = [r[k] for r in rows if k in r]
        sd = statistics.stdev(v) if len(v) > 1 else 0.0
        print(f"| {k} | {statistics.mean(v):.2f} ± {sd:.2f} | {min(v):.2f} | {max(v):.2f} |")


if __name__ == "__main__" and len(sys.argv) > 1 and sys.argv[1] == "--aggregate":
    aggregate(sys.argv[2:])
    sys.exit(0)


if __name__ == "__main__":
    main()
