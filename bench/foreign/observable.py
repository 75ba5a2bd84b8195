#!/usr/bin/env python3
"""A shadow of a foreign dataset whose bop19 targets are only those whose pose the image can show.

An object printed on one face only (the T-motor: a plain disc with a photo on its +z face) seen
with that face turned away is a plain disc: its turn about the axis is not in the image, and
every turn verifies alike. MSSD and MSPD still count such a target with the angle of the print
nobody can see, so they bound the recall of any method on the whole set. This script writes a
dataset (links to the original's files) whose `test_targets_bop19.json` drops those targets, so
that the toolkit (`score.sh`) scores the rest; it prints what it dropped.

    python3 bench/foreign/observable.py DATASET OUT --printed 2:+z [--min-cos 0.2]

`--printed OBJ:AXIS` names an object whose print is on the face with outward normal AXIS
(`+x`, `-x`, `+y`, `-y`, `+z`, `-z`, object frame; repeat for several objects). A target of
such an object is kept when that face's normal points towards the camera with cosine at least
`--min-cos` (0.2: edge-on views, where the face shows as a sliver, are dropped too). bop24's
targets name images, not objects, so they are left out of the shadow.
"""
import argparse
import json
import math
import os
import sys

AXES = {"x": 0, "y": 1, "z": 2}


def printed_spec(text: str) -> tuple[int, int, float]:
    """`OBJ:AXIS` as (object id, axis index, sign)."""
    try:
        obj, axis = text.split(":")
        sign = {"+": 1.0, "-": -1.0}[axis[0]]
        return int(obj), AXES[axis[1:]], sign
    except (ValueError, KeyError, IndexError):
        raise argparse.ArgumentTypeError(f"--printed {text!r}: expected OBJ:AXIS such as 2:+z")


def facing_cosine(gt: dict, axis: int, sign: float) -> float:
    """Cosine between the face's outward normal (camera frame) and the direction to the camera."""
    r, t = gt["cam_R_m2c"], gt["cam_t_m2c"]
    normal = [sign * r[3 * row + axis] for row in range(3)]
    norm = math.sqrt(sum(v * v for v in t)) or 1.0
    return -sum(n * v for n, v in zip(normal, t)) / norm


def fail(message: str) -> None:
    print(f"observable.py: {message}", file=sys.stderr)
    sys.exit(2)


def load_json(path: str):
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        fail(f"cannot read {path}: {e}")


def link_dataset(src: str, dst: str, scenes: set[int]) -> None:
    """`dst` with every file of `src` linked except the targets, and only `scenes` of test/."""
    os.makedirs(os.path.join(dst, "test"), exist_ok=True)
    for entry in os.listdir(src):
        if entry == "test" or entry.startswith("test_targets"):
            continue
        link = os.path.join(dst, entry)
        if not os.path.lexists(link):
            os.symlink(os.path.realpath(os.path.join(src, entry)), link)
    for scene in os.listdir(os.path.join(src, "test")):
        link = os.path.join(dst, "test", scene)
        if scene.isdigit() and int(scene) in scenes and not os.path.lexists(link):
            os.symlink(os.path.realpath(os.path.join(src, "test", scene)), link)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("out")
    ap.add_argument("--printed", type=printed_spec, action="append", required=True)
    ap.add_argument("--min-cos", type=float, default=0.2)
    args = ap.parse_args()
    printed = {obj: (axis, sign) for obj, axis, sign in args.printed}
    targets = load_json(os.path.join(args.dataset, "test_targets_bop19.json"))
    gts: dict[int, dict] = {}
    kept, dropped = [], []
    for tg in targets:
        try:
            scene, im, obj = int(tg["scene_id"]), int(tg["im_id"]), int(tg["obj_id"])
        except (KeyError, TypeError, ValueError) as e:
            fail(f"test_targets_bop19.json: target {tg!r} needs integer scene_id, im_id and obj_id ({e})")
        if obj not in printed:
            kept.append(tg)
            continue
        gt_path = os.path.join(args.dataset, "test", f"{scene:06d}", "scene_gt.json")
        if scene not in gts:
            gts[scene] = load_json(gt_path)
        try:
            insts = gts[scene][str(im)]
            cosines = [facing_cosine(g, *printed[obj]) for g in insts if g["obj_id"] == obj]
        except (KeyError, TypeError, IndexError) as e:
            fail(f"{gt_path}: image {im}: expected poses with obj_id, cam_R_m2c (9) and cam_t_m2c (3): {e!r}")
        if cosines and max(cosines) >= args.min_cos:
            kept.append(tg)
        else:
            dropped.append((scene, im, obj, round(max(cosines, default=float("nan")), 2)))
    link_dataset(args.dataset, args.out, {tg["scene_id"] for tg in targets})
    with open(os.path.join(args.out, "test_targets_bop19.json"), "w") as f:
        json.dump(kept, f)
    print(f"kept {len(kept)} of {len(targets)} targets; dropped (scene, image, object, cosine):")
    for d in dropped:
        print(f"  {d}")


if __name__ == "__main__":
    main()
