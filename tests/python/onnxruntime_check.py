"""Runs an ONNX policy exported by `roverfly-eval export` in onnxruntime and compares its
outputs with the Rust policy's (the JSON that `--check-data` writes).

usage: onnxruntime_check.py MODEL.onnx CHECK.json [TOLERANCE]

Prints one line `max_rel_diff=<x> rows=<n> inputs=<name> outputs=<names>` and exits 1 when any
action or value entry differs by more than TOLERANCE (default 1e-5) relative to max(1, |rust|).
"""

import json
import sys

import numpy as np
import onnxruntime as ort


def main() -> int:
    model, data = sys.argv[1], sys.argv[2]
    tol = float(sys.argv[3]) if len(sys.argv) > 3 else 1e-5
    with open(data, encoding="utf-8") as f:
        d = json.load(f)
    obs = np.asarray(d["obs"], dtype=np.float32).reshape(-1, d["obs_dim"])
    want_action = np.asarray(d["action"], dtype=np.float64).reshape(-1, d["action_dim"])
    want_value = np.asarray(d["value"], dtype=np.float64).reshape(-1, 1)
    sess = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    inputs = [i.name for i in sess.get_inputs()]
    outputs = [o.name for o in sess.get_outputs()]
    action, value = sess.run(["action", "value"], {inputs[0]: obs})
    worst = 0.0
    for got, want in ((action, want_action), (value, want_value)):
        if got.shape != want.shape:
            print(f"shape {got.shape} != {want.shape}")
            return 1
        rel = np.abs(got.astype(np.float64) - want) / np.maximum(1.0, np.abs(want))
        worst = max(worst, float(rel.max()))
    print(f"max_rel_diff={worst:.3e} rows={obs.shape[0]} inputs={','.join(inputs)} "
          f"outputs={','.join(outputs)} onnxruntime={ort.__version__}")
    return 0 if worst <= tol else 1


if __name__ == "__main__":
    sys.exit(main())
