//! 3D Gaussian Splatting: the shared types, the CPU reference ([`cpu`]) and the CubeCL kernels
//! ([`gpu`]).
//!
//! Conventions (the same in both implementations):
//! - A Gaussian lives in the **object frame** (mm): mean, log-scale (3), rotation quaternion
//!   `wxyz` (not necessarily normalised), opacity logit, and SH coefficients of degree 0–3
//!   (`sh[(n * K + k) * 3 + c]`, `K = (degree + 1)²`; colour = SH + 0.5, clamped at 0).
//! - The pose is object-to-camera, `x_cam = R x_obj + t` (OpenCV camera axes, mm). Pose
//!   gradients are for a **left-multiplied** se(3) increment `T ← exp(ξ^) T` with
//!   `ξ = (ρ, φ)`: translation part first, then rotation part.
//! - Pixel `(px, py)` samples the image point `(px + 0.5, py + 0.5)`, the convention of the
//!   toolkit's renderer and of `x0 synth`, so fitted models line up.
//! - Splatting follows the 3DGS rasteriser: EWA with a 0.3 px² low-pass, 3σ radius, 16×16 tiles,
//!   front-to-back compositing with α = min(0.99, o·G), Gaussians with α < 1/255 skipped, and a
//!   pixel stops once its transmittance would fall below 1e-4.
//! - Outputs: colour (with the background behind the remaining transmittance), accumulated
//!   alpha `A = 1 − T`, and the alpha-weighted depth `D = Σ wᵢ zᵢ` (the expected depth of the
//!   covered part is `D / A`).

pub mod cpu;
pub mod gpu;
pub mod pipeline;

use serde::{Deserialize, Serialize};

/// Tile edge in pixels.
pub const TILE: u32 = 16;
/// Low-pass filter added to the 2D covariance's diagonal (px²).
pub const LOW_PASS: f64 = 0.3;
/// Upper clamp on a Gaussian's alpha.
pub const ALPHA_MAX: f64 = 0.99;
/// Gaussians whose alpha at a pixel is below this are skipped there.
pub const ALPHA_MIN: f64 = 1.0 / 255.0;
/// A pixel stops compositing once its transmittance would drop below this.
pub const T_MIN: f64 = 1e-4;

/// SH basis constants (real spherical harmonics, as in the 3DGS reference).
pub const SH_C0: f64 = 0.282_094_791_773_878_14;
pub const SH_C1: f64 = 0.488_602_511_902_919_9;
pub const SH_C2: [f64; 5] = [
    1.092_548_430_592_079_2,
    -1.092_548_430_592_079_2,
    0.315_391_565_252_520_05,
    -1.092_548_430_592_079_2,
    0.546_274_215_296_039_6,
];
pub const SH_C3: [f64; 7] = [
    -0.590_043_589_926_643_5,
    2.890_611_442_640_554,
    -0.457_045_799_464_465_8,
    0.373_176_332_590_115_4,
    -0.457_045_799_464_465_8,
    1.445_305_721_320_277,
    -0.590_043_589_926_643_5,
];

/// The logistic function.
pub fn sigmoid_f64(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Number of SH coefficients per channel for a degree.
pub fn sh_coeffs(degree: u32) -> usize {
    ((degree + 1) * (degree + 1)) as usize
}

/// A set of Gaussians (f32, the storage and GPU precision).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Gaussians {
    pub means: Vec<[f32; 3]>,
    pub log_scales: Vec<[f32; 3]>,
    /// `wxyz`, any norm > 0.
    pub quats: Vec<[f32; 4]>,
    pub opacity_logits: Vec<f32>,
    /// `sh[(n * K + k) * 3 + c]`.
    pub sh: Vec<f32>,
    pub sh_degree: u32,
}

impl Gaussians {
    pub fn len(&self) -> usize {
        self.means.len()
    }

    pub fn is_empty(&self) -> bool {
        self.means.is_empty()
    }

    /// SH coefficients per channel.
    pub fn k(&self) -> usize {
        sh_coeffs(self.sh_degree)
    }

