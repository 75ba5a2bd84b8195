//! Procedural objects for `x0 synth`: textured, object-sized meshes (5–25 cm) with exactly
//! declared symmetries. Each object is built from planar patches; every patch gets its own cell
//! in a texture atlas whose texels are filled with a procedural 3D colour function of the surface
//! point, so the texture respects the object's declared symmetries by construction.

use nalgebra::Vector3;
use std::collections::HashMap;
use std::f64::consts::{PI, TAU};
use x0_bop::models::{ContinuousSymmetry, Mesh, ModelInfo};
use x0_core::geom::{Pose, axis_angle};
use x0_core::rng::Rng;
use x0_render::Texture;

type V3 = Vector3<f64>;

/// The shape families, in the order `x0 synth` cycles through them.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObjectKind {
    /// A box with an asymmetric texture: no symmetry.
    Box,
    /// A bottle-like solid of revolution with a texture that depends on height only:
    /// continuous symmetry about z.
    Revolved,
    /// A box whose texture is symmetric under a half turn about z: one discrete symmetry.
    HalfTurnBox,
    /// An L-shaped prism: asymmetric in shape and texture.
    LPrism,
    /// A regular n-gon prism with an n-fold texture: n−1 discrete symmetries.
    NPrism(u32),
}

impl ObjectKind {
    pub fn for_index(i: usize, rng: &mut Rng) -> Self {
        match i % 5 {
            0 => ObjectKind::Box,
            1 => ObjectKind::Revolved,
            2 => ObjectKind::HalfTurnBox,
            3 => ObjectKind::LPrism,
            _ => ObjectKind::NPrism(rng.int(3, 6) as u32),
        }
    }

    pub fn name(&self) -> String {
        match self {
            ObjectKind::Box => "box".into(),
            ObjectKind::Revolved => "revolved".into(),
            ObjectKind::HalfTurnBox => "half-turn-box".into(),
            ObjectKind::LPrism => "l-prism".into(),
            ObjectKind::NPrism(n) => format!("{n}-gon-prism"),
        }
    }
}

/// A generated object: the textured model (`models/`), the eval model (`models_eval/`, shared
/// vertices, subdivided), the atlas texture, and the `models_info` entries.
#[derive(Clone, Debug)]
pub struct SynthObject {
    pub obj_id: u32,
    pub kind: ObjectKind,
    pub model: Mesh,
    pub eval: Mesh,
    pub texture: Texture,
    pub info: ModelInfo,
    pub eval_info: ModelInfo,
}

/// A planar patch, corners counter-clockwise seen from outside.
#[derive(Clone, Debug)]
enum Patch {
    Tri([V3; 3]),
    Quad([V3; 4]),
}

impl Patch {
    fn corners(&self) -> &[V3] {
        match self {
            Patch::Tri(c) => c,
            Patch::Quad(c) => c,
        }
    }
    fn translate(&mut self, d: &V3) {
        match self {
            Patch::Tri(c) => c.iter_mut().for_each(|p| *p += d),
            Patch::Quad(c) => c.iter_mut().for_each(|p| *p += d),
        }
    }
    fn area(&self) -> f64 {
        let c = self.corners();
        let tri = |a: &V3, b: &V3, d: &V3| 0.5 * (b - a).cross(&(d - a)).norm();
        match self {
            Patch::Tri(_) => tri(&c[0], &c[1], &c[2]),
            Patch::Quad(_) => tri(&c[0], &c[1], &c[2]) + tri(&c[0], &c[2], &c[3]),
        }
    }
    /// Triangles as corner-index triples.
    fn tris(&self) -> &'static [[usize; 3]] {
        match self {
            Patch::Tri(_) => &[[0, 1, 2]],
            Patch::Quad(_) => &[[0, 1, 2], [0, 2, 3]],
        }
    }
}

