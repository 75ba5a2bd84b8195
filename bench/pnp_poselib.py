"""Baseline for `x0 bench pnp --baseline-python PY`: poselib's RANSAC PnP (PyPI `poselib`) on
the same problems. Usage: pnp_poselib.py PROBLEMS.jsonl THRESHOLD_PX; prints one
{"R": [9], "t": [3], "inliers": n, "ms": t} line per problem, like `x0 bench pnp --problems`."""
import json
import sys
import time

import numpy as np
import poselib


def main():
    path, thr = sys.argv[1], float(sys.argv[2])
    for line in open(path):
        if not line.strip():
            continue
        p = json.loads(line)
        k = p["K"]
        cam = {"model": "PINHOLE", "width": 640, "height": 480, "params": [k[0], k[4], k[2], k[5]]}
        x2 = np.asarray(p["points2d"], dtype=np.float64)
        x3 = np.asarray(p["points3d"], dtype=np.float64)
        t0 = time.perf_counter()
        pose, info = poselib.estimate_absolute_pose(x2, x3, cam, {"max_reproj_error": thr}, {})
        ms = (time.perf_counter() - t0) * 1e3
        r = np.asarray(pose.R).reshape(-1).tolist()
        t = np.asarray(pose.t).reshape(-1).tolist()
        print(json.dumps({"R": r, "t": t, "inliers": int(info.get("num_inliers", 0)), "ms": ms}))


if __name__ == "__main__":
    main()
