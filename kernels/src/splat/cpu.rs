//! The CPU reference of the 3DGS pipeline, in f64, parallel over tiles with rayon.
//!
//! It is the oracle the GPU kernels are tested against, the fallback backend where no GPU is
//! usable, and (because it is f64) the forward that finite differences are taken of.

use rayon::prelude::*;

use super::*;

/// Gaussians in f64 (see [`Gaussians`] for the layout).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Gaussians64 {
    pub means: Vec<[f64; 3]>,
    pub log_scales: Vec<[f64; 3]>,
    pub quats: Vec<[f64; 4]>,
    pub opacity_logits: Vec<f64>,
    pub sh: Vec<f64>,
    pub sh_degree: u32,
}

impl From<&Gaussians> for Gaussians64 {
    fn from(g: &Gaussians) -> Self {
        let v3 = |a: &[f32; 3]| a.map(f64::from);
        Gaussians64 {
            means: g.means.iter().map(v3).collect(),
            log_scales: g.log_scales.iter().map(v3).collect(),
            quats: g.quats.iter().map(|q| q.map(f64::from)).collect(),
            opacity_logits: g.opacity_logits.iter().map(|&o| o as f64).collect(),
            sh: g.sh.iter().map(|&s| s as f64).collect(),
            sh_degree: g.sh_degree,
        }
    }
}

impl Gaussians64 {
    pub fn len(&self) -> usize {
        self.means.len()
    }
    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }
    pub fn k(&self) -> usize {
        sh_coeffs(self.sh_degree)
    }
}

/// One Gaussian after projection.
#[derive(Clone, Copy, Debug, Default)]
pub struct Projected {
    pub visible: bool,
    pub xy: [f64; 2],
    pub depth: f64,
    /// Inverse 2D covariance `(a, b, c)`: `q = a dx² + 2 b dx dy + c dy²`.
    pub conic: [f64; 3],
    pub radius: f64,
    pub color: [f64; 3],
    pub opacity: f64,
    /// Tile rectangle `[x0, y0, x1, y1)`.
    pub rect: [u32; 4],
}

/// Images in f64.
#[derive(Clone, Debug, Default)]
pub struct Render64 {
    pub color: Vec<f64>,
    pub alpha: Vec<f64>,
    pub depth: Vec<f64>,
    pub visible: usize,
    pub intersections: usize,
}

/// Per-pixel loss gradients in f64.
#[derive(Clone, Debug, Default)]
pub struct PixelGrads64 {
    pub color: Vec<f64>,
    pub alpha: Vec<f64>,
    pub depth: Vec<f64>,
}

impl From<&PixelGrads> for PixelGrads64 {
    fn from(p: &PixelGrads) -> Self {
        let c = |v: &Vec<f32>| v.iter().map(|&x| x as f64).collect();
        PixelGrads64 {
            color: c(&p.color),
            alpha: c(&p.alpha),
            depth: c(&p.depth),
        }
    }
}

/// Gradients in f64.
#[derive(Clone, Debug, Default)]
pub struct Grads64 {
    pub means: Vec<[f64; 3]>,
    pub log_scales: Vec<[f64; 3]>,
    pub quats: Vec<[f64; 4]>,
    pub opacity_logits: Vec<f64>,
    pub sh: Vec<f64>,
    pub pose: [f64; 6],
    pub mean2d_norm: Vec<f64>,
    pub radii: Vec<f64>,
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Rotation matrix of a normalised `wxyz` quaternion.
pub fn quat_to_mat(q: &[f64; 4]) -> [[f64; 3]; 3] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// The 16 real SH basis functions at a unit direction.
pub fn sh_basis(d: [f64; 3], degree: u32) -> [f64; 16] {
    let (x, y, z) = (d[0], d[1], d[2]);
    let mut b = [0.0; 16];
    b[0] = SH_C0;
    if degree >= 1 {
        b[1] = -SH_C1 * y;
        b[2] = SH_C1 * z;
        b[3] = -SH_C1 * x;
    }
    if degree >= 2 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        b[4] = SH_C2[0] * x * y;
        b[5] = SH_C2[1] * y * z;
        b[6] = SH_C2[2] * (2.0 * zz - xx - yy);
        b[7] = SH_C2[3] * x * z;
        b[8] = SH_C2[4] * (xx - yy);
    }
    if degree >= 3 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        b[9] = SH_C3[0] * y * (3.0 * xx - yy);
        b[10] = SH_C3[1] * x * y * z;
        b[11] = SH_C3[2] * y * (4.0 * zz - xx - yy);
        b[12] = SH_C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy);
        b[13] = SH_C3[4] * x * (4.0 * zz - xx - yy);
        b[14] = SH_C3[5] * z * (xx - yy);
        b[15] = SH_C3[6] * x * (xx - 3.0 * yy);
    }
    b
}