/// Symmetry of the texture pattern: the pattern is evaluated at a canonical point.
#[derive(Clone, Copy, Debug)]
enum PatternSymmetry {
    None,
    /// n-fold about the z axis through (ox, oy).
    Discrete {
        n: u32,
        ox: f64,
        oy: f64,
    },
    /// Continuous about the z axis through the origin.
    Continuous,
}

struct Pattern {
    symmetry: PatternSymmetry,
    palette: [[f32; 3]; 4],
    scale: f64,
    seed: u64,
    stripe_dir: V3,
    stripe_freq: f64,
    spots: Vec<(V3, f64, [f32; 3])>,
}

fn hash3(seed: u64, x: i64, y: i64, z: i64) -> f64 {
    let mut h = seed ^ (x as u64).wrapping_mul(0x9E37_79B1_85EB_CA87);
    h ^= (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h = h.rotate_left(31) ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

fn value_noise(seed: u64, p: &V3) -> f64 {
    let (fx, fy, fz) = (p.x.floor(), p.y.floor(), p.z.floor());
    let s = |t: f64| t * t * (3.0 - 2.0 * t);
    let (tx, ty, tz) = (s(p.x - fx), s(p.y - fy), s(p.z - fz));
    let (ix, iy, iz) = (fx as i64, fy as i64, fz as i64);
    let mut acc = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let w = (if dx == 1 { tx } else { 1.0 - tx })
                    * (if dy == 1 { ty } else { 1.0 - ty })
                    * (if dz == 1 { tz } else { 1.0 - tz });
                acc += w * hash3(seed, ix + dx, iy + dy, iz + dz);
            }
        }
    }
    acc
}

impl Pattern {
    fn canonical(&self, p: &V3) -> V3 {
        match self.symmetry {
            PatternSymmetry::None => *p,
            PatternSymmetry::Continuous => V3::new((p.x * p.x + p.y * p.y).sqrt(), 0.0, p.z),
            PatternSymmetry::Discrete { n, ox, oy } => {
                let (x, y) = (p.x - ox, p.y - oy);
                let r = (x * x + y * y).sqrt();
                let sector = TAU / n as f64;
                let a = y.atan2(x).rem_euclid(TAU) % sector;
                V3::new(ox + r * a.cos(), oy + r * a.sin(), p.z)
            }
        }
    }

    fn color(&self, p: &V3) -> [f32; 3] {
        let q = self.canonical(p);
        let mut n = 0.0;
        let mut amp = 0.5;
        let mut freq = 1.0 / self.scale;
        for o in 0..4 {
            n += amp * value_noise(self.seed.wrapping_add(o), &(q * freq));
            amp *= 0.5;
            freq *= 2.1;
        }
        let n = (n / 0.9375).clamp(0.0, 1.0) * 3.0;
        let i = (n.floor() as usize).min(2);
        let t = (n - i as f64) as f32;
        let (a, b) = (self.palette[i], self.palette[i + 1]);
        let mut c: [f32; 3] = std::array::from_fn(|k| a[k] * (1.0 - t) + b[k] * t);
        let s = (q.dot(&self.stripe_dir) * self.stripe_freq).sin();
        if s > 0.93 {
            c = [c[0] * 0.35, c[1] * 0.35, c[2] * 0.35];
        }
        for (centre, r, col) in &self.spots {
            let d = (q - centre).norm();
            if d < *r {
                c = if d > r - 1.2 {
                    [0.05, 0.05, 0.05]
                } else {
                    *col
                };
            }
        }
        c
    }
}

fn random_color(rng: &mut Rng) -> [f32; 3] {
    // HSV with full hue range, fairly saturated.
    let h = rng.f64() * 6.0;
    let s = rng.range(0.45, 1.0);
    let v = rng.range(0.45, 1.0);
    let i = h.floor() as i32;
    let f = h - i as f64;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    let (r, g, b) = match i {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    };
    [r as f32, g as f32, b as f32]
}