    /// Checks that every array has the length the count and degree imply.
    pub fn check(&self) -> Result<(), String> {
        let n = self.len();
        if self.sh_degree > 3 {
            return Err(format!("sh_degree is {}, expected 0..=3", self.sh_degree));
        }
        let checks = [
            ("log_scales", self.log_scales.len(), n),
            ("quats", self.quats.len(), n),
            ("opacity_logits", self.opacity_logits.len(), n),
            ("sh", self.sh.len(), n * self.k() * 3),
        ];
        for (name, got, want) in checks {
            if got != want {
                return Err(format!(
                    "{name} has {got} entries, expected {want} for {n} Gaussians"
                ));
            }
        }
        Ok(())
    }
}

/// Pinhole intrinsics and the image size, with near and far planes (camera z, mm).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
    pub near: f64,
    pub far: f64,
}

impl Camera {
    pub fn tiles_x(&self) -> u32 {
        self.width.div_ceil(TILE)
    }
    pub fn tiles_y(&self) -> u32 {
        self.height.div_ceil(TILE)
    }
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
    /// Projection limits of x/z and y/z (gsplat's clamp: the image plus 30% of the half FOV).
    pub fn clamp_limits(&self) -> [f64; 4] {
        let tan_x = 0.5 * self.width as f64 / self.fx;
        let tan_y = 0.5 * self.height as f64 / self.fy;
        [
            -(self.cx / self.fx + 0.3 * tan_x),
            (self.width as f64 - self.cx) / self.fx + 0.3 * tan_x,
            -(self.cy / self.fy + 0.3 * tan_y),
            (self.height as f64 - self.cy) / self.fy + 0.3 * tan_y,
        ]
    }
}

/// Object-to-camera pose: `x_cam = r x_obj + t`, `r` row-major.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub r: [[f64; 3]; 3],
    pub t: [f64; 3],
}

impl Pose {
    pub fn identity() -> Self {
        Pose {
            r: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            t: [0.0; 3],
        }
    }

    /// `exp(ξ^) · self` with `ξ = (ρ, φ)`.
    pub fn left_perturb(&self, xi: [f64; 6]) -> Pose {
        let (e, v) = se3_exp(xi);
        let r = matmul3(&e, &self.r);
        let et = matvec3(&e, &self.t);
        Pose {
            r,
            t: [et[0] + v[0], et[1] + v[1], et[2] + v[2]],
        }
    }
}

/// se(3) exponential: rotation `E` and translation `V ρ`.
pub fn se3_exp(xi: [f64; 6]) -> ([[f64; 3]; 3], [f64; 3]) {
    let rho = [xi[0], xi[1], xi[2]];
    let phi = [xi[3], xi[4], xi[5]];
    let th = (phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2]).sqrt();
    let k = skew(&phi);
    let k2 = matmul3(&k, &k);
    let (a, b, c) = if th < 1e-8 {
        (1.0, 0.5, 1.0 / 6.0)
    } else {
        (
            th.sin() / th,
            (1.0 - th.cos()) / (th * th),
            (th - th.sin()) / (th * th * th),
        )
    };
    let mut e = [[0.0; 3]; 3];
    let mut v = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            let id = if i == j { 1.0 } else { 0.0 };
            e[i][j] = id + a * k[i][j] + b * k2[i][j];
            v[i][j] = id + b * k[i][j] + c * k2[i][j];
        }
    }
    (e, matvec3(&v, &rho))
}

pub(crate) fn skew(a: &[f64; 3]) -> [[f64; 3]; 3] {
    [[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]]
}

pub(crate) fn matmul3(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut o = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
        }
    }
    o
}

pub(crate) fn matvec3(a: &[[f64; 3]; 3], v: &[f64; 3]) -> [f64; 3] {
    [
        a[0][0] * v[0] + a[0][1] * v[1] + a[0][2] * v[2],
        a[1][0] * v[0] + a[1][1] * v[1] + a[1][2] * v[2],
        a[2][0] * v[0] + a[2][1] * v[1] + a[2][2] * v[2],
    ]
}

pub(crate) fn transpose3(a: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut o = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            o[i][j] = a[j][i];
        }
    }
    o
}

/// Rendered images, row-major.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RenderOutput {
    pub width: u32,
    pub height: u32,
    /// `[H*W*3]`.
    pub color: Vec<f32>,
    /// `[H*W]`, `1 − T`.
    pub alpha: Vec<f32>,
    /// `[H*W]`, `Σ wᵢ zᵢ`.
    pub depth: Vec<f32>,
    /// Number of Gaussians that passed projection and culling.
    pub visible: usize,
    /// Number of (tile, Gaussian) intersections.
    pub intersections: usize,
}