/// Partial derivatives of the basis functions w.r.t. (x, y, z) of the direction.
pub fn sh_basis_grad(d: [f64; 3], degree: u32) -> [[f64; 3]; 16] {
    let (x, y, z) = (d[0], d[1], d[2]);
    let mut g = [[0.0; 3]; 16];
    if degree >= 1 {
        g[1] = [0.0, -SH_C1, 0.0];
        g[2] = [0.0, 0.0, SH_C1];
        g[3] = [-SH_C1, 0.0, 0.0];
    }
    if degree >= 2 {
        g[4] = [SH_C2[0] * y, SH_C2[0] * x, 0.0];
        g[5] = [0.0, SH_C2[1] * z, SH_C2[1] * y];
        g[6] = [-2.0 * SH_C2[2] * x, -2.0 * SH_C2[2] * y, 4.0 * SH_C2[2] * z];
        g[7] = [SH_C2[3] * z, 0.0, SH_C2[3] * x];
        g[8] = [2.0 * SH_C2[4] * x, -2.0 * SH_C2[4] * y, 0.0];
    }
    if degree >= 3 {
        let (xx, yy, zz) = (x * x, y * y, z * z);
        g[9] = [
            SH_C3[0] * 6.0 * x * y,
            SH_C3[0] * (3.0 * xx - 3.0 * yy),
            0.0,
        ];
        g[10] = [SH_C3[1] * y * z, SH_C3[1] * x * z, SH_C3[1] * x * y];
        g[11] = [
            -2.0 * SH_C3[2] * x * y,
            SH_C3[2] * (4.0 * zz - xx - 3.0 * yy),
            8.0 * SH_C3[2] * y * z,
        ];
        g[12] = [
            -6.0 * SH_C3[3] * x * z,
            -6.0 * SH_C3[3] * y * z,
            SH_C3[3] * (6.0 * zz - 3.0 * xx - 3.0 * yy),
        ];
        g[13] = [
            SH_C3[4] * (4.0 * zz - 3.0 * xx - yy),
            -2.0 * SH_C3[4] * x * y,
            8.0 * SH_C3[4] * x * z,
        ];
        g[14] = [
            2.0 * SH_C3[5] * x * z,
            -2.0 * SH_C3[5] * y * z,
            SH_C3[5] * (xx - yy),
        ];
        g[15] = [
            SH_C3[6] * (3.0 * xx - 3.0 * yy),
            -6.0 * SH_C3[6] * x * y,
            0.0,
        ];
    }
    g
}

/// Intermediate values of one Gaussian's projection, kept for the backward pass.
#[derive(Clone, Copy, Debug, Default)]
struct ProjCache {
    mc: [f64; 3],
    cov_c: [[f64; 3]; 3],
    j: [[f64; 3]; 2],
    clamped: [bool; 2],
    tx: f64,
    ty: f64,
    cov2: [f64; 3],
    rot: [[f64; 3]; 3],
    scale: [f64; 3],
    dir: [f64; 3],
    dir_norm: f64,
    color_raw: [f64; 3],
}