fn box_patches(sx: f64, sy: f64, sz: f64) -> Vec<Patch> {
    let h = V3::new(sx / 2.0, sy / 2.0, sz / 2.0);
    let mut out = Vec::new();
    for k in 0..3 {
        for sign in [1.0, -1.0] {
            let (a, b) = ((k + 1) % 3, (k + 2) % 3);
            // u × v = sign · e_k
            let (u, v) = if sign > 0.0 { (a, b) } else { (b, a) };
            let mut centre = V3::zeros();
            centre[k] = sign * h[k];
            let mut du = V3::zeros();
            du[u] = h[u];
            let mut dv = V3::zeros();
            dv[v] = h[v];
            out.push(Patch::Quad([
                centre - du - dv,
                centre + du - dv,
                centre + du + dv,
                centre - du + dv,
            ]));
        }
    }
    out
}

/// Extrude a counter-clockwise polygon (sides) with caps made of the given convex pieces.
fn prism_patches(poly: &[(f64, f64)], caps: &[Vec<(f64, f64)>], z0: f64, z1: f64) -> Vec<Patch> {
    let mut out = Vec::new();
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        out.push(Patch::Quad([
            V3::new(a.0, a.1, z0),
            V3::new(b.0, b.1, z0),
            V3::new(b.0, b.1, z1),
            V3::new(a.0, a.1, z1),
        ]));
    }
    for piece in caps {
        let top: Vec<V3> = piece.iter().map(|p| V3::new(p.0, p.1, z1)).collect();
        let bot: Vec<V3> = piece.iter().rev().map(|p| V3::new(p.0, p.1, z0)).collect();
        for c in [top, bot] {
            match c.len() {
                3 => out.push(Patch::Tri([c[0], c[1], c[2]])),
                4 => out.push(Patch::Quad([c[0], c[1], c[2], c[3]])),
                _ => unreachable!("cap pieces are triangles or quads"),
            }
        }
    }
    out
}

fn revolved_patches(profile: &[(f64, f64)], segments: usize) -> Vec<Patch> {
    let at = |r: f64, i: usize, z: f64| {
        let a = TAU * i as f64 / segments as f64;
        V3::new(r * a.cos(), r * a.sin(), z)
    };
    let mut out = Vec::new();
    for j in 0..profile.len() - 1 {
        let ((r0, z0), (r1, z1)) = (profile[j], profile[j + 1]);
        for i in 0..segments {
            out.push(Patch::Quad([
                at(r0, i, z0),
                at(r0, i + 1, z0),
                at(r1, i + 1, z1),
                at(r1, i, z1),
            ]));
        }
    }
    let (rb, zb) = profile[0];
    let (rt, zt) = profile[profile.len() - 1];
    for i in 0..segments {
        out.push(Patch::Tri([
            V3::new(0.0, 0.0, zb),
            at(rb, i + 1, zb),
            at(rb, i, zb),
        ]));
        out.push(Patch::Tri([
            V3::new(0.0, 0.0, zt),
            at(rt, i, zt),
            at(rt, i + 1, zt),
        ]));
    }
    out
}

struct Shape {
    patches: Vec<Patch>,
    pattern_sym: PatternSymmetry,
    discrete: Vec<Pose>,
    continuous: Vec<ContinuousSymmetry>,
}