impl RenderOutput {
    /// The silhouette (alpha > 0.5) and, on it, the expected depth `D / α` (0 elsewhere).
    pub fn silhouette_and_depth(&self) -> (Vec<bool>, Vec<f32>) {
        let mask: Vec<bool> = self.alpha.iter().map(|&a| a > 0.5).collect();
        let depth = (0..mask.len())
            .map(|i| {
                if mask[i] {
                    self.depth[i] / self.alpha[i]
                } else {
                    0.0
                }
            })
            .collect();
        (mask, depth)
    }
}

/// Per-pixel loss gradients fed to the backward pass.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PixelGrads {
    /// `[H*W*3]`.
    pub color: Vec<f32>,
    /// `[H*W]`.
    pub alpha: Vec<f32>,
    /// `[H*W]`.
    pub depth: Vec<f32>,
}

impl PixelGrads {
    pub fn zeros(camera: &Camera) -> Self {
        let n = camera.pixels();
        PixelGrads {
            color: vec![0.0; n * 3],
            alpha: vec![0.0; n],
            depth: vec![0.0; n],
        }
    }
}

/// Gradients of the loss w.r.t. every Gaussian parameter and the pose, plus the per-view
/// densification statistics.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct GaussianGrads {
    pub means: Vec<[f32; 3]>,
    pub log_scales: Vec<[f32; 3]>,
    pub quats: Vec<[f32; 4]>,
    pub opacity_logits: Vec<f32>,
    pub sh: Vec<f32>,
    /// `(ρ, φ)` of the left se(3) increment of the object-to-camera pose.
    pub pose: [f64; 6],
    /// ‖∂L/∂μ₂D‖ per Gaussian (pixels), 0 where not visible.
    pub mean2d_norm: Vec<f32>,
    /// Screen radius per Gaussian (pixels), 0 where culled.
    pub radii: Vec<f32>,
}

/// A small seeded generator (SplitMix64) for test and benchmark scenes.
#[derive(Clone, Debug)]
pub struct SplitMix(pub u64);

impl SplitMix {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }
}

/// A camera of the given size with a 60° horizontal field of view, near 1 mm, far 10 m.
pub fn test_camera(width: u32, height: u32) -> Camera {
    let f = 0.5 * width as f64 / (30f64.to_radians()).tan();
    Camera {
        fx: f,
        fy: f * 1.02,
        cx: 0.5 * width as f64 - 0.3,
        cy: 0.5 * height as f64 + 0.4,
        width,
        height,
        near: 1.0,
        far: 10_000.0,
    }
}

/// A seeded random object of `n` Gaussians inside a 100 mm cube around the origin, seen by a
/// pose that puts it 400 mm in front of the camera, slightly rotated.
pub fn random_scene(seed: u64, n: usize, sh_degree: u32) -> (Gaussians, Pose) {
    let mut r = SplitMix(seed);
    let k = sh_coeffs(sh_degree);
    let mut g = Gaussians {
        sh_degree,
        ..Default::default()
    };
    for _ in 0..n {
        g.means.push(
            [
                r.range(-50.0, 50.0),
                r.range(-50.0, 50.0),
                r.range(-50.0, 50.0),
            ]
            .map(|v| v as f32),
        );
        g.log_scales
            .push([r.range(0.3, 2.0), r.range(0.3, 2.0), r.range(0.3, 2.0)].map(|v| v as f32));
        g.quats.push(
            [
                r.range(-1.0, 1.0),
                r.range(-1.0, 1.0),
                r.range(-1.0, 1.0),
                r.range(-1.0, 1.0),
            ]
            .map(|v| v as f32),
        );
        g.opacity_logits.push(r.range(-1.5, 2.5) as f32);
        for kk in 0..k {
            for _ in 0..3 {
                let s = if kk == 0 {
                    r.range(-1.0, 1.0)
                } else {
                    r.range(-0.3, 0.3)
                };
                g.sh.push(s as f32);
            }
        }
    }
    let pose = Pose {
        r: Pose::identity().r,
        t: [3.0, -2.0, 400.0],
    }
    .left_perturb([0.0, 0.0, 0.0, 0.2, -0.3, 0.1]);
    (g, pose)
}