fn project_one(
    g: &Gaussians64,
    i: usize,
    cam: &Camera,
    pose: &Pose,
    cam_obj: &[f64; 3],
) -> (Projected, ProjCache) {
    let mut p = Projected::default();
    let mut c = ProjCache::default();
    let m = g.means[i];
    let mc = matvec3(&pose.r, &m);
    let mc = [mc[0] + pose.t[0], mc[1] + pose.t[1], mc[2] + pose.t[2]];
    c.mc = mc;
    let z = mc[2];
    let q = g.quats[i];
    let qn = q.iter().map(|v| v * v).sum::<f64>();
    let finite = m
        .iter()
        .chain(g.log_scales[i].iter())
        .chain(q.iter())
        .all(|v| v.is_finite())
        && g.opacity_logits[i].is_finite();
    if !(z > cam.near && z < cam.far && qn > 0.0 && finite) {
        return (p, c);
    }
    let rot = quat_to_mat(&q);
    let scale = g.log_scales[i].map(f64::exp);
    // Σ = (R S)(R S)ᵀ
    let mut ms = [[0.0; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            ms[a][b] = rot[a][b] * scale[b];
        }
    }
    let cov = matmul3(&ms, &transpose3(&ms));
    let cov_c = matmul3(&matmul3(&pose.r, &cov), &transpose3(&pose.r));
    let lim = cam.clamp_limits();
    let (xz, yz) = (mc[0] / z, mc[1] / z);
    let tx = z * xz.clamp(lim[0], lim[1]);
    let ty = z * yz.clamp(lim[2], lim[3]);
    c.clamped = [xz < lim[0] || xz > lim[1], yz < lim[2] || yz > lim[3]];
    let j = [
        [cam.fx / z, 0.0, -cam.fx * tx / (z * z)],
        [0.0, cam.fy / z, -cam.fy * ty / (z * z)],
    ];
    // Σ₂ = J Σc Jᵀ + low-pass
    let mut jc = [[0.0; 3]; 2];
    for a in 0..2 {
        for b in 0..3 {
            jc[a][b] = (0..3).map(|k| j[a][k] * cov_c[k][b]).sum();
        }
    }
    let s00 = (0..3).map(|k| jc[0][k] * j[0][k]).sum::<f64>() + LOW_PASS;
    let s01 = (0..3).map(|k| jc[0][k] * j[1][k]).sum::<f64>();
    let s11 = (0..3).map(|k| jc[1][k] * j[1][k]).sum::<f64>() + LOW_PASS;
    let det = s00 * s11 - s01 * s01;
    if det.is_nan() || det <= 0.0 {
        return (p, c);
    }
    let mid = 0.5 * (s00 + s11);
    let lambda = mid + (mid * mid - det).max(0.1).sqrt();
    let radius = (3.0 * lambda.sqrt()).ceil();
    let xy = [cam.fx * mc[0] / z + cam.cx, cam.fy * mc[1] / z + cam.cy];
    let rect = tile_rect(xy, radius, cam);
    if radius <= 0.0 || rect[0] >= rect[2] || rect[1] >= rect[3] {
        return (p, c);
    }
    // SH colour from the view direction in the object frame: d = μ − c_o.
    let dir = [m[0] - cam_obj[0], m[1] - cam_obj[1], m[2] - cam_obj[2]];
    let dn = (dir[0] * dir[0] + dir[1] * dir[1] + dir[2] * dir[2]).sqrt();
    let du = if dn > 0.0 {
        dir.map(|v| v / dn)
    } else {
        [0.0, 0.0, 1.0]
    };
    let basis = sh_basis(du, g.sh_degree);
    let k = g.k();
    let mut raw = [0.5; 3];
    for (kk, b) in basis.iter().enumerate().take(k) {
        for (ch, r) in raw.iter_mut().enumerate() {
            *r += b * g.sh[(i * k + kk) * 3 + ch];
        }
    }
    p.visible = true;
    p.xy = xy;
    p.depth = z;
    p.conic = [s11 / det, -s01 / det, s00 / det];
    p.radius = radius;
    p.color = raw.map(|v| v.max(0.0));
    p.opacity = sigmoid(g.opacity_logits[i]);
    p.rect = rect;
    c.cov_c = cov_c;
    c.j = j;
    c.tx = tx;
    c.ty = ty;
    c.cov2 = [s00, s01, s11];
    c.rot = rot;
    c.scale = scale;
    c.dir = dir;
    c.dir_norm = dn;
    c.color_raw = raw;
    (p, c)
}