fn make_shape(kind: ObjectKind, rng: &mut Rng) -> Shape {
    match kind {
        ObjectKind::Box | ObjectKind::HalfTurnBox => {
            let mut d = [
                rng.range(50.0, 150.0),
                rng.range(50.0, 150.0),
                rng.range(40.0, 120.0),
            ];
            // Keep the sides clearly distinct so the shape has no extra symmetry by accident.
            if (d[0] - d[1]).abs() < 12.0 {
                d[1] = d[0] + 20.0;
            }
            let half_turn = kind == ObjectKind::HalfTurnBox;
            Shape {
                patches: box_patches(d[0], d[1], d[2]),
                pattern_sym: if half_turn {
                    PatternSymmetry::Discrete {
                        n: 2,
                        ox: 0.0,
                        oy: 0.0,
                    }
                } else {
                    PatternSymmetry::None
                },
                discrete: if half_turn {
                    vec![Pose::new(axis_angle(V3::z(), PI), V3::zeros())]
                } else {
                    vec![]
                },
                continuous: vec![],
            }
        }
        ObjectKind::Revolved => {
            let h = rng.range(90.0, 190.0);
            let r = rng.range(28.0, 48.0);
            let shape = [
                1.0,
                1.0,
                rng.range(0.85, 1.05),
                rng.range(0.7, 0.9),
                rng.range(0.4, 0.5),
                rng.range(0.38, 0.46),
            ];
            let zs = [0.0, 0.06, 0.45, 0.68, 0.82, 1.0];
            let profile: Vec<(f64, f64)> = zs
                .iter()
                .zip(&shape)
                .map(|(z, s)| (r * s, (z - 0.5) * h))
                .collect();
            Shape {
                patches: revolved_patches(&profile, 48),
                pattern_sym: PatternSymmetry::Continuous,
                discrete: vec![],
                continuous: vec![ContinuousSymmetry {
                    axis: [0.0, 0.0, 1.0],
                    offset: [0.0, 0.0, 0.0],
                }],
            }
        }
        ObjectKind::LPrism => {
            let (a, b) = (rng.range(90.0, 170.0), rng.range(90.0, 170.0));
            let (c, d) = (a * rng.range(0.35, 0.55), b * rng.range(0.35, 0.55));
            let e = rng.range(30.0, 70.0);
            let poly = [(0.0, 0.0), (a, 0.0), (a, d), (c, d), (c, b), (0.0, b)];
            let caps = vec![
                vec![(0.0, 0.0), (a, 0.0), (a, d), (0.0, d)],
                vec![(0.0, d), (c, d), (c, b), (0.0, b)],
            ];
            Shape {
                patches: prism_patches(&poly, &caps, -e / 2.0, e / 2.0),
                pattern_sym: PatternSymmetry::None,
                discrete: vec![],
                continuous: vec![],
            }
        }
        ObjectKind::NPrism(n) => {
            let r = rng.range(35.0, 65.0);
            let h = rng.range(40.0, 130.0);
            let poly: Vec<(f64, f64)> = (0..n)
                .map(|i| {
                    let a = TAU * i as f64 / n as f64;
                    (r * a.cos(), r * a.sin())
                })
                .collect();
            let caps: Vec<Vec<(f64, f64)>> = (0..n as usize)
                .map(|i| vec![(0.0, 0.0), poly[i], poly[(i + 1) % n as usize]])
                .collect();
            let discrete = (1..n)
                .map(|k| Pose::new(axis_angle(V3::z(), TAU * k as f64 / n as f64), V3::zeros()))
                .collect();
            Shape {
                patches: prism_patches(&poly, &caps, -h / 2.0, h / 2.0),
                pattern_sym: PatternSymmetry::Discrete {
                    n,
                    ox: 0.0,
                    oy: 0.0,
                },
                discrete,
                continuous: vec![],
            }
        }
    }
}

/// Shelf-pack rectangles (w, h) into a fixed width; returns positions and the total height.
fn shelf_pack(sizes: &[(u32, u32)], width: u32) -> (Vec<(u32, u32)>, u32) {
    let mut order: Vec<usize> = (0..sizes.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse((sizes[i].1, sizes[i].0)));
    let mut pos = vec![(0, 0); sizes.len()];
    let (mut x, mut y, mut shelf_h) = (0u32, 0u32, 0u32);
    for i in order {
        let (w, h) = sizes[i];
        if x + w > width {
            y += shelf_h;
            x = 0;
            shelf_h = 0;
        }
        pos[i] = (x, y);
        x += w;
        shelf_h = shelf_h.max(h);
    }
    (pos, y + shelf_h)
}

