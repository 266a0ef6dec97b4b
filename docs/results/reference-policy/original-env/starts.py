"""The payload starts in both simulators: how many of the 1 m / 0.2 kg starts each policy loses
in its first 2 s, when, and why, in the original environment (`MAX_SECONDS=2 run_original.py`,
the `*-payload-2s-seed*.csv` files here) and in this project's reference profile (the held-out
evaluations of 1 000 starts per seed, `../nopayload-86m/heldout-seed9700001/` and
`../nopayload-86m/heldout-seed9600001/`, `../cloned-54m/heldout-seed9600001/published/`).
For each policy: the loss rates side by side with a two-sided two-proportion z-test, the
position/velocity split, and the end times' quartiles with a two-sample Kolmogorov-Smirnov
statistic and its asymptotic p-value (standard library only).

    python3 docs/results/reference-policy/original-env/starts.py
"""
import csv
import gzip
import math
from pathlib import Path

HERE = Path(__file__).resolve().parent
POLICY = HERE.parent
HORIZON = 2.0  # s: the window compared (every payload start loss but a few is inside it)

ORIGINAL = {
    "published": "published-payload-2s-seed*.csv",
    "nopayload-86m": "np86-payload-2s-seed*.csv",
}
HERE_RUNS = {
    "published": [
        POLICY / "nopayload-86m/heldout-seed9700001/published/episodes.csv.gz",
        POLICY / "cloned-54m/heldout-seed9600001/published/episodes.csv.gz",
    ],
    "nopayload-86m": [
        POLICY / "nopayload-86m/heldout-seed9700001/np86/episodes.csv.gz",
        POLICY / "nopayload-86m/heldout-seed9600001/np86/episodes.csv.gz",
    ],
}
CAUSE = {"pos": "pos", "vel": "vel", "payload_position_error": "pos", "payload_velocity_error": "vel"}


def original(pattern):
    """(starts, [(end_time, cause)] of the starts lost within HORIZON)."""
    n, lost = 0, []
    for f in sorted(HERE.glob(pattern)):
        with open(f, newline="") as fh:
            for r in csv.DictReader(fh):
                n += 1
                # the files are made with MAX_SECONDS=2: "horizon" is a start flown to HORIZON
                if r["end"] != "horizon" and float(r["end_time"]) < HORIZON + 1e-9:
                    lost.append((float(r["end_time"]), CAUSE.get(r["end"], r["end"])))
    return n, lost


def ours(paths):
    n, lost = 0, []
    for p in paths:
        with gzip.open(p, "rt", newline="") as fh:
            for r in csv.DictReader(fh):
                if r["suite"] != "tracking/payload":
                    continue
                n += 1
                t = float(r["end_time"])
                if r["end"] != "truncated" and t < HORIZON:
                    lost.append((t, CAUSE.get(r["end"], r["end"])))
    return n, lost


def z_test(k1, n1, k2, n2):
    p = (k1 + k2) / (n1 + n2)
    se = math.sqrt(p * (1 - p) * (1 / n1 + 1 / n2))
    z = (k1 / n1 - k2 / n2) / se
    return z, math.erfc(abs(z) / math.sqrt(2))


def ks(a, b):
    a, b = sorted(a), sorted(b)
    i = j = 0
    d = 0.0
    while i < len(a) and j < len(b):
        x = min(a[i], b[j])
        while i < len(a) and a[i] <= x:
            i += 1
        while j < len(b) and b[j] <= x:
            j += 1
        d = max(d, abs(i / len(a) - j / len(b)))
    m = len(a) * len(b) / (len(a) + len(b))
    lam = (math.sqrt(m) + 0.12 + 0.11 / math.sqrt(m)) * d
    p = 2 * sum((-1) ** (k - 1) * math.exp(-2 * k * k * lam * lam) for k in range(1, 101))
    return d, min(1.0, max(0.0, p))


def quartiles(xs):
    if not xs:
        return "—"
    xs = sorted(xs)
    q = lambda f: xs[min(len(xs) - 1, int(f * (len(xs) - 1) + 0.5))]
    return f"{q(0.25):.2f} / {q(0.5):.2f} / {q(0.75):.2f}"


def main():
    print("| policy | simulator | starts | lost in 2 s | position / velocity bound | end time quartiles [s] |")
    print("|---|---|---|---|---|---|")
    tests = []
    for name in ORIGINAL:
        no, lo = original(ORIGINAL[name])
        nh, lh = ours(HERE_RUNS[name])
        if no == 0 or nh == 0:
            continue
        for sim, n, lost in (("original (MuJoCo)", no, lo), ("here (reference profile)", nh, lh)):
            pos = sum(c == "pos" for _, c in lost)
            print(f"| {name} | {sim} | {n} | {len(lost)} ({100 * len(lost) / n:.1f} %) | "
                  f"{pos} / {len(lost) - pos} | {quartiles([t for t, _ in lost])} |")
        z, p = z_test(len(lo), no, len(lh), nh)
        d, pk = ks([t for t, _ in lo], [t for t, _ in lh])
        tests.append(f"- {name}: rates {100 * len(lo) / no:.1f} % there against {100 * len(lh) / nh:.1f} % "
                     f"here, z = {z:+.2f}, p = {p:.2f}; end times KS D = {d:.3f}, p = {pk:.2f}")
    print()
    print("\n".join(tests))


if __name__ == "__main__":
    main()
