#!/usr/bin/env python3
"""Render a BOP-format development set that x0 did not make.

The renderer is pyrender on Mesa's OSMesa (not x0's rasterizer) and the objects are real textured
meshes read out of PyPI wheels (pybullet_data's Jenga block and T-motor, robosuite's bread and
milk carton). The wheels are downloaded with pip into a cache folder; nothing they contain is
kept in the repository. What the images carry, because real data does:

* objects 40-150 px tall at 0.55-1.05 m, occluded by each other and by untextured distractors;
* photographs and textures as cluttered backgrounds, random light direction, colour, intensity
  and exposure, RGB noise;
* depth like an RGB-D sensor: noise growing with distance, 1 mm quantisation, holes at depth
  edges, on dark surfaces and in random blobs;
* default detections with realistic errors: masks and boxes off by pixels, misses, false
  positives on distractors, scores that do not rank perfectly.

Symmetries are found the BOP way, from shape and texture together: a candidate turn is declared
when the model, rendered by this renderer from many views, looks the same turned as not
(`symmetry_report.json` keeps the numbers). `scene_gt_info.json` and `mask_visib/` are computed
as the toolkit's calc_gt_info.py does (visibility against the stored depth, delta = 15 mm, bop19
mode), with the toolkit's own `visibility` module where `--toolkit` points at a checkout of
thodan/bop_toolkit (the development seeds), else with the same rule written here (the test
suite's small scene).

The layout follows the toolkit's `lm` registry entry (640x480, objects 1-4, scene ids 1-3), so
the official scripts accept it when the output folder is named `lm`.

Usage (see bench/foreign/README.md):
    PYOPENGL_PLATFORM=osmesa python make_foreign.py --out DIR/lm --toolkit BOP_TOOLKIT --seed 1
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import subprocess
import sys
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np  # noqa: E402
import pyrender  # noqa: E402
import trimesh  # noqa: E402
from PIL import Image  # noqa: E402
from scipy import ndimage  # noqa: E402

WIDTH, HEIGHT = 640, 480
# BOP (OpenCV) intrinsics: pixel i's centre is at u = i.
K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.5704, 242.0490], [0.0, 0.0, 1.0]])

WHEELS = {
    "pybullet": "pybullet==3.2.7",
    "robosuite": "robosuite==1.5.2",
    "scikit-image": "scikit-image==0.26.0",
}


@dataclass
class ObjectSpec:
    """One object: where its files are in which wheel, and how it is scaled to millimetres."""

    obj_id: int
    name: str
    wheel: str
    obj: str
    # files the OBJ needs beside it (MTL, textures), wheel paths
    extra: list[str]
    # per-axis scale from the file's units to millimetres
    scale: tuple[float, float, float]
    # texture to use when the MTL names none that exists in the wheel
    texture_override: str | None = None


PB = "pybullet_data/"
RS = "robosuite/models/assets/"
OBJECTS = [
    ObjectSpec(1, "jenga", "pybullet", PB + "jenga/jenga.obj",
               [PB + "jenga/jenga.mtl", PB + "jenga/jenga.png"], (150.0, 50.0, 30.0)),
    ObjectSpec(2, "tmotor", "pybullet", PB + "quadruped/tmotor3.obj",
               [PB + "quadruped/tmotor3.mtl", PB + "quadruped/t-motor.jpg"], (1500.0,) * 3),
    ObjectSpec(3, "bread", "robosuite", RS + "objects/meshes/bread.obj",
               [RS + "objects/meshes/bread.mtl"], (1800.0,) * 3, RS + "textures/bread.png"),
    ObjectSpec(4, "milk", "robosuite", RS + "objects/meshes/milk.obj",
               [RS + "objects/meshes/milk.mtl"], (900.0,) * 3, RS + "textures/ceramic.png"),
]

BACKGROUND_TEXTURES = [RS + "textures/" + n for n in (
    "wood-tiles.png", "white-bricks.png", "dark-wood.png", "gray-woodgrain.png",
    "light-gray-floor-tile.png", "wood-varnished-panels.png", "red-wood.png", "blue-wood.png")]
BACKGROUND_PHOTOS = ["skimage/data/" + n for n in (
    "astronaut.png", "coffee.png", "chelsea.png", "rocket.jpg", "motorcycle_left.png",
    "hubble_deep_field.jpg", "ihc.png", "grass.png", "gravel.png", "brick.png", "coins.png")]


# ----------------------------------------------------------------------------------------------
# Assets


def wheel_path(cache: Path, package: str) -> Path:
    """The cached wheel of `package`, downloaded with pip on first use."""
    name = WHEELS[package].split("==")[0].replace("-", "_")
    found = sorted(cache.glob(f"{name}-*.whl"))
    if found:
        return found[0]
    cache.mkdir(parents=True, exist_ok=True)
    print(f"downloading {WHEELS[package]} into {cache}", flush=True)
    subprocess.run([sys.executable, "-m", "pip", "download", "-q", "--no-deps",
                    "--only-binary", ":all:", "-d", str(cache), WHEELS[package]], check=True)
    found = sorted(cache.glob(f"{name}-*.whl"))
    if not found:
        sys.exit(f"error: pip downloaded no wheel for {WHEELS[package]} into {cache}")
    return found[0]


class Wheels:
    """Read files out of the cached wheels without installing them."""

    def __init__(self, cache: Path):
        self.zips = {p: zipfile.ZipFile(wheel_path(cache, p)) for p in WHEELS}

    def read(self, package: str, path: str) -> bytes:
        return self.zips[package].read(path)

    def image(self, package: str, path: str) -> np.ndarray:
        return np.asarray(Image.open(io.BytesIO(self.read(package, path))).convert("RGB"))


def load_object(wheels: Wheels, spec: ObjectSpec, workdir: Path) -> trimesh.Trimesh:
    """The object's textured mesh in millimetres, centred on its bounding box."""
    folder = workdir / spec.name
    folder.mkdir(parents=True, exist_ok=True)
    for p in [spec.obj] + spec.extra:
        (folder / Path(p).name).write_bytes(wheels.read(spec.wheel, p))
    loaded = trimesh.load(folder / Path(spec.obj).name, process=False)
    parts = list(loaded.geometry.values()) if isinstance(loaded, trimesh.Scene) else [loaded]
    texture = None
    if spec.texture_override:
        texture = Image.open(io.BytesIO(wheels.read(spec.wheel, spec.texture_override)))
    meshes = [p for p in parts if len(p.faces)]
    mesh = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0]
    uv = getattr(mesh.visual, "uv", None)
    if uv is not None:
        image = texture or getattr(mesh.visual.material, "image", None)
        if image is None:
            image = Image.new("RGB", (8, 8), (200, 200, 200))
        mesh.visual = trimesh.visual.TextureVisuals(
            uv=uv, material=trimesh.visual.material.SimpleMaterial(image=image.convert("RGB")))
    mesh.vertices = mesh.vertices * np.asarray(spec.scale)
    mesh.vertices -= mesh.bounds.mean(axis=0)
    return mesh