fn barycentric_2d(p: (f64, f64), a: (f64, f64), b: (f64, f64), c: (f64, f64)) -> [f64; 3] {
    let det = (b.0 - a.0) * (c.1 - a.1) - (c.0 - a.0) * (b.1 - a.1);
    let l1 = ((p.0 - a.0) * (c.1 - a.1) - (c.0 - a.0) * (p.1 - a.1)) / det;
    let l2 = ((b.0 - a.0) * (p.1 - a.1) - (p.0 - a.0) * (b.1 - a.1)) / det;
    [1.0 - l1 - l2, l1, l2]
}

/// Generate object `obj_id` of the given kind.
pub fn generate(obj_id: u32, kind: ObjectKind, rng: &mut Rng) -> SynthObject {
    let mut shape = make_shape(kind, rng);
    // Origin at the centre of the bounding box; symmetries follow the shift.
    let (mut lo, mut hi) = (V3::repeat(f64::INFINITY), V3::repeat(f64::NEG_INFINITY));
    for p in shape.patches.iter().flat_map(|p| p.corners()) {
        lo = lo.inf(p);
        hi = hi.sup(p);
    }
    let c = (lo + hi) / 2.0;
    for p in &mut shape.patches {
        p.translate(&-c);
    }
    // x ↦ R x + t in the old frame becomes x' ↦ R x' + (R c + t − c).
    let discrete: Vec<Pose> = shape
        .discrete
        .iter()
        .map(|s| Pose::new(s.r, s.r * c + s.t - c))
        .collect();
    let continuous: Vec<ContinuousSymmetry> = shape
        .continuous
        .iter()
        .map(|s| ContinuousSymmetry {
            axis: s.axis,
            offset: [s.offset[0] - c.x, s.offset[1] - c.y, s.offset[2] - c.z],
        })
        .collect();
    let pattern_sym = match shape.pattern_sym {
        PatternSymmetry::Discrete { n, ox, oy } => PatternSymmetry::Discrete {
            n,
            ox: ox - c.x,
            oy: oy - c.y,
        },
        other => other,
    };
    if matches!(pattern_sym, PatternSymmetry::Continuous) {
        assert!(
            c.x.abs() < 1e-9 && c.y.abs() < 1e-9,
            "revolved objects are centred on their axis"
        );
    }

    // The pattern, with spots sampled on the surface.
    let total_area: f64 = shape.patches.iter().map(|p| p.area()).sum();
    let mut pattern = Pattern {
        symmetry: pattern_sym,
        palette: [
            random_color(rng),
            random_color(rng),
            random_color(rng),
            random_color(rng),
        ],
        scale: rng.range(15.0, 35.0),
        seed: rng.next_u64(),
        stripe_dir: V3::new(rng.normal(), rng.normal(), rng.normal()).normalize(),
        stripe_freq: rng.range(0.15, 0.35),
        spots: Vec::new(),
    };
    let n_spots = rng.int(14, 26) as usize;
    for _ in 0..n_spots {
        let mut pick = rng.f64() * total_area;
        let mut chosen = &shape.patches[0];
        for p in &shape.patches {
            pick -= p.area();
            chosen = p;
            if pick <= 0.0 {
                break;
            }
        }
        let cs = chosen.corners();
        let (mut a, mut b) = (rng.f64(), rng.f64());
        if a + b > 1.0 {
            (a, b) = (1.0 - a, 1.0 - b);
        }
        let tri = chosen.tris()[rng.int(0, chosen.tris().len() as i64 - 1) as usize];
        let p = cs[tri[0]] + (cs[tri[1]] - cs[tri[0]]) * a + (cs[tri[2]] - cs[tri[0]]) * b;
        let centre = pattern.canonical(&p);
        pattern
            .spots
            .push((centre, rng.range(5.0, 14.0), random_color(rng)));
    }

    // Texture atlas: one cell per patch.
    let density = (1.0e6 / total_area).sqrt().min(3.0);
    let pad = 2u32;
    let cells: Vec<(u32, u32)> = shape
        .patches
        .iter()
        .map(|p| {
            let c = p.corners();
            let (lu, lv) = match p {
                Patch::Quad(_) => (
                    (c[1] - c[0]).norm().max((c[2] - c[3]).norm()),
                    (c[3] - c[0]).norm().max((c[2] - c[1]).norm()),
                ),
                Patch::Tri(_) => ((c[1] - c[0]).norm(), (c[2] - c[0]).norm()),
            };
            (
                (lu * density).ceil().max(2.0) as u32 + 2 * pad,
                (lv * density).ceil().max(2.0) as u32 + 2 * pad,
            )
        })
        .collect();
    let atlas_w = 1024u32;
    let (pos, used_h) = shelf_pack(&cells, atlas_w);
    let atlas_h = used_h.div_ceil(16) * 16;
    let mut tex = vec![0u8; (atlas_w * atlas_h * 3) as usize];

    let mut model = Mesh {
        normals: Some(vec![]),
        colors: Some(vec![]),
        uvs: Some(vec![]),
        texture_file: Some(format!("obj_{obj_id:06}.png")),
        ..Default::default()
    };
    for (pi, patch) in shape.patches.iter().enumerate() {
        let (x0, y0) = pos[pi];
        let (cw, ch) = cells[pi];
        // Texel-space corners of the patch inside its cell (y down).
        let (xa, xb) = ((x0 + pad) as f64, (x0 + cw - pad) as f64);
        let (ya, yb) = ((y0 + pad) as f64, (y0 + ch - pad) as f64);
        let tc: Vec<(f64, f64)> = match patch {
            Patch::Quad(_) => vec![(xa, yb), (xb, yb), (xb, ya), (xa, ya)],
            Patch::Tri(_) => vec![(xa, yb), (xb, yb), (xa, ya)],
        };
        let corners = patch.corners();
        for ty in y0..y0 + ch {
            for tx in x0..x0 + cw {
                let p2 = (tx as f64 + 0.5, ty as f64 + 0.5);
                let mut best: Option<([f64; 3], [usize; 3])> = None;
                for t in patch.tris() {
                    let b = barycentric_2d(p2, tc[t[0]], tc[t[1]], tc[t[2]]);
                    let m = b.iter().cloned().fold(f64::INFINITY, f64::min);
                    if best
                        .as_ref()
                        .is_none_or(|(bb, _)| bb.iter().cloned().fold(f64::INFINITY, f64::min) < m)
                    {
                        best = Some((b, *t));
                    }
                }
                let (b, t) = best.expect("patch has triangles");
                let p3 = corners[t[0]] * b[0] + corners[t[1]] * b[1] + corners[t[2]] * b[2];
                let col = pattern.color(&p3);
                let o = ((ty * atlas_w + tx) * 3) as usize;
                for k in 0..3 {
                    tex[o + k] = (col[k].clamp(0.0, 1.0) * 255.0).round() as u8;
                }
            }
        }
        let n = (corners[1] - corners[0])
            .cross(&(corners[corners.len() - 1] - corners[0]))
            .normalize();
        let base = model.vertices.len() as u32;
        for (k, p) in corners.iter().enumerate() {
            model.vertices.push([p.x as f32, p.y as f32, p.z as f32]);
            model
                .normals
                .as_mut()
                .unwrap()
                .push([n.x as f32, n.y as f32, n.z as f32]);
            let col = pattern.color(p);
            model.colors.as_mut().unwrap().push([
                (col[0].clamp(0.0, 1.0) * 255.0) as u8,
                (col[1].clamp(0.0, 1.0) * 255.0) as u8,
                (col[2].clamp(0.0, 1.0) * 255.0) as u8,
            ]);
            let (u, v) = tc[k];
            model.uvs.as_mut().unwrap().push([
                (u / atlas_w as f64) as f32,
                (1.0 - v / atlas_h as f64) as f32,
            ]);
        }
        for t in patch.tris() {
            model
                .faces
                .push([base + t[0] as u32, base + t[1] as u32, base + t[2] as u32]);
        }
    }

    let eval = eval_mesh(&shape.patches, 8.0);
    let mut info = model.info();
    let mut eval_info = eval.info();
    for i in [&mut info, &mut eval_info] {
        i.symmetries_discrete = discrete.iter().map(|s| s.to_row_major_4x4()).collect();
        i.symmetries_continuous = continuous.clone();
    }
    SynthObject {
        obj_id,
        kind,
        model,
        eval,
        texture: Texture {
            width: atlas_w,
            height: atlas_h,
            data: tex,
        },
        info,
        eval_info,
    }
}