/// Tile rectangle `[x0, y0, x1, y1)` covered by a splat (the 3DGS `getRect`).
pub fn tile_rect(xy: [f64; 2], radius: f64, cam: &Camera) -> [u32; 4] {
    let (tx, ty) = (cam.tiles_x() as i64, cam.tiles_y() as i64);
    let t = TILE as f64;
    let f = |v: f64, hi: i64| (v as i64).clamp(0, hi) as u32;
    [
        f((xy[0] - radius) / t, tx),
        f((xy[1] - radius) / t, ty),
        f((xy[0] + radius + t - 1.0) / t, tx),
        f((xy[1] + radius + t - 1.0) / t, ty),
    ]
}

/// Camera centre in the object frame, `−Rᵀ t`.
fn camera_in_object(pose: &Pose) -> [f64; 3] {
    let rt = transpose3(&pose.r);
    let c = matvec3(&rt, &pose.t);
    [-c[0], -c[1], -c[2]]
}

/// Projects every Gaussian.
pub fn project(g: &Gaussians64, cam: &Camera, pose: &Pose) -> Vec<Projected> {
    let co = camera_in_object(pose);
    (0..g.len())
        .into_par_iter()
        .map(|i| project_one(g, i, cam, pose, &co).0)
        .collect()
}

/// Sorted (tile, depth) intersection lists: per tile the Gaussian ids, front to back.
pub fn bin(proj: &[Projected], cam: &Camera) -> Vec<Vec<u32>> {
    let ntiles = (cam.tiles_x() * cam.tiles_y()) as usize;
    let mut isect: Vec<(u32, u64, u32)> = Vec::new();
    for (i, p) in proj.iter().enumerate() {
        if !p.visible {
            continue;
        }
        for ty in p.rect[1]..p.rect[3] {
            for tx in p.rect[0]..p.rect[2] {
                isect.push((
                    ty * cam.tiles_x() + tx,
                    (p.depth as f32).to_bits() as u64,
                    i as u32,
                ));
            }
        }
    }
    isect.sort_unstable();
    let mut tiles = vec![Vec::new(); ntiles];
    for (t, _, i) in isect {
        tiles[t as usize].push(i);
    }
    tiles
}

fn tile_pixels(tile: usize, cam: &Camera) -> impl Iterator<Item = (u32, u32)> {
    let tx = tile as u32 % cam.tiles_x();
    let ty = tile as u32 / cam.tiles_x();
    let (x0, y0) = (tx * TILE, ty * TILE);
    let (x1, y1) = ((x0 + TILE).min(cam.width), (y0 + TILE).min(cam.height));
    (y0..y1).flat_map(move |y| (x0..x1).map(move |x| (x, y)))
}

#[inline]
fn splat_alpha(p: &Projected, px: f64, py: f64) -> Option<(f64, f64, f64, f64)> {
    let dx = px - p.xy[0];
    let dy = py - p.xy[1];
    let power = -0.5 * (p.conic[0] * dx * dx + p.conic[2] * dy * dy) - p.conic[1] * dx * dy;
    if power > 0.0 {
        return None;
    }
    let gauss = power.exp();
    let alpha = (p.opacity * gauss).min(ALPHA_MAX);
    if alpha < ALPHA_MIN {
        return None;
    }
    Some((alpha, gauss, dx, dy))
}

