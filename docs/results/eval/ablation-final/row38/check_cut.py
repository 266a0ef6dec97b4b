"""Checks that a demonstration file recorded at a longer observation history is, cut back to a
shorter one, another file to the bit: the same actions, the same contract apart from the
history, and in every row every block equal, a history block keeping its newest (last) rows as
the learner's `Demonstrations::for_env` does. Standard library only; exits 1 on a difference.

    python3 check_cut.py LONG.safetensors.gz SHORT.safetensors.gz
"""
import array
import gzip
import json
import struct
import sys


def load(path):
    raw = gzip.open(path).read()
    n = struct.unpack("<Q", raw[:8])[0]
    header = json.loads(raw[8 : 8 + n])
    meta = header.pop("__metadata__")
    tensors = {}
    for name, v in header.items():
        if v["dtype"] != "F32":
            sys.exit(f"{path}: tensor {name} is {v['dtype']}, not F32")
        start, end = v["data_offsets"]
        a = array.array("f")
        a.frombytes(raw[8 + n + start : 8 + n + end])
        tensors[name] = (v["shape"], a)
    return meta, tensors


def main(long_path, short_path):
    ml, tl = load(long_path)
    ms, ts = load(short_path)
    layout_l = json.loads(ml["obs_layout"])
    layout_s = json.loads(ms["obs_layout"])
    rows = tl["observations"][0][0]
    if ts["observations"][0][0] != rows:
        sys.exit(f"{rows} rows against {ts['observations'][0][0]}")
    if tl["actions"][1] != ts["actions"][1]:
        sys.exit("the actions differ")
    contract_l = json.loads(ml["env_contract"])
    contract_s = json.loads(ms["env_contract"])
    contract_l["observation"]["history"] = contract_s["observation"]["history"]
    if contract_l != contract_s:
        sys.exit("the contracts differ beyond the history")
    blocks_l = {b["name"]: b for b in layout_l["blocks"]}
    dl, ds = layout_l["dim"], layout_s["dim"]
    ol, os_ = tl["observations"][1], ts["observations"][1]
    for r in range(rows):
        row_l = ol[r * dl : (r + 1) * dl]
        row_s = os_[r * ds : (r + 1) * ds]
        for bs in layout_s["blocks"]:
            bl = blocks_l[bs["name"]]
            c = bl["cols"]
            block = row_l[bl["offset"] : bl["offset"] + bl["rows"] * c]
            block = block[(bl["rows"] - bs["rows"]) * c :]
            if block != row_s[bs["offset"] : bs["offset"] + bs["rows"] * c]:
                sys.exit(f"row {r}, block {bs['name']} differs")
    print(
        f"{rows} rows, {dl} and {ds} observation entries: equal in every row cut to history "
        f"{layout_s['history']}; actions and contract equal"
    )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