/// The eval model: patches subdivided so that no edge is longer than `max_edge` mm, with
/// vertices shared between patches.
fn eval_mesh(patches: &[Patch], max_edge: f64) -> Mesh {
    let mut mesh = Mesh::default();
    let mut index: HashMap<[i64; 3], u32> = HashMap::new();
    let mut vid = |p: V3, mesh: &mut Mesh| -> u32 {
        let key = [
            (p.x * 1e3).round() as i64,
            (p.y * 1e3).round() as i64,
            (p.z * 1e3).round() as i64,
        ];
        *index.entry(key).or_insert_with(|| {
            mesh.vertices.push([p.x as f32, p.y as f32, p.z as f32]);
            (mesh.vertices.len() - 1) as u32
        })
    };
    for patch in patches {
        match patch {
            Patch::Quad(c) => {
                let nu = (((c[1] - c[0]).norm().max((c[2] - c[3]).norm())) / max_edge)
                    .ceil()
                    .max(1.0) as usize;
                let nv = (((c[3] - c[0]).norm().max((c[2] - c[1]).norm())) / max_edge)
                    .ceil()
                    .max(1.0) as usize;
                let at = |i: usize, j: usize| {
                    let (s, t) = (i as f64 / nu as f64, j as f64 / nv as f64);
                    c[0] * ((1.0 - s) * (1.0 - t))
                        + c[1] * (s * (1.0 - t))
                        + c[2] * (s * t)
                        + c[3] * ((1.0 - s) * t)
                };
                let mut ids = vec![vec![0u32; nv + 1]; nu + 1];
                for (i, row) in ids.iter_mut().enumerate() {
                    for (j, id) in row.iter_mut().enumerate() {
                        *id = vid(at(i, j), &mut mesh);
                    }
                }
                for i in 0..nu {
                    for j in 0..nv {
                        let (a, b, cc, d) =
                            (ids[i][j], ids[i + 1][j], ids[i + 1][j + 1], ids[i][j + 1]);
                        mesh.faces.push([a, b, cc]);
                        mesh.faces.push([a, cc, d]);
                    }
                }
            }
            Patch::Tri(c) => {
                let longest = (c[1] - c[0])
                    .norm()
                    .max((c[2] - c[1]).norm())
                    .max((c[0] - c[2]).norm());
                let n = (longest / max_edge).ceil().max(1.0) as usize;
                let at = |i: usize, j: usize| {
                    c[0] + (c[1] - c[0]) * (i as f64 / n as f64)
                        + (c[2] - c[0]) * (j as f64 / n as f64)
                };
                let mut ids = vec![vec![0u32; n + 1]; n + 1];
                for (i, row) in ids.iter_mut().enumerate() {
                    for (j, id) in row.iter_mut().enumerate().take(n + 1 - i) {
                        *id = vid(at(i, j), &mut mesh);
                    }
                }
                for i in 0..n {
                    for j in 0..n - i {
                        mesh.faces.push([ids[i][j], ids[i + 1][j], ids[i][j + 1]]);
                        if i + j + 1 < n {
                            mesh.faces
                                .push([ids[i + 1][j], ids[i + 1][j + 1], ids[i][j + 1]]);
                        }
                    }
                }
            }
        }
    }
    mesh
}