/// Renders in f64.
pub fn render64(g: &Gaussians64, cam: &Camera, pose: &Pose, background: [f64; 3]) -> Render64 {
    let proj = project(g, cam, pose);
    let tiles = bin(&proj, cam);
    let npx = cam.pixels();
    let mut out = Render64 {
        color: vec![0.0; npx * 3],
        alpha: vec![0.0; npx],
        depth: vec![0.0; npx],
        visible: proj.iter().filter(|p| p.visible).count(),
        intersections: tiles.iter().map(Vec::len).sum(),
    };
    let per_tile: Vec<Vec<(usize, [f64; 5])>> = tiles
        .par_iter()
        .enumerate()
        .map(|(t, list)| {
            tile_pixels(t, cam)
                .map(|(x, y)| {
                    let mut tr = 1.0;
                    let mut col = [0.0; 3];
                    let mut dep = 0.0;
                    for &gid in list {
                        let p = &proj[gid as usize];
                        let Some((alpha, ..)) = splat_alpha(p, x as f64 + 0.5, y as f64 + 0.5)
                        else {
                            continue;
                        };
                        let next = tr * (1.0 - alpha);
                        if next < T_MIN {
                            break;
                        }
                        let w = alpha * tr;
                        for c in 0..3 {
                            col[c] += w * p.color[c];
                        }
                        dep += w * p.depth;
                        tr = next;
                    }
                    let pix = (y * cam.width + x) as usize;
                    let v = [
                        col[0] + tr * background[0],
                        col[1] + tr * background[1],
                        col[2] + tr * background[2],
                        1.0 - tr,
                        dep,
                    ];
                    (pix, v)
                })
                .collect()
        })
        .collect();
    for (pix, v) in per_tile.into_iter().flatten() {
        out.color[pix * 3..pix * 3 + 3].copy_from_slice(&v[..3]);
        out.alpha[pix] = v[3];
        out.depth[pix] = v[4];
    }
    out
}

/// Gradient of one splat in screen space: xy (2), conic (3), colour (3), opacity, depth.
type SplatGrad = [f64; 10];

/// Backward pass in f64.
pub fn backward64(
    g: &Gaussians64,
    cam: &Camera,
    pose: &Pose,
    background: [f64; 3],
    dl: &PixelGrads64,
) -> Grads64 {
    let co = camera_in_object(pose);
    let projs: Vec<(Projected, ProjCache)> = (0..g.len())
        .into_par_iter()
        .map(|i| project_one(g, i, cam, pose, &co))
        .collect();
    let proj: Vec<Projected> = projs.iter().map(|p| p.0).collect();
    let tiles = bin(&proj, cam);
    // Rasterisation backward: per tile, each pixel walks its list back to front.
    let per_tile: Vec<Vec<(u32, SplatGrad)>> = tiles
        .par_iter()
        .enumerate()
        .map(|(t, list)| {
            let mut acc: Vec<SplatGrad> = vec![[0.0; 10]; list.len()];
            for (x, y) in tile_pixels(t, cam) {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                // Forward replay to find the last contributor and the final T.
                let mut tr = 1.0;
                let mut last = 0usize;
                for (n, &gid) in list.iter().enumerate() {
                    let p = &proj[gid as usize];
                    let Some((alpha, ..)) = splat_alpha(p, px, py) else {
                        continue;
                    };
                    let next = tr * (1.0 - alpha);
                    if next < T_MIN {
                        break;
                    }
                    tr = next;
                    last = n + 1;
                }
                let pix = (y * cam.width + x) as usize;
                let dc = [
                    dl.color[pix * 3],
                    dl.color[pix * 3 + 1],
                    dl.color[pix * 3 + 2],
                ];
                let (da, dd) = (dl.alpha[pix], dl.depth[pix]);
                // Behind-colour, behind-alpha and behind-depth seen through each splat.
                let mut bc = background;
                let mut ba = 0.0;
                let mut bd = 0.0;
                let mut t_after = tr;
                for n in (0..last).rev() {
                    let p = &proj[list[n] as usize];
                    let Some((alpha, gauss, dx, dy)) = splat_alpha(p, px, py) else {
                        continue;
                    };
                    let t_here = t_after / (1.0 - alpha);
                    let w = alpha * t_here;
                    let a = &mut acc[n];
                    for c in 0..3 {
                        a[5 + c] += w * dc[c];
                    }
                    a[9] += w * dd;
                    let mut dalpha = 0.0;
                    for c in 0..3 {
                        dalpha += (p.color[c] - bc[c]) * dc[c];
                    }
                    dalpha += (1.0 - ba) * da + (p.depth - bd) * dd;
                    dalpha *= t_here;
                    for c in 0..3 {
                        bc[c] = alpha * p.color[c] + (1.0 - alpha) * bc[c];
                    }
                    ba = alpha + (1.0 - alpha) * ba;
                    bd = alpha * p.depth + (1.0 - alpha) * bd;
                    t_after = t_here;
                    if p.opacity * gauss > ALPHA_MAX {
                        continue; // clamped: no gradient to opacity or shape
                    }
                    let dg = dalpha * p.opacity;
                    a[8] += dalpha * gauss;
                    // G = exp(-0.5 (a dx² + c dy²) - b dx dy), dx = px - μx
                    a[0] += dg * gauss * (p.conic[0] * dx + p.conic[1] * dy);
                    a[1] += dg * gauss * (p.conic[2] * dy + p.conic[1] * dx);
                    a[2] += dg * gauss * (-0.5 * dx * dx);
                    a[3] += dg * gauss * (-dx * dy);
                    a[4] += dg * gauss * (-0.5 * dy * dy);
                }
            }
            list.iter().copied().zip(acc).collect()
        })
        .collect();
    let n = g.len();
    let mut sg: Vec<SplatGrad> = vec![[0.0; 10]; n];
    for (gid, a) in per_tile.into_iter().flatten() {
        for (s, v) in sg[gid as usize].iter_mut().zip(a) {
            *s += v;
        }
    }
    // Projection backward, per Gaussian; pose contributions summed afterwards.
    let k = g.k();
    let per: Vec<(usize, GaussGrad)> = (0..n)
        .into_par_iter()
        .filter(|&i| projs[i].0.visible)
        .map(|i| {
            (
                i,
                project_backward(g, i, cam, pose, &projs[i].0, &projs[i].1, &sg[i]),
            )
        })
        .collect();
    let mut out = Grads64 {
        means: vec![[0.0; 3]; n],
        log_scales: vec![[0.0; 3]; n],
        quats: vec![[0.0; 4]; n],
        opacity_logits: vec![0.0; n],
        sh: vec![0.0; n * k * 3],
        pose: [0.0; 6],
        mean2d_norm: vec![0.0; n],
        radii: proj
            .iter()
            .map(|p| if p.visible { p.radius } else { 0.0 })
            .collect(),
    };
    for (i, gg) in per {
        out.means[i] = gg.mean;
        out.log_scales[i] = gg.log_scale;
        out.quats[i] = gg.quat;
        out.opacity_logits[i] = gg.opacity;
        out.sh[i * k * 3..(i + 1) * k * 3].copy_from_slice(&gg.sh[..k * 3]);
        for (p, v) in out.pose.iter_mut().zip(gg.pose) {
            *p += v;
        }
        out.mean2d_norm[i] = (sg[i][0] * sg[i][0] + sg[i][1] * sg[i][1]).sqrt();
    }
    out
}

