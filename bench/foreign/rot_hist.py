#!/usr/bin/env python3
"""Per-object rotation errors of a BOP results CSV against a dataset's GT.

    python rot_hist.py DATASET RESULTS.csv [--json OUT.json] [--svg OUT.svg]

For every GT instance with visib_fract >= 0.1, the object's highest-scoring estimate in the
image is compared with it: the rotation error up to the object's declared symmetries
(models_info.json: discrete ones and continuous axes sampled every 1 degree) and the translation
error. Prints, per object, the share of instances within 10 deg, 10-60, 60-120, 120-150 and
over 150 deg (and without an estimate), with the median translation error. Needs only numpy.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

BINS = [("<10", 0, 10), ("10-60", 10, 60), ("60-120", 60, 120), ("120-150", 120, 150),
        (">150", 150, 181)]


def symmetries(info: dict) -> list[np.ndarray]:
    out = [np.eye(3)]
    for s in info.get("symmetries_discrete", []):
        out.append(np.asarray(s, float).reshape(4, 4)[:3, :3])
    for c in info.get("symmetries_continuous", []):
        ax = np.asarray(c["axis"], float)
        ax /= np.linalg.norm(ax)
        K = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
        for a in np.radians(np.arange(1, 360)):
            out.append(np.eye(3) + math.sin(a) * K + (1 - math.cos(a)) * K @ K)
    return out


def angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    c = (np.trace(Ra.T @ Rb) - 1) / 2
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def load_estimates(path: Path):
    best = {}
    with open(path) as f:
        for row in csv.DictReader(f):
            key = (int(row["scene_id"]), int(row["im_id"]), int(row["obj_id"]))
            score = float(row["score"])
            if key not in best or score > best[key][0]:
                R = np.array([float(x) for x in row["R"].split()]).reshape(3, 3)
                t = np.array([float(x) for x in row["t"].split()])
                best[key] = (score, R, t)
    return best


def collect(dataset: Path, results: Path):
    info = json.loads((dataset / "models_eval" / "models_info.json").read_text())
    syms = {int(k): symmetries(v) for k, v in info.items()}
    est = load_estimates(results)
    errors = defaultdict(list)  # obj_id -> [(rot_deg or None, t_mm or None)]
    for scene in sorted((dataset / "test").iterdir()):
        gt = json.loads((scene / "scene_gt.json").read_text())
        gi = json.loads((scene / "scene_gt_info.json").read_text())
        for im, insts in gt.items():
            for g, i in zip(insts, gi[im]):
                if i["visib_fract"] < 0.1:
                    continue
                key = (int(scene.name), int(im), g["obj_id"])
                if key not in est:
                    errors[g["obj_id"]].append((None, None))
                    continue
                _, R, t = est[key]
                Rg = np.asarray(g["cam_R_m2c"]).reshape(3, 3)
                tg = np.asarray(g["cam_t_m2c"])
                rot = min(angle(R, Rg @ S) for S in syms[g["obj_id"]])
                errors[g["obj_id"]].append((rot, float(np.linalg.norm(t - tg))))
    return errors


def table(errors) -> dict:
    out = {}
    for obj, errs in sorted(errors.items()):
        n = len(errs)
        rots = [r for r, _ in errs if r is not None]
        row = {name: sum(lo <= r < hi for r in rots) / n for name, lo, hi in BINS}
        row["missing"] = (n - len(rots)) / n
        row["n"] = n
        ts = [t for _, t in errs if t is not None]
        row["median_t_mm"] = float(np.median(ts)) if ts else None
        out[obj] = row
    return out


def svg(rows: dict, path: Path) -> None:
    """Stacked bars, one per object, of the shares in each rotation-error bin."""
    colours = ["#2a9d8f", "#8ab17d", "#e9c46a", "#f4a261", "#e76f51", "#999999"]
    names = [b[0] for b in BINS] + ["missing"]
    w, bar, gap = 520, 28, 14
    h = 40 + len(rows) * (bar + gap) + 30
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" '
             'font-family="sans-serif" font-size="12">',
             '<text x="10" y="18">rotation error per object (share of GT instances)</text>']
    for k, (obj, row) in enumerate(rows.items()):
        y, x = 32 + k * (bar + gap), 80.0
        parts.append(f'<text x="10" y="{y + bar * 0.65}">obj {obj}</text>')
        for name, c in zip(names, colours):
            width = 400 * row[name]
            if width > 0:
                parts.append(f'<rect x="{x:.1f}" y="{y}" width="{width:.1f}" height="{bar}" '
                             f'fill="{c}"><title>{name}: {row[name]:.2f}</title></rect>')
            x += width
    y = h - 16
    for k, (name, c) in enumerate(zip(names, colours)):
        parts.append(f'<rect x="{10 + k * 82}" y="{y - 10}" width="10" height="10" fill="{c}"/>'
                     f'<text x="{24 + k * 82}" y="{y}">{name}</text>')
    parts.append("</svg>")
    path.write_text("\n".join(parts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("results", type=Path)
    ap.add_argument("--json", type=Path)
    ap.add_argument("--svg", type=Path)
    args = ap.parse_args()
    rows = table(collect(args.dataset, args.results))
    head = ["obj", "n"] + [b[0] for b in BINS] + ["missing", "median_t_mm"]
    print(" | ".join(head))
    for obj, row in rows.items():
        cells = [str(obj), str(row["n"])] + [f"{row[b[0]]:.2f}" for b in BINS]
        cells += [f"{row['missing']:.2f}", f"{row['median_t_mm']:.1f}" if row["median_t_mm"]
                  is not None else "-"]
        print(" | ".join(cells))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    if args.svg:
        svg(rows, args.svg)


if __name__ == "__main__":
    main()
