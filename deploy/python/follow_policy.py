#!/usr/bin/env python3
"""Follow a live RoVerFly run from Python: subscribe to its policy snapshots over Zenoh,
load each with safetensors and numpy, and compute the deterministic action for an
observation exactly as the Rust actors do.

    python3 deploy/python/follow_policy.py --connect tcp/127.0.0.1:7447 --run default \
        --obs obs.json [--count 3] [--save snapshot.safetensors]

Needs `pip install eclipse-zenoh~=1.10.0 safetensors numpy`. Prints one JSON line per
snapshot: {"version": N, "action": [...], "obs_dim": D}. `--obs` is a JSON list of
observation entries (raw, as the environment makes them); without it, zeros.

The snapshot format is the contract (README, "Policy snapshots"):
- safetensors; metadata `format` = "roverfly-policy", `policy_version`, `obs_layout` (JSON:
  named blocks with offsets), `policy_config` (JSON), `normalizer_clip`;
- `normalizer.mean`, `normalizer.var` (f64): z = clip((x - mean) / sqrt(var + 1e-8), +-clip);
- the observation splits into the present blocks, the history blocks (`history_*`) and the
  preview blocks (`preview_*`); each of history and preview goes through its encoder MLP
  `actor.history_encoder.k`, `actor.preview_encoder.k` (SiLU after every layer), the
  present part goes in raw; [present, history embedding, preview embedding] goes through
  `actor.trunk.k` (SiLU) and then `actor.out.0` (linear): the action mean. Weights are
  [out, in]: y = x W^T + b.
"""

import argparse
import json
import struct
import sys
import time

import numpy as np
import zenoh
from safetensors.numpy import load as load_tensors

NORMALIZER_EPS = 1e-8


def metadata(blob: bytes) -> dict:
    """The safetensors header's `__metadata__` (8-byte little-endian length, then JSON)."""
    (n,) = struct.unpack("<Q", blob[:8])
    return json.loads(blob[8 : 8 + n]).get("__metadata__", {})


def silu(x):
    return x / (1.0 + np.exp(-x))


def mlp(tensors, prefix, x):
    k = 0
    while f"{prefix}.{k}.weight" in tensors:
        w = tensors[f"{prefix}.{k}.weight"].astype(np.float64)
        b = tensors[f"{prefix}.{k}.bias"].astype(np.float64)
        x = silu(x @ w.T + b)
        k += 1
    return x


def action(blob: bytes, obs: np.ndarray) -> tuple[int, np.ndarray]:
    """(policy version, deterministic action) of snapshot `blob` for one raw observation."""
    meta = metadata(blob)
    if meta.get("format") != "roverfly-policy":
        raise ValueError(f"not a roverfly policy snapshot: format {meta.get('format')!r}")
    t = load_tensors(blob)
    layout = json.loads(meta["obs_layout"])
    clip = float(meta["normalizer_clip"])
    if obs.shape[-1] != layout["dim"]:
        raise ValueError(f"observation has {obs.shape[-1]} entries, the policy reads {layout['dim']}")
    mean, var = t["normalizer.mean"], t["normalizer.var"]
    z = np.clip((obs.astype(np.float64) - mean) / np.sqrt(var + NORMALIZER_EPS), -clip, clip)
    # Rust normalises in f64 and runs the network in f32.
    z = z.astype(np.float32).astype(np.float64)
    blocks = layout["blocks"]

    def span(pred):
        sel = [b for b in blocks if pred(b["name"])]
        n = sum(b["rows"] * b["cols"] for b in sel)
        return (sel[0]["offset"] if sel else 0), n

    h0, hn = span(lambda n: n.startswith("history_"))
    p0, pn = span(lambda n: n.startswith("preview_"))
    present = sum(b["rows"] * b["cols"] for b in blocks if not b["name"].startswith(("history_", "preview_")))
    parts = [z[..., :present]]
    if hn > 0:
        parts.append(mlp(t, "actor.history_encoder", z[..., h0 : h0 + hn]))
    if pn > 0:
        parts.append(mlp(t, "actor.preview_encoder", z[..., p0 : p0 + pn]))
    x = mlp(t, "actor.trunk", np.concatenate(parts, axis=-1))
    w = t["actor.out.0.weight"].astype(np.float64)
    b = t["actor.out.0.bias"].astype(np.float64)
    return int(meta["policy_version"]), x @ w.T + b


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--connect", action="append", default=[], help="Zenoh endpoint (repeatable)")
    ap.add_argument("--mode", default="client", choices=["client", "peer"])
    ap.add_argument("--prefix", default="roverfly", help="key prefix (net.prefix)")
    ap.add_argument("--run", required=True, help="run name")
    ap.add_argument("--obs", help="JSON file with one observation")
    ap.add_argument("--count", type=int, default=1, help="snapshots to take, then exit")
    ap.add_argument("--save", help="also write the last snapshot's bytes here")
    ap.add_argument("--timeout", type=float, default=60.0, help="seconds to wait in all")
    args = ap.parse_args()

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(args.mode))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    base = f"{args.prefix}/{args.run}"
    obs = None
    if args.obs:
        with open(args.obs) as f:
            obs = np.asarray(json.load(f), dtype=np.float32)
    seen = set()
    deadline = time.monotonic() + args.timeout
    with zenoh.open(conf) as session:
        sub = session.declare_subscriber(f"{base}/weights", zenoh.handlers.RingChannel(1))

        def take(sample) -> bool:
            blob = bytes(sample.payload.to_bytes())
            meta = metadata(blob)
            version = int(meta["policy_version"])
            if version in seen:
                return False
            o = obs if obs is not None else np.zeros(json.loads(meta["obs_layout"])["dim"], np.float32)
            v, a = action(blob, o)
            seen.add(v)
            print(json.dumps({"version": v, "action": a.tolist(), "obs_dim": int(o.shape[-1])}), flush=True)
            if args.save:
                with open(args.save, "wb") as f:
                    f.write(blob)
            return True

        # A late start gets the latest snapshot at once from the learner's queryable.
        for reply in session.get(f"{base}/weights/latest", timeout=5.0):
            if reply.ok is not None:
                take(reply.ok)
        while len(seen) < args.count:
            if time.monotonic() > deadline:
                print(f"timed out with {len(seen)} of {args.count} snapshots", file=sys.stderr)
                return 1
            s = sub.try_recv()
            if s is None:
                time.sleep(0.02)
                continue
            take(s)
    return 0


if __name__ == "__main__":
    sys.exit(main())