struct GaussGrad {
    mean: [f64; 3],
    log_scale: [f64; 3],
    quat: [f64; 4],
    opacity: f64,
    sh: [f64; 48],
    pose: [f64; 6],
}

fn project_backward(
    g: &Gaussians64,
    i: usize,
    cam: &Camera,
    pose: &Pose,
    p: &Projected,
    c: &ProjCache,
    s: &SplatGrad,
) -> GaussGrad {
    let k = g.k();
    let mut out = GaussGrad {
        mean: [0.0; 3],
        log_scale: [0.0; 3],
        quat: [0.0; 4],
        opacity: s[8] * p.opacity * (1.0 - p.opacity),
        sh: [0.0; 48],
        pose: [0.0; 6],
    };
    // Colour: SH coefficients and the view direction.
    let dn = c.dir_norm;
    let du = if dn > 0.0 {
        c.dir.map(|v| v / dn)
    } else {
        [0.0, 0.0, 1.0]
    };
    let basis = sh_basis(du, g.sh_degree);
    let bgrad = sh_basis_grad(du, g.sh_degree);
    let dcol = [
        if c.color_raw[0] > 0.0 { s[5] } else { 0.0 },
        if c.color_raw[1] > 0.0 { s[6] } else { 0.0 },
        if c.color_raw[2] > 0.0 { s[7] } else { 0.0 },
    ];
    let mut d_du = [0.0; 3];
    for kk in 0..k {
        for ch in 0..3 {
            out.sh[kk * 3 + ch] = basis[kk] * dcol[ch];
            let coef = g.sh[(i * k + kk) * 3 + ch] * dcol[ch];
            for a in 0..3 {
                d_du[a] += coef * bgrad[kk][a];
            }
        }
    }
    let mut d_dir = [0.0; 3];
    if dn > 0.0 {
        let dot = d_du[0] * du[0] + d_du[1] * du[1] + d_du[2] * du[2];
        for a in 0..3 {
            d_dir[a] = (d_du[a] - du[a] * dot) / dn;
        }
    }
    // Conic → Σ₂ (symmetric-matrix gradients).
    let con = [[p.conic[0], p.conic[1]], [p.conic[1], p.conic[2]]];
    let gcon = [[s[2], 0.5 * s[3]], [0.5 * s[3], s[4]]];
    let mut tmp = [[0.0; 2]; 2];
    let mut g2 = [[0.0; 2]; 2];
    for a in 0..2 {
        for b in 0..2 {
            tmp[a][b] = con[a][0] * gcon[0][b] + con[a][1] * gcon[1][b];
        }
    }
    for a in 0..2 {
        for b in 0..2 {
            g2[a][b] = -(tmp[a][0] * con[0][b] + tmp[a][1] * con[1][b]);
        }
    }
    // Σ₂ = J Σc Jᵀ: dΣc = Jᵀ G₂ J, dJ = 2 G₂ J Σc.
    let j = &c.j;
    let mut gc = [[0.0; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            let mut v = 0.0;
            for u in 0..2 {
                for w in 0..2 {
                    v += j[u][a] * g2[u][w] * j[w][b];
                }
            }
            gc[a][b] = v;
        }
    }
    let mut dj = [[0.0; 3]; 2];
    for a in 0..2 {
        for b in 0..3 {
            let mut v = 0.0;
            for u in 0..2 {
                for w in 0..3 {
                    v += g2[a][u] * j[u][w] * c.cov_c[w][b];
                }
            }
            dj[a][b] = 2.0 * v;
        }
    }
    // Camera-space mean: through the 2D mean, the depth and J.
    let [x, y, z] = c.mc;
    let mut dmc = [0.0; 3];
    dmc[0] += s[0] * cam.fx / z;
    dmc[1] += s[1] * cam.fy / z;
    dmc[2] += -s[0] * cam.fx * x / (z * z) - s[1] * cam.fy * y / (z * z);
    dmc[2] += s[9];
    dmc[2] += -dj[0][0] * cam.fx / (z * z) - dj[1][1] * cam.fy / (z * z);
    if c.clamped[0] {
        dmc[2] += dj[0][2] * cam.fx * c.tx / (z * z * z);
    } else {
        dmc[0] += -dj[0][2] * cam.fx / (z * z);
        dmc[2] += dj[0][2] * 2.0 * cam.fx * c.tx / (z * z * z);
    }
    if c.clamped[1] {
        dmc[2] += dj[1][2] * cam.fy * c.ty / (z * z * z);
    } else {
        dmc[1] += -dj[1][2] * cam.fy / (z * z);
        dmc[2] += dj[1][2] * 2.0 * cam.fy * c.ty / (z * z * z);
    }
    // Object-frame mean: μc = R μ + t, plus the view direction d = μ − c_o.
    let r = &pose.r;
    for a in 0..3 {
        out.mean[a] = r[0][a] * dmc[0] + r[1][a] * dmc[1] + r[2][a] * dmc[2] + d_dir[a];
    }
    // Pose (left increment): ρ gets dμc and R·d_dir; φ gets μc × dμc and the covariance term.
    let rd = matvec3(r, &d_dir);
    for a in 0..3 {
        out.pose[a] = dmc[a] + rd[a];
    }
    let cr = [
        c.mc[1] * dmc[2] - c.mc[2] * dmc[1],
        c.mc[2] * dmc[0] - c.mc[0] * dmc[2],
        c.mc[0] * dmc[1] - c.mc[1] * dmc[0],
    ];
    let m = matmul3(&c.cov_c, &gc);
    out.pose[3] = cr[0] + 2.0 * (m[1][2] - m[2][1]);
    out.pose[4] = cr[1] + 2.0 * (m[2][0] - m[0][2]);
    out.pose[5] = cr[2] + 2.0 * (m[0][1] - m[1][0]);
    // Σc = R Σ Rᵀ → dΣ = Rᵀ Gc R; Σ = M Mᵀ, M = Rq S → dM = 2 dΣ M.
    let gs = matmul3(&matmul3(&transpose3(r), &gc), r);
    let rq = &c.rot;
    let mut mm = [[0.0; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            mm[a][b] = rq[a][b] * c.scale[b];
        }
    }
    let dm = {
        let t = matmul3(&gs, &mm);
        t.map(|row| row.map(|v| 2.0 * v))
    };
    for b in 0..3 {
        let ds: f64 = (0..3).map(|a| rq[a][b] * dm[a][b]).sum();
        out.log_scale[b] = ds * c.scale[b];
    }
    let mut dr = [[0.0; 3]; 3];
    for a in 0..3 {
        for b in 0..3 {
            dr[a][b] = dm[a][b] * c.scale[b];
        }
    }
    out.quat = quat_backward(&g.quats[i], &dr);
    out
}