# ----------------------------------------------------------------------------------------------
# Rendering


def fixed_shader_cache(renderer: pyrender.OffscreenRenderer) -> None:
    """pyrender keys its shader cache on the GL context object, a new Python object per call
    under OSMesa: every render would compile new programs and leak. One context lives per
    process here, so key the cache on a constant instead."""
    cache = renderer._renderer._program_cache
    original = cache.get_program

    def get_program(vertex_shader, fragment_shader, geometry_shader=None, defines=None):
        key = (vertex_shader, fragment_shader, geometry_shader,
               tuple(sorted((defines or {}).items())))
        store = cache.__dict__.setdefault("_x0_programs", {})
        if key not in store:
            store[key] = original(vertex_shader, fragment_shader, geometry_shader, defines)
        return store[key]

    cache.get_program = get_program


def gl_camera() -> tuple[pyrender.IntrinsicsCamera, np.ndarray]:
    """A pyrender camera with BOP's intrinsics (pyrender puts pixel centres at i + 0.5) and the
    pose that makes pyrender's world frame the OpenCV camera frame (x right, y down, z ahead)."""
    cam = pyrender.IntrinsicsCamera(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2] + 0.5, cy=K[1, 2] + 0.5,
                                    znear=10.0, zfar=10000.0)
    return cam, np.diag([1.0, -1.0, -1.0, 1.0])


