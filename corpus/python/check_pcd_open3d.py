"""Reads an official-layout export with Open3D, a third-party PCD reader, and checks every
frame against the corpus clip it came from (bit for bit, as float32).

    python3 check_pcd_open3d.py OFFICIAL_DIR CORPUS_DIR

Prints a JSON summary on stdout; exits 1 on a mismatch or a file Open3D cannot read, 2 when
Open3D is not installed (`pip install open3d`, about 0.9 GB installed).
"""

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from load_clip import read_clip  # noqa: E402

try:
    import open3d as o3d
except ImportError:
    print("open3d is not installed", file=sys.stderr)
    sys.exit(2)


def main(official, corpus):
    folders = json.loads((official / "clips.json").read_text())
    files = points = 0
    problems = []
    for folder, clip_id in sorted(folders.items()):
        tensors, _ = read_clip(corpus / "clips" / f"{clip_id}.safetensors")
        want = tensors["points"]
        for t in range(want.shape[0]):
            path = official / folder / f"point_cloud_{t:06d}.pcd"
            cloud = o3d.io.read_point_cloud(str(path), format="pcd")
            got = np.asarray(cloud.points)
            files += 1
            points += len(got)
            if got.shape != want[t].shape:
                problems.append(f"{path}: {got.shape} points, the clip has {want[t].shape}")
            elif not np.array_equal(got.astype(np.float32), want[t]):
                problems.append(f"{path}: values differ from the clip's frame {t}")
    print(json.dumps({"reader": f"open3d {o3d.__version__}", "files": files,
                      "points": points, "problems": problems}))
    return 1 if problems else 0


if __name__ == "__main__":
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        sys.exit(64)
    sys.exit(main(Path(sys.argv[1]), Path(sys.argv[2])))