/// Gradient w.r.t. an unnormalised `wxyz` quaternion from the gradient w.r.t. its rotation matrix.
pub fn quat_backward(q: &[f64; 4], gr: &[[f64; 3]; 3]) -> [f64; 4] {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let (w, x, y, z) = (q[0] / n, q[1] / n, q[2] / n, q[3] / n);
    let g = gr;
    let dw =
        2.0 * (-z * g[0][1] + y * g[0][2] + z * g[1][0] - x * g[1][2] - y * g[2][0] + x * g[2][1]);
    let dx = 2.0
        * (y * g[0][1] + z * g[0][2] + y * g[1][0] - 2.0 * x * g[1][1] - w * g[1][2]
            + z * g[2][0]
            + w * g[2][1]
            - 2.0 * x * g[2][2]);
    let dy = 2.0
        * (-2.0 * y * g[0][0] + x * g[0][1] + w * g[0][2] + x * g[1][0] + z * g[1][2]
            - w * g[2][0]
            + z * g[2][1]
            - 2.0 * y * g[2][2]);
    let dz = 2.0
        * (-2.0 * z * g[0][0] - w * g[0][1] + x * g[0][2] + w * g[1][0] - 2.0 * z * g[1][1]
            + y * g[1][2]
            + x * g[2][0]
            + y * g[2][1]);
    let gn = [dw, dx, dy, dz];
    let u = [w, x, y, z];
    let dot: f64 = gn.iter().zip(&u).map(|(a, b)| a * b).sum();
    [0, 1, 2, 3].map(|a| (gn[a] - u[a] * dot) / n)
}