def pose4(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


class Renderer:
    """One OSMesa context for the whole process."""

    def __init__(self):
        self.r = pyrender.OffscreenRenderer(WIDTH, HEIGHT)
        fixed_shader_cache(self.r)
        self.cam, self.cam_pose = gl_camera()

    def render(self, items, lights=(), ambient=0.3, depth_only=False):
        """items: (pyrender.Mesh, 4x4 model-to-camera pose in mm). Returns (rgb float 0..1 or
        None, depth in mm with 0 where nothing)."""
        scene = pyrender.Scene(ambient_light=np.full(3, ambient), bg_color=np.zeros(4))
        scene.add(self.cam, pose=self.cam_pose)
        for mesh, T in items:
            scene.add(mesh, pose=T)
        for light, T in lights:
            scene.add(light, pose=T)
        if depth_only:
            return None, self.r.render(scene, flags=pyrender.RenderFlags.DEPTH_ONLY)
        color, depth = self.r.render(scene)
        return color.astype(np.float32) / 255.0, depth


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def axis_angle(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """World-to-camera rotation of an OpenCV camera at `eye` looking at `target`."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, (0.0, 1.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z])


def random_lights(rng: np.random.Generator, strength=(2.0, 7.0)):
    lights = []
    for _ in range(rng.integers(1, 3)):
        colour = np.clip(1.0 + rng.normal(0, 0.12, 3), 0.6, 1.2)
        light = pyrender.DirectionalLight(color=colour, intensity=rng.uniform(*strength))
        # a direction from the camera's side of the scene, tilted at random
        d = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.3, 1.0)])
        R = look_at(np.zeros(3), d, up=(0.0, 1.0, 0.0) if abs(d[1]) < 0.9 else (1.0, 0.0, 0.0))
        # pyrender lights shine along their -z; OpenCV look_at looks along +z
        lights.append((light, pose4(R.T @ np.diag([1.0, -1.0, -1.0]), np.zeros(3))))
    return lights


# ----------------------------------------------------------------------------------------------
# Symmetry, the BOP way: shape and texture together


def symmetry_candidates():
    """The discrete turns a BOP models_info may declare for such objects, and the three axes a
    continuous symmetry may have."""
    turns = []
    for ax in np.eye(3):
        turns.append((f"180 about {ax.tolist()}", axis_angle(ax, math.pi)))
        turns.append((f"90 about {ax.tolist()}", axis_angle(ax, math.pi / 2)))
    return turns, [ax for ax in np.eye(3)]


def view_difference(rend: Renderer, mesh: pyrender.Mesh, S: np.ndarray, radius: float,
                    views: int = 16) -> float:
    """Mean colour difference (0..1) over the union of silhouettes between the model and the
    model turned by S, seen from `views` directions under a fixed light."""
    light = [(pyrender.DirectionalLight(intensity=4.0), np.diag([1.0, -1.0, -1.0, 1.0]))]
    total, count = 0.0, 0
    rng = np.random.default_rng(1234)
    for _ in range(views):
        R = random_rotation(rng)
        t = np.array([0.0, 0.0, 3.0 * radius])
        a, da = rend.render([(mesh, pose4(R, t))], light, ambient=0.5)
        b, db = rend.render([(mesh, pose4(R @ S, t))], light, ambient=0.5)
        union = (da > 0) | (db > 0)
        diff = np.abs(a - b).mean(axis=2)
        diff[(da > 0) != (db > 0)] = 1.0
        total += float(diff[union].sum())
        count += int(union.sum())
    return total / max(count, 1)


def find_symmetries(rend: Renderer, mesh: pyrender.Mesh, radius: float, threshold: float,
                    views: int = 16):
    turns, axes = symmetry_candidates()
    report = {"threshold": threshold, "discrete": {}, "continuous": {}}
    continuous = []
    for ax in axes:
        diffs = [view_difference(rend, mesh, axis_angle(ax, a), radius, views=max(views // 3, 2))
                 for a in np.linspace(0.4, 2 * math.pi - 0.4, 5)]
        report["continuous"][str(ax.tolist())] = max(diffs)
        if max(diffs) < threshold:
            continuous.append(ax)
    discrete = []
    for name, S in turns:
        d = view_difference(rend, mesh, S, radius, views)
        report["discrete"][name] = d
        if d < threshold and not any(np.allclose(S @ ax, ax) for ax in continuous):
            discrete.append(S)
    return discrete, continuous, report


# ----------------------------------------------------------------------------------------------
# Writing BOP files


def write_json(path: Path, value) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(value, indent=1))
    tmp.replace(path)


def write_ply(path: Path, mesh: trimesh.Trimesh) -> None:
    """ASCII PLY in millimetres with normals, as the toolkit's inout.load_ply reads it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    v, n, f = mesh.vertices, mesh.vertex_normals, mesh.faces
    lines = ["ply", "format ascii 1.0", f"element vertex {len(v)}",
             "property float x", "property float y", "property float z",
             "property float nx", "property float ny", "property float nz",
             f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    lines += [f"{a[0]:.5f} {a[1]:.5f} {a[2]:.5f} {b[0]:.5f} {b[1]:.5f} {b[2]:.5f}"
              for a, b in zip(v, n)]
    lines += [f"3 {a} {b} {c}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def model_info(mesh: trimesh.Trimesh, discrete, continuous) -> dict:
    v = mesh.vertices
    hull = mesh.convex_hull.vertices
    diameter = max(float(np.linalg.norm(hull - p, axis=1).max()) for p in hull)
    lo, size = v.min(axis=0), v.max(axis=0) - v.min(axis=0)
    info = {"diameter": diameter,
            "min_x": lo[0], "min_y": lo[1], "min_z": lo[2],
            "size_x": size[0], "size_y": size[1], "size_z": size[2]}
    if discrete:
        info["symmetries_discrete"] = [pose4(S, np.zeros(3)).flatten().tolist() for S in discrete]
    if continuous:
        info["symmetries_continuous"] = [{"axis": ax.tolist(), "offset": [0, 0, 0]}
                                         for ax in continuous]
    return {k: (float(x) if isinstance(x, (np.floating, float)) else x) for k, x in info.items()}


def rle(mask: np.ndarray) -> dict:
    """COCO's uncompressed RLE (column-major), as BOP's default detections carry it."""
    flat = mask.T.flatten().astype(np.uint8)
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat[0]:
        counts = [0] + counts
    return {"counts": counts, "size": [int(mask.shape[0]), int(mask.shape[1])]}


def bbox(mask: np.ndarray) -> list[int]:
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1),
            int(ys.max() - ys.min() + 1)]


def save_png(path: Path, array: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(array).save(path)


def save_depth(path: Path, depth_mm: np.ndarray) -> None:
    """16-bit PNG with depth_scale 1.0 (1 mm per unit)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    import png  # pypng writes 16-bit greyscale the way the toolkit reads it
    d = np.clip(np.round(depth_mm), 0, 65535).astype(np.uint16)
    with open(path, "wb") as f:
        png.Writer(WIDTH, HEIGHT, greyscale=True, bitdepth=16).write(f, d.tolist())


# ----------------------------------------------------------------------------------------------
# Nuisances


def sensor_depth(depth_mm: np.ndarray, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Noise that grows with distance, 1 mm quantisation, holes at depth edges, on dark
    surfaces and in random blobs."""
    d = depth_mm.copy()
    valid = d > 0
    sigma = 1.0 + 2.5 * (d / 1000.0) ** 2
    d = d + rng.normal(size=d.shape) * sigma
    edges = ndimage.maximum_filter(depth_mm, 3) - ndimage.minimum_filter(depth_mm, 3) > 20.0
    edges = ndimage.binary_dilation(edges, iterations=int(rng.integers(1, 3)))
    holes = edges & (rng.random(d.shape) < 0.7)
    dark = rgb.mean(axis=2) < 0.08
    holes |= dark & (rng.random(d.shape) < 0.6)
    for _ in range(rng.integers(2, 7)):
        cy, cx = rng.integers(0, HEIGHT), rng.integers(0, WIDTH)
        ry, rx = rng.integers(3, 18), rng.integers(3, 18)
        yy, xx = np.ogrid[:HEIGHT, :WIDTH]
        holes |= ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 < 1.0
    holes |= rng.random(d.shape) < 0.01
    d[holes | ~valid] = 0.0
    return np.round(d)


def sensor_rgb(rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Exposure, white balance, optical blur and sensor noise."""
    img = rgb * rng.uniform(0.65, 1.35) * np.clip(1.0 + rng.normal(0, 0.05, 3), 0.85, 1.15)
    if rng.random() < 0.5:
        img = ndimage.gaussian_filter(img, sigma=(rng.uniform(0.3, 0.9),) * 2 + (0,))
    img = img + rng.normal(0, rng.uniform(0.008, 0.025), img.shape)
    return (np.clip(img, 0, 1) * 255 + 0.5).astype(np.uint8)


def perturbed_mask(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A detector's mask: shifted, grown or shrunk by a few pixels, with ragged edges."""
    m = np.roll(mask, (int(rng.integers(-2, 3)), int(rng.integers(-2, 3))), axis=(0, 1))
    k = int(rng.integers(-2, 3))
    if k > 0:
        m = ndimage.binary_dilation(m, iterations=k)
    elif k < 0:
        eroded = ndimage.binary_erosion(m, iterations=-k)
        m = eroded if eroded.sum() > 30 else m
    edge = m ^ ndimage.binary_erosion(m)
    m = m & ~(edge & (rng.random(m.shape) < 0.3))
    return m


# ----------------------------------------------------------------------------------------------
# Scenes


@dataclass
class Placed:
    obj_id: int
    R: np.ndarray
    t: np.ndarray


@dataclass
class Assets:
    meshes: dict  # obj_id -> pyrender.Mesh
    radius: dict  # obj_id -> bounding radius (mm)
    backgrounds: list = field(default_factory=list)  # RGB arrays


def background_item(image: np.ndarray, z: float, rng: np.random.Generator):
    """A textured wall filling the view at distance z, slightly tilted."""
    half_w = z * (WIDTH / 2) / K[0, 0] * 1.6
    half_h = z * (HEIGHT / 2) / K[1, 1] * 1.6
    verts = np.array([[-half_w, -half_h, 0], [half_w, -half_h, 0], [half_w, half_h, 0],
                      [-half_w, half_h, 0]])
    uv = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float)
    quad = trimesh.Trimesh(verts, [[0, 2, 1], [0, 3, 2]], process=False)
    quad.visual = trimesh.visual.TextureVisuals(
        uv=uv, material=trimesh.visual.material.SimpleMaterial(image=Image.fromarray(image)))
    tilt = axis_angle(rng.normal(size=3), rng.uniform(0, 0.35))
    return pyrender.Mesh.from_trimesh(quad, smooth=False), pose4(tilt, np.array([0, 0, z]))


def distractor_items(rng: np.random.Generator, n: int):
    items = []
    for _ in range(n):
        kind = rng.integers(0, 3)
        size = rng.uniform(40, 140, 3)
        if kind == 0:
            m = trimesh.creation.box(extents=size)
        elif kind == 1:
            m = trimesh.creation.cylinder(radius=size[0] / 2, height=size[1])
        else:
            m = trimesh.creation.icosphere(subdivisions=2, radius=size[0] / 2)
        colour = np.append(rng.uniform(0.1, 0.95, 3), 1.0)
        mat = pyrender.MetallicRoughnessMaterial(baseColorFactor=colour,
                                                 roughnessFactor=rng.uniform(0.3, 1.0))
        z = rng.uniform(450, 1150)
        uv = np.array([rng.uniform(30, WIDTH - 30), rng.uniform(30, HEIGHT - 30), 1.0])
        t = np.linalg.solve(K, uv) * z
        items.append((pyrender.Mesh.from_trimesh(m, material=mat, smooth=False),
                      pose4(random_rotation(rng), t)))
    return items


def place_objects(rng: np.random.Generator, assets: Assets, obj_ids) -> list[Placed]:
    placed = []
    for obj_id in obj_ids:
        z = rng.uniform(550, 1050)
        uv = np.array([rng.uniform(70, WIDTH - 70), rng.uniform(60, HEIGHT - 60), 1.0])
        placed.append(Placed(obj_id, random_rotation(rng), np.linalg.solve(K, uv) * z))
    return placed


def distance_image(depth: np.ndarray, toolkit: bool) -> np.ndarray:
    """Distance from the camera centre per pixel, from a depth image (BOP's convention); with
    `toolkit`, by the toolkit's own function."""
    if toolkit:
        from bop_toolkit_lib import misc
        return misc.depth_im_to_dist_im_fast(depth, K)
    ys, xs = np.mgrid[:HEIGHT, :WIDTH]
    x = (xs - K[0, 2]) / K[0, 0]
    y = (ys - K[1, 2]) / K[1, 1]
    return depth * np.sqrt(x * x + y * y + 1.0)


def visible_mask(dist_im: np.ndarray, dist_gt: np.ndarray, toolkit: bool) -> np.ndarray:
    """BOP19 visibility of an object's rendered surface in a scene: where the object's
    distance is at most 15 mm behind the stored one, or the stored one is missing. With
    `toolkit`, the toolkit's own visibility module computes it (what the dev sets use)."""
    if toolkit:
        from bop_toolkit_lib import visibility
        return visibility.estimate_visib_mask_gt(dist_im, dist_gt, 15.0, visib_mode="bop19")
    return ((dist_gt - dist_im <= 15.0) | (dist_im == 0)) & (dist_gt > 0)


def gt_info(rend: Renderer, assets: Assets, placed, depth_stored, toolkit) -> tuple[list, list]:
    """scene_gt_info rows and the visible masks, as calc_gt_info.py computes them."""
    dist_im = distance_image(depth_stored.astype(np.float32), toolkit)
    infos, visib_masks, full_masks = [], [], []
    for p in placed:
        _, d_gt = rend.render([(assets.meshes[p.obj_id], pose4(p.R, p.t))], depth_only=True)
        dist_gt = distance_image(d_gt.astype(np.float32), toolkit)
        mask = dist_gt > 0
        visib = visible_mask(dist_im, dist_gt, toolkit)
        n_all, n_vis = int(mask.sum()), int(visib.sum())
        infos.append({"bbox_obj": bbox(mask), "bbox_visib": bbox(visib),
                      "px_count_all": n_all,
                      "px_count_valid": int((mask & (depth_stored > 0)).sum()),
                      "px_count_visib": n_vis,
                      "visib_fract": n_vis / n_all if n_all else 0.0})
        visib_masks.append(visib)
        full_masks.append(mask)
    return infos, visib_masks, full_masks


def true_visible(rend: Renderer, assets: Assets, placed, depth_clean) -> list[np.ndarray]:
    """What a perfect segmenter sees: the pixels where the object is the nearest surface."""
    out = []
    for p in placed:
        _, d = rend.render([(assets.meshes[p.obj_id], pose4(p.R, p.t))], depth_only=True)
        out.append((d > 0) & (np.abs(d - depth_clean) < 1.0))
    return out


def detections_for(rng, scene_id, im_id, placed, visible, distractor_masks, infos):
    dets = []
    for p, vis, info in zip(placed, visible, infos):
        if vis.sum() < 40 or rng.random() < 0.06 + 0.25 * (info["visib_fract"] < 0.3):
            continue  # missed
        m = perturbed_mask(vis, rng)
        x, y, w, h = bbox(m)
        jitter = rng.integers(-2, 3, 4)
        box = [float(x + jitter[0]), float(y + jitter[1]), float(max(w + jitter[2], 2)),
               float(max(h + jitter[3], 2))]
        score = float(np.clip(0.55 + 0.35 * info["visib_fract"] + rng.normal(0, 0.12), 0.05, 1))
        dets.append({"scene_id": scene_id, "image_id": im_id, "category_id": p.obj_id,
                     "score": score, "bbox": box, "segmentation": rle(m), "time": 0.0})
    for m in distractor_masks:
        if m.sum() < 200 or rng.random() > 0.35:
            continue  # a false positive on a distractor, with a plausible score
        x, y, w, h = bbox(m)
        dets.append({"scene_id": scene_id, "image_id": im_id,
                     "category_id": int(rng.choice([s.obj_id for s in OBJECTS])),
                     "score": float(rng.uniform(0.2, 0.75)),
                     "bbox": [float(x), float(y), float(w), float(h)],
                     "segmentation": rle(perturbed_mask(m, rng)), "time": 0.0})
    return dets


def render_test_image(rend, assets, rng, scene_id, im_id, obj_ids, toolkit, out: Path):
    sdir = out / "test" / f"{scene_id:06d}"
    placed = place_objects(rng, assets, obj_ids)
    bg = background_item(assets.backgrounds[rng.integers(len(assets.backgrounds))],
                         rng.uniform(1300, 1800), rng)
    distractors = distractor_items(rng, int(rng.integers(2, 6)))
    items = [(assets.meshes[p.obj_id], pose4(p.R, p.t)) for p in placed] + distractors + [bg]
    colour, depth = rend.render(items, random_lights(rng), ambient=rng.uniform(0.15, 0.5))
    depth_stored = sensor_depth(depth, colour, rng)
    infos, visib_masks, full_masks = gt_info(rend, assets, placed, depth_stored, toolkit)
    visible = true_visible(rend, assets, placed, depth)
    d_masks = []
    for mesh, T in distractors:
        _, d = rend.render([(mesh, T)], depth_only=True)
        d_masks.append((d > 0) & (np.abs(d - depth) < 1.0))
    save_png(sdir / "rgb" / f"{im_id:06d}.png", sensor_rgb(colour, rng))
    save_depth(sdir / "depth" / f"{im_id:06d}.png", depth_stored)
    for gt_id, (m, v) in enumerate(zip(full_masks, visib_masks)):
        save_png(sdir / "mask" / f"{im_id:06d}_{gt_id:06d}.png", (m * 255).astype(np.uint8))
        save_png(sdir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", (v * 255).astype(np.uint8))
    gt = [{"cam_R_m2c": p.R.flatten().tolist(), "cam_t_m2c": p.t.tolist(), "obj_id": p.obj_id}
          for p in placed]
    dets = detections_for(rng, scene_id, im_id, placed, visible, d_masks, infos)
    return gt, infos, dets


def render_scene(rend, assets, rng, scene_id, images, toolkit, out: Path):
    sdir = out / "test" / f"{scene_id:06d}"
    cams, gts, infos, dets, targets = {}, {}, {}, [], []
    for im_id in range(images):
        ids = [s.obj_id for s in OBJECTS]
        k = int(rng.integers(min(2, len(ids)), min(4, len(ids)) + 1))
        obj_ids = sorted(rng.choice(ids, size=k, replace=False).tolist())
        gt, info, d = render_test_image(rend, assets, rng, scene_id, im_id, obj_ids, toolkit, out)
        cams[str(im_id)] = {"cam_K": K.flatten().tolist(), "depth_scale": 1.0}
        gts[str(im_id)], infos[str(im_id)] = gt, info
        dets += d
        for g, i in zip(gt, info):
            if i["visib_fract"] >= 0.1:
                targets.append({"im_id": im_id, "inst_count": 1, "obj_id": g["obj_id"],
                                "scene_id": scene_id})
        print(f"  scene {scene_id} image {im_id}: objects {obj_ids}, "
              f"visible {[round(i['visib_fract'], 2) for i in info]}, {len(d)} detections",
              flush=True)
    write_json(sdir / "scene_camera.json", cams)
    write_json(sdir / "scene_gt.json", gts)
    write_json(sdir / "scene_gt_info.json", infos)
    return dets, targets


# ----------------------------------------------------------------------------------------------
# Onboarding: the object alone, seen from above (up) and, turned over, from below (down)


def render_onboarding(rend, assets, rng, spec: ObjectSpec, views: int, out: Path):
    radius = assets.radius[spec.obj_id]
    distance = radius * K[0, 0] / (0.42 * HEIGHT)
    lights = [(pyrender.DirectionalLight(intensity=3.5), np.diag([1.0, -1.0, -1.0, 1.0]))]
    for side, flip in (("up", np.eye(3)), ("down", axis_angle([1, 0, 0], math.pi))):
        folder = out / "onboarding_static" / f"obj_{spec.obj_id:06d}_{side}"
        cams, gts, infos = {}, {}, {}
        bg_image = assets.backgrounds[rng.integers(len(assets.backgrounds))]
        for i in range(views):
            azimuth = 2 * math.pi * i / views + rng.uniform(-0.1, 0.1)
            elevation = rng.uniform(0.15, 1.25)
            eye = distance * np.array([math.cos(azimuth) * math.cos(elevation),
                                       math.sin(azimuth) * math.cos(elevation),
                                       math.sin(elevation)])
            R_w2c = look_at(eye, np.zeros(3))
            R = R_w2c @ flip
            t = -R_w2c @ eye
            bg = background_item(bg_image, distance * 3.0, rng)
            item = (assets.meshes[spec.obj_id], pose4(R, t))
            colour, depth = rend.render([item, bg], lights, ambient=0.45)
            _, d_obj = rend.render([item], depth_only=True)
            mask = d_obj > 0
            save_png(folder / "rgb" / f"{i:06d}.png", sensor_rgb(colour, rng))
            save_depth(folder / "depth" / f"{i:06d}.png", sensor_depth(depth, colour, rng))
            save_png(folder / "mask" / f"{i:06d}_000000.png", (mask * 255).astype(np.uint8))
            save_png(folder / "mask_visib" / f"{i:06d}_000000.png", (mask * 255).astype(np.uint8))
            cams[str(i)] = {"cam_K": K.flatten().tolist(), "depth_scale": 1.0,
                            "cam_R_w2c": R.flatten().tolist(), "cam_t_w2c": t.tolist()}
            gts[str(i)] = [{"cam_R_m2c": R.flatten().tolist(), "cam_t_m2c": t.tolist(),
                            "obj_id": spec.obj_id}]
            n = int(mask.sum())
            infos[str(i)] = [{"bbox_obj": bbox(mask), "bbox_visib": bbox(mask), "px_count_all": n,
                              "px_count_valid": n, "px_count_visib": n, "visib_fract": 1.0}]
        write_json(folder / "scene_camera.json", cams)
        write_json(folder / "scene_gt.json", gts)
        write_json(folder / "scene_gt_info.json", infos)


# ----------------------------------------------------------------------------------------------


def load_assets(args, rend: Renderer, out: Path):
    wheels = Wheels(args.cache)
    meshes, radius, trimeshes = {}, {}, {}
    report = {}
    for spec in OBJECTS:
        tm = load_object(wheels, spec, args.cache / "objects")
        trimeshes[spec.obj_id] = tm
        meshes[spec.obj_id] = pyrender.Mesh.from_trimesh(tm, smooth=False)
        radius[spec.obj_id] = float(np.linalg.norm(tm.vertices, axis=1).max())
    backgrounds = [wheels.image("robosuite", p) for p in BACKGROUND_TEXTURES]
    backgrounds += [wheels.image("scikit-image", p) for p in BACKGROUND_PHOTOS]
    assets = Assets(meshes, radius, backgrounds)
    infos = {}
    for spec in OBJECTS:
        tm = trimeshes[spec.obj_id]
        discrete, continuous, rep = find_symmetries(rend, meshes[spec.obj_id],
                                                    radius[spec.obj_id], args.sym_threshold,
                                                    args.sym_views)
        rep["declared_discrete"] = len(discrete)
        rep["declared_continuous"] = len(continuous)
        report[spec.name] = rep
        print(f"object {spec.obj_id} ({spec.name}): {len(tm.faces)} faces, radius "
              f"{radius[spec.obj_id]:.0f} mm, symmetries: {len(discrete)} discrete, "
              f"{len(continuous)} continuous (smallest turn difference "
              f"{min(rep['discrete'].values()):.3f})", flush=True)
        infos[str(spec.obj_id)] = model_info(tm, discrete, continuous)
        write_ply(out / "models" / f"obj_{spec.obj_id:06d}.ply", tm)
        dense = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(tm.vertices, tm.faces, 8.0))
        write_ply(out / "models_eval" / f"obj_{spec.obj_id:06d}.ply", dense)
    write_json(out / "models" / "models_info.json", infos)
    write_json(out / "models_eval" / "models_info.json", infos)
    write_json(out / "symmetry_report.json", report)
    return assets


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="dataset folder (name it lm)")
    ap.add_argument("--toolkit", type=Path,
                    help="a bop_toolkit checkout: its visibility module computes the masks "
                         "(without it, the same BOP19 rule written here)")
    ap.add_argument("--objects", default="1,2,3,4",
                    help="object ids to use, comma-separated (1 jenga, 2 tmotor, 3 bread, 4 milk)")
    ap.add_argument("--sym-views", type=int, default=16,
                    help="views per candidate turn in the symmetry test")
    ap.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "x0-foreign")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scenes", type=int, default=3)
    ap.add_argument("--images", type=int, default=8)
    ap.add_argument("--onboarding-views", type=int, default=24)
    ap.add_argument("--sym-threshold", type=float, default=0.02,
                    help="largest mean colour difference (0..1) of a declared symmetry")
    args = ap.parse_args()
    if args.toolkit is not None:
        if not (args.toolkit / "bop_toolkit_lib" / "visibility.py").exists():
            print(f"error: {args.toolkit} is not a bop_toolkit checkout "
                  "(bop_toolkit_lib/visibility.py missing)", file=sys.stderr)
            return 2
        sys.path.insert(0, str(args.toolkit))
    try:
        wanted = {int(x) for x in args.objects.split(",")}
    except ValueError:
        print(f"error: --objects {args.objects!r}: expected comma-separated ids",
              file=sys.stderr)
        return 2
    unknown = wanted - {s.obj_id for s in OBJECTS}
    if unknown:
        print(f"error: --objects: no object {sorted(unknown)}; there are 1-{len(OBJECTS)}",
              file=sys.stderr)
        return 2
    OBJECTS[:] = [s for s in OBJECTS if s.obj_id in wanted]
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    rend = Renderer()
    rng = np.random.default_rng(args.seed)
    assets = load_assets(args, rend, out)
    for spec in OBJECTS:
        print(f"onboarding object {spec.obj_id} ({spec.name})", flush=True)
        render_onboarding(rend, assets, rng, spec, args.onboarding_views, out)
    dets, targets = [], []
    for scene_id in range(1, args.scenes + 1):
        d, t = render_scene(rend, assets, rng, scene_id, args.images,
                            args.toolkit is not None, out)
        dets += d
        targets += t
    write_json(out / "test_targets_bop19.json", targets)
    images = sorted({(t["scene_id"], t["im_id"]) for t in targets})
    write_json(out / "test_targets_bop24.json",
               [{"im_id": i, "scene_id": s} for s, i in images])
    write_json(out / "default_detections" / f"foreign-gtnoise_{out.name}-test.json", dets)
    # The dataset-level camera file BOP datasets ship (what x0 eval reads for a dataset that
    # is not in the toolkit's registry).
    write_json(out / "camera.json", {"cx": K[0, 2], "cy": K[1, 2], "depth_scale": 1.0,
                                     "fx": K[0, 0], "fy": K[1, 1], "height": HEIGHT,
                                     "width": WIDTH})
    write_json(out / "x0_foreign.json", {"generator": "bench/foreign/make_foreign.py",
                                         "seed": args.seed, "scenes": args.scenes,
                                         "images": args.images,
                                         "objects": [s.name for s in OBJECTS]})
    print(f"wrote {out}: {len(OBJECTS)} objects, {args.scenes} scenes x {args.images} images, "
          f"{len(targets)} targets, {len(dets)} default detections")
    return 0


if __name__ == "__main__":
    sys.exit(main())
