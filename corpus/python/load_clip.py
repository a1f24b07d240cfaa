#!/usr/bin/env python3
"""Load a pokenet clip (format pokenet.clip v1) with numpy alone, and check it against the
`safetensors` package when that is installed.

    python3 load_clip.py CORPUS/clips/ID.safetensors      # prints a JSON summary
    python3 load_clip.py CORPUS                            # every clip of CORPUS/manifest.json

A clip is a safetensors file: 8 bytes little-endian header length n, n bytes of JSON header
(tensor name -> dtype, shape, data_offsets; "__metadata__" -> string map), then the raw
little-endian buffers. This reader is the whole format; no pokenet code is needed.
"""
import json
import struct
import sys
from pathlib import Path

import numpy as np

DTYPES = {"F32": "<f4", "I64": "<i8"}


def read_clip(path):
    """Returns (tensors: dict of numpy arrays, metadata: dict of str)."""
    data = Path(path).read_bytes()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    meta = header.pop("__metadata__")
    if meta.get("format") != "pokenet.clip" or meta.get("format_version") != "1":
        raise ValueError(f"{path}: not a pokenet.clip v1 file: {meta.get('format')} {meta.get('format_version')}")
    body = data[8 + n :]
    tensors = {}
    for name, info in header.items():
        start, end = info["data_offsets"]
        tensors[name] = np.frombuffer(body[start:end], dtype=DTYPES[info["dtype"]]).reshape(info["shape"])
    return tensors, meta


def summary(path):
    t, meta = read_clip(path)
    points = t["points"]                      # [T, N, 3] metres, depth camera frame
    params = t["joint_params"]                # [J, 7] (dx, dy, dz, px, py, pz, type)
    states = t["joint_states"]                # [T, J] rad | m, zero at frame 0
    joints = json.loads(meta["joints"])
    assert points.ndim == 3 and points.shape[2] == 3
    assert states.shape == (points.shape[0], params.shape[0]) == (len(t["frame_time_ns"]), len(joints))
    assert np.isfinite(points).all() and np.isfinite(states).all()
    assert np.allclose(np.linalg.norm(params[:, :3], axis=1), 1.0, atol=1e-4)
    out = {
        "clip_id": meta["clip_id"],
        "split": meta["split"],
        "frames": int(points.shape[0]),
        "points_per_frame": int(points.shape[1]),
        "joints": [j["name"] for j in joints],
        "types": [int(x) for x in params[:, 6]],
        "points_sum": float(points.astype(np.float64).sum()),
        "states_sum": float(states.astype(np.float64).sum()),
        "onset": [int(x) for x in t["joint_onset_frame"]],
    }
    try:
        from safetensors.numpy import load_file
    except ImportError:
        out["safetensors_checked"] = False
    else:
        other = load_file(str(path))
        assert sorted(other) == sorted(t)
        for k in t:
            assert np.array_equal(other[k], t[k]), k
        out["safetensors_checked"] = True
    return out


if __name__ == "__main__":
    target = Path(sys.argv[1])
    if target.is_dir():
        manifest = json.loads((target / "manifest.json").read_text())
        print(json.dumps([summary(target / c["path"]) for c in manifest["clips"]]))
    else:
        print(json.dumps(summary(target)))