/// f32 front end: renders with the f64 reference.
pub fn render(g: &Gaussians, cam: &Camera, pose: &Pose, background: [f32; 3]) -> RenderOutput {
    let r = render64(&g.into(), cam, pose, background.map(f64::from));
    let f = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect();
    RenderOutput {
        width: cam.width,
        height: cam.height,
        color: f(r.color),
        alpha: f(r.alpha),
        depth: f(r.depth),
        visible: r.visible,
        intersections: r.intersections,
    }
}

/// f32 front end of the backward pass.
pub fn backward(
    g: &Gaussians,
    cam: &Camera,
    pose: &Pose,
    background: [f32; 3],
    dl: &PixelGrads,
) -> GaussianGrads {
    let r = backward64(&g.into(), cam, pose, background.map(f64::from), &dl.into());
    let f = |v: Vec<f64>| v.into_iter().map(|x| x as f32).collect();
    GaussianGrads {
        means: r.means.iter().map(|a| a.map(|x| x as f32)).collect(),
        log_scales: r.log_scales.iter().map(|a| a.map(|x| x as f32)).collect(),
        quats: r.quats.iter().map(|a| a.map(|x| x as f32)).collect(),
        opacity_logits: f(r.opacity_logits),
        sh: f(r.sh),
        pose: r.pose,
        mean2d_norm: f(r.mean2d_norm),
        radii: f(r.radii),
    }
}
