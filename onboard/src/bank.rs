//! The per-object feature bank that evaluation retrieves from: templates rendered from the
//! fitted 3DGS model over an icosphere of viewpoints (RGB, depth, mask), dense patch
//! descriptors from a [`FeatureExtractor`] with the object-frame 3D point (mm) under each patch
//! centre, and a diagonal Gaussian mixture of the descriptors whose negative log-likelihood is
//! the novelty score S (high: the crop looks like nothing the object showed in onboarding).
//!
//! The file (`bank.x0fb`) is little-endian: the magic `X0FBANK\n`, a version, a header (object,
//! extractor name, dimensions and counts), the sections in the order [`FeatureBank`] lists
//! them, and a SHA-256 of everything before it. [`FeatureBank::read`] refuses foreign,
//! truncated, corrupt and newer files with a message that says which.

use std::path::Path;

use nalgebra::Vector3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use x0_kernels::engine::Engine;
use x0_kernels::features::DenseDescriptors;
use x0_kernels::splat::{Camera, Gaussians, Pose};

use x0_core::geom::look_at;

pub const MAGIC: &[u8; 8] = b"X0FBANK\n";
/// Version 2 added the PCA section; version 1 banks (without it) are still read.
pub const VERSION: u32 = 2;

#[derive(Debug, thiserror::Error)]
pub enum BankError {
    #[error("{path}: {message}")]
    File { path: String, message: String },
    #[error("feature extraction: {0}")]
    Extract(String),
    #[error("rendering templates: {0}")]
    Render(String),
    #[error("{0}")]
    Empty(String),
    #[error(
        "object {obj_id}: its bank was made with `{bank}`, and this run describes crops with \
         `{ours}`; evaluate with the --features, --weights and --layer the bank was made with, \
         or rebuild the bank with these (`x0 bank`, or onboard the object again)"
    )]
    OtherExtractor {
        obj_id: u32,
        bank: String,
        ours: String,
    },
}

fn file_err(path: &Path, message: impl Into<String>) -> BankError {
    BankError::File {
        path: path.display().to_string(),
        message: message.into(),
    }
}

/// An RGB image (floats 0..1, interleaved) to describe.
pub struct Image<'a> {
    pub width: u32,
    pub height: u32,
    pub rgb: &'a [f32],
}

/// Dense patch descriptors of an image. Implementations: [`GradientColour`] (built in,
/// weight-free, runs on the engine's kernels) and [`crate::features::DinoV2`] (DINOv2 on
/// burn, from the user's weights: its patch size is the stride, its token width the
/// dimension). Banks record the name, and evaluation refuses to search a bank with another
/// extractor than its own ([`crate::features::Extractor::check`]).
pub trait FeatureExtractor: Send + Sync {
    /// Stable identifier written into banks, e.g. `gradient-colour-v1/s8`.
    fn name(&self) -> String;
    fn dim(&self) -> usize;
    /// Patch grid step in pixels of the input image.
    fn stride(&self) -> u32;
    /// Descriptors of the patches whose centre lies on `mask`; unit length where valid.
    fn describe(&self, image: &Image, mask: &[bool]) -> Result<DenseDescriptors, BankError>;
    /// [`FeatureExtractor::describe`] of several images (a bank's templates, a detection's
    /// in-plane crops), in order; an extractor that batches overrides it.
    fn describe_many(
        &self,
        images: &[Image],
        masks: &[&[bool]],
    ) -> Result<Vec<DenseDescriptors>, BankError> {
        describe_each(self, images, masks)
    }
}

/// Each image described on its own, in order (what an extractor that does not batch does).
pub fn describe_each<E: FeatureExtractor + ?Sized>(
    extractor: &E,
    images: &[Image],
    masks: &[&[bool]],
) -> Result<Vec<DenseDescriptors>, BankError> {
    images
        .iter()
        .zip(masks)
        .map(|(i, m)| extractor.describe(i, m))
        .collect()
}

/// The built-in descriptor ([`x0_kernels::features`]) on an [`Engine`].
pub struct GradientColour<'e> {
    pub engine: &'e Engine,
    pub stride: u32,
}

impl GradientColour<'_> {
    /// The name of its banks before the stride (`gradient-colour-v1/s4`).
    pub const NAME: &'static str = "gradient-colour-v1";
}

impl FeatureExtractor for GradientColour<'_> {
    fn name(&self) -> String {
        format!("{}/s{}", GradientColour::NAME, self.stride)
    }
    fn dim(&self) -> usize {
        x0_kernels::features::DIM
    }
    fn stride(&self) -> u32 {
        self.stride
    }
    fn describe(&self, image: &Image, mask: &[bool]) -> Result<DenseDescriptors, BankError> {
        self.engine
            .describe(image.rgb, mask, image.width, image.height, self.stride)
            .map_err(|e| BankError::Extract(e.to_string()))
    }
}

/// Unit directions of an icosphere: 12 vertices at level 0, 42 at level 1, 162 at level 2
/// (10·4^level + 2), covering both hemispheres evenly.
pub fn icosphere(level: u32) -> Vec<Vector3<f64>> {
    let p = (1.0 + 5f64.sqrt()) / 2.0;
    let mut v: Vec<Vector3<f64>> = [
        (-1.0, p, 0.0),
        (1.0, p, 0.0),
        (-1.0, -p, 0.0),
        (1.0, -p, 0.0),
        (0.0, -1.0, p),
        (0.0, 1.0, p),
        (0.0, -1.0, -p),
        (0.0, 1.0, -p),
        (p, 0.0, -1.0),
        (p, 0.0, 1.0),
        (-p, 0.0, -1.0),
        (-p, 0.0, 1.0),
    ]
    .iter()
    .map(|&(x, y, z)| Vector3::new(x, y, z).normalize())
    .collect();
    let mut faces: Vec<[usize; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..level {
        let mut mid = std::collections::HashMap::new();
        let mut next = Vec::with_capacity(faces.len() * 4);
        let mut midpoint = |a: usize, b: usize, v: &mut Vec<Vector3<f64>>| {
            *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                v.push(((v[a] + v[b]) / 2.0).normalize());
                v.len() - 1
            })
        };
        for [a, b, c] in faces {
            let ab = midpoint(a, b, &mut v);
            let bc = midpoint(b, c, &mut v);
            let ca = midpoint(c, a, &mut v);
            next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        faces = next;
    }
    v
}

/// A diagonal Gaussian mixture.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Gmm {
    pub dim: usize,
    pub weights: Vec<f32>,
    /// `k · dim`.
    pub means: Vec<f32>,
    /// `k · dim` variances.
    pub vars: Vec<f32>,
}

const VAR_FLOOR: f64 = 1e-4;

impl Gmm {
    pub fn k(&self) -> usize {
        self.weights.len()
    }

    /// Per-component log densities of `x` (including the log weight).
    fn log_joint(&self, x: &[f32]) -> Vec<f64> {
        let d = self.dim;
        (0..self.k())
            .map(|c| {
                let (m, v) = (
                    &self.means[c * d..(c + 1) * d],
                    &self.vars[c * d..(c + 1) * d],
                );
                let mut s = 0.0;
                for j in 0..d {
                    let (vj, dx) = (v[j] as f64, x[j] as f64 - m[j] as f64);
                    s += dx * dx / vj + vj.ln();
                }
                (self.weights[c] as f64).ln() - 0.5 * (s + d as f64 * std::f64::consts::TAU.ln())
            })
            .collect()
    }

    /// Negative log-likelihood of one descriptor.
    pub fn nll(&self, x: &[f32]) -> f64 {
        -log_sum_exp(&self.log_joint(x))
    }

    /// Mean NLL of a set of descriptors (rows of `dim`): the novelty score S.
    pub fn mean_nll(&self, rows: &[f32]) -> f64 {
        let n = rows.len() / self.dim;
        if n == 0 {
            return f64::NAN;
        }
        // The rows in parallel, the sum in row order: a parallel float sum's order (and its
        // last bits) would change from run to run.
        let nll: Vec<f64> = rows.par_chunks(self.dim).map(|r| self.nll(r)).collect();
        nll.iter().sum::<f64>() / n as f64
    }

    /// EM from a k-means++ start (seeded), `iters` iterations; variances floored at 1e-4.
    pub fn fit(rows: &[f32], dim: usize, k: usize, iters: usize, seed: u64) -> Gmm {
        let n = rows.len() / dim;
        assert!(n > 0 && dim > 0);
        let k = k.clamp(1, n);
        let row = |i: usize| &rows[i * dim..(i + 1) * dim];
        let d2 = |a: &[f32], b: &[f32]| -> f64 {
            a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum()
        };
        // k-means++ seeding.
        let mut rng = x0_core::rng::Rng::new(seed);
        let mut centres: Vec<usize> = vec![(rng.next_u64() % n as u64) as usize];
        let mut best: Vec<f64> = (0..n).map(|i| d2(row(i), row(centres[0]))).collect();
        while centres.len() < k {
            let total: f64 = best.iter().sum();
            let mut u = rng.f64() * total;
            let mut pick = n - 1;
            for (i, b) in best.iter().enumerate() {
                if u < *b {
                    pick = i;
                    break;
                }
                u -= b;
            }
            centres.push(pick);
            for i in 0..n {
                best[i] = best[i].min(d2(row(i), row(pick)));
            }
        }
        let mut mean_all = vec![0f64; dim];
        for i in 0..n {
            for j in 0..dim {
                mean_all[j] += row(i)[j] as f64 / n as f64;
            }
        }
        let mut var_all = vec![0f64; dim];
        for i in 0..n {
            for j in 0..dim {
                var_all[j] += (row(i)[j] as f64 - mean_all[j]).powi(2) / n as f64;
            }
        }
        let mut g = Gmm {
            dim,
            weights: vec![1.0 / k as f32; k],
            means: centres.iter().flat_map(|&c| row(c).to_vec()).collect(),
            vars: (0..k)
                .flat_map(|_| var_all.iter().map(|v| v.max(VAR_FLOOR) as f32))
                .collect(),
        };
        for _ in 0..iters {
            // E step: responsibilities, then the sufficient statistics in parallel chunks.
            let stats = (0..n)
                .into_par_iter()
                .fold(
                    || (vec![0f64; k], vec![0f64; k * dim], vec![0f64; k * dim]),
                    |mut acc, i| {
                        let lj = g.log_joint(row(i));
                        let lse = log_sum_exp(&lj);
                        for c in 0..k {
                            let r = (lj[c] - lse).exp();
                            acc.0[c] += r;
                            for j in 0..dim {
                                let x = row(i)[j] as f64;
                                acc.1[c * dim + j] += r * x;
                                acc.2[c * dim + j] += r * x * x;
                            }
                        }
                        acc
                    },
                )
                .reduce(
                    || (vec![0f64; k], vec![0f64; k * dim], vec![0f64; k * dim]),
                    |mut a, b| {
                        for c in 0..k {
                            a.0[c] += b.0[c];
                        }
                        for j in 0..k * dim {
                            a.1[j] += b.1[j];
                            a.2[j] += b.2[j];
                        }
                        a
                    },
                );
            // M step.
            for c in 0..k {
                let nk = stats.0[c].max(1e-9);
                g.weights[c] = (nk / n as f64) as f32;
                for j in 0..dim {
                    let m = stats.1[c * dim + j] / nk;
                    let v = stats.2[c * dim + j] / nk - m * m;
                    g.means[c * dim + j] = m as f32;
                    g.vars[c * dim + j] = v.max(VAR_FLOOR) as f32;
                }
            }
            let ws: f32 = g.weights.iter().sum();
            g.weights.iter_mut().for_each(|w| *w = (*w / ws).max(1e-12));
        }
        g
    }
}

fn log_sum_exp(v: &[f64]) -> f64 {
    let m = v.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    if !m.is_finite() {
        return m;
    }
    m + v.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
}

/// How a bank is built.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BankConfig {
    /// Icosphere level: 1 → 42 viewpoints, 2 → 162.
    pub icosphere_level: u32,
    /// Template edge, pixels.
    pub template_size: u32,
    /// Descriptor stride, pixels.
    pub stride: u32,
    pub gmm_components: usize,
    pub gmm_iterations: usize,
    /// At most this many descriptors fit the mixture (a seeded subsample).
    pub gmm_max_samples: usize,
    pub seed: u64,
    /// The descriptor the templates are described with.
    pub features: crate::features::FeatureSpec,
}

impl Default for BankConfig {
    fn default() -> Self {
        BankConfig {
            icosphere_level: 1,
            template_size: 128,
            // Stride 4 quadruples the patches of stride 8 (about 10k per object) and raised
            // coarse AR from 0.21 to 0.30 on a development set.
            stride: 4,
            gmm_components: 16,
            gmm_iterations: 25,
            gmm_max_samples: 20_000,
            seed: 0,
            features: Default::default(),
        }
    }
}

/// One rendered template.
#[derive(Clone, Debug, PartialEq)]
pub struct Template {
    /// Object-to-camera, row-major R then t (mm).
    pub pose: [f64; 12],
    /// 8-bit RGB.
    pub rgb: Vec<u8>,
    /// 0 / 1.
    pub mask: Vec<u8>,
    /// Expected depth, mm (0 off the mask).
    pub depth: Vec<f32>,
}

/// What `bank.x0fb` holds.
#[derive(Clone, Debug, PartialEq)]
pub struct FeatureBank {
    pub obj_id: u32,
    pub extractor: String,
    pub dim: usize,
    pub stride: u32,
    pub template_size: u32,
    /// fx, fy, cx, cy of every template.
    pub template_k: [f64; 4],
    pub templates: Vec<Template>,
    /// `patches · dim`, unit rows.
    pub desc: Vec<f32>,
    /// `patches · 3`: object-frame point under the patch centre, mm.
    pub points: Vec<f32>,
    /// Template of each patch.
    pub template_of: Vec<u32>,
    /// Patch centre in its template, pixels (continuous).
    pub pixel: Vec<[f32; 2]>,
    pub gmm: Gmm,
    /// The bank's own descriptors' NLL at the 50th, 90th and 99th percentile (a scale for the
    /// novelty threshold τ_s).
    pub nll_quantiles: [f32; 3],
    /// The projection `desc` was reduced with (fitted on these templates), which crops
    /// described against this bank go through too; `None`: the extractor's full width.
    pub pca: Option<crate::pca::Pca>,
}

fn pose_of(p: &Pose) -> [f64; 12] {
    let mut a = [0.0; 12];
    for i in 0..3 {
        for j in 0..3 {
            a[i * 3 + j] = p.r[i][j];
        }
        a[9 + i] = p.t[i];
    }
    a
}

/// A template rendered, before it is described.
struct TemplateView {
    /// Camera from model (the look-at pose) and the kernels' form of it.
    p: x0_core::geom::Pose,
    pose: Pose,
    color: Vec<f32>,
    mask: Vec<bool>,
    depth: Vec<f32>,
}

/// Renders the templates from `g` and describes them.
pub fn build(
    engine: &Engine,
    g: &Gaussians,
    obj_id: u32,
    cfg: &BankConfig,
    extractor: &dyn FeatureExtractor,
) -> Result<FeatureBank, BankError> {
    if g.is_empty() {
        return Err(BankError::Empty(format!(
            "object {obj_id}: the model has no Gaussians"
        )));
    }
    // Centre and radius of the model (means; 3σ of the largest scale added).
    let n = g.len() as f64;
    let c = g.means.iter().fold(Vector3::zeros(), |a: Vector3<f64>, m| {
        a + Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64) / n
    });
    let radius = g
        .means
        .iter()
        .zip(&g.log_scales)
        .map(|(m, s)| {
            (Vector3::new(m[0] as f64, m[1] as f64, m[2] as f64) - c).norm()
                + 3.0 * s.iter().fold(f32::MIN, |a, b| a.max(*b)).exp().min(1e3) as f64
        })
        .fold(0.0, f64::max)
        .max(1e-3);
    let size = cfg.template_size.max(16);
    // The model's bounding sphere fills 80% of the template at 4 radii.
    let dist = 4.0 * radius;
    let f = 0.4 * size as f64 * (dist * dist - radius * radius).sqrt() / radius;
    let cam = Camera {
        fx: f,
        fy: f,
        cx: size as f64 / 2.0,
        cy: size as f64 / 2.0,
        width: size,
        height: size,
        near: 1e-3 * dist,
        far: 1e3 * dist,
    };
    let pca_k = cfg.features.pca;
    let dim = pca_k.unwrap_or(extractor.dim());
    let mut bank = FeatureBank {
        obj_id,
        extractor: extractor.name(),
        dim,
        stride: extractor.stride(),
        template_size: size,
        template_k: [cam.fx, cam.fy, cam.cx, cam.cy],
        templates: Vec::new(),
        desc: Vec::new(),
        points: Vec::new(),
        template_of: Vec::new(),
        pixel: Vec::new(),
        gmm: Gmm {
            dim,
            weights: vec![],
            means: vec![],
            vars: vec![],
        },
        nll_quantiles: [0.0; 3],
        pca: None,
    };
    let model = engine
        .load(std::borrow::Cow::Borrowed(g))
        .map_err(|e| BankError::Render(e.to_string()))?;
    // Every template rendered first, then described together (a batching extractor sends
    // them through its network a batch at a time).
    let mut views = Vec::new();
    for dir in icosphere(cfg.icosphere_level) {
        let eye = c + dir * dist;
        let up = if dir.z.abs() > 0.95 {
            Vector3::new(0.0, 1.0, 0.0)
        } else {
            Vector3::new(0.0, 0.0, 1.0)
        };
        let p = look_at(eye, c, up);
        let pose = super::hull::to_kernel_pose(&p);
        let out = engine
            .render(&model, &cam, &pose, [0.0; 3])
            .map_err(|e| BankError::Render(e.to_string()))?;
        let (mask, depth) = out.silhouette_and_depth();
        views.push(TemplateView {
            p,
            pose,
            color: out.color,
            mask,
            depth,
        });
    }
    let images: Vec<Image> = views
        .iter()
        .map(|v| Image {
            width: size,
            height: size,
            rgb: &v.color,
        })
        .collect();
    let masks: Vec<&[bool]> = views.iter().map(|v| v.mask.as_slice()).collect();
    let mut described = extractor.describe_many(&images, &masks)?;
    drop(images);
    if let Some(k) = pca_k {
        let pca = fit_pca(&described, extractor.dim(), k, cfg)?;
        described = described.iter().map(|d| pca.project(d)).collect();
        bank.pca = Some(pca);
    }
    for (view, d) in views.into_iter().zip(described) {
        let TemplateView {
            p,
            pose,
            color,
            mask,
            depth,
        } = view;
        let t_idx = bank.templates.len() as u32;
        for (i, valid) in d.valid.iter().enumerate() {
            if !valid {
                continue;
            }
            let (u, v) = d.centre(i);
            let px = (v.floor() as u32 * size + u.floor() as u32) as usize;
            let z = depth[px] as f64;
            if !(z > 0.0 && z.is_finite()) {
                continue;
            }
            let pc = Vector3::new((u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z);
            let po = p.r.transpose() * (pc - p.t);
            bank.desc.extend_from_slice(&d.desc[i * dim..(i + 1) * dim]);
            bank.points.extend([po.x as f32, po.y as f32, po.z as f32]);
            bank.template_of.push(t_idx);
            bank.pixel.push([u as f32, v as f32]);
        }
        bank.templates.push(Template {
            pose: pose_of(&pose),
            rgb: color
                .iter()
                .map(|&x| (x.clamp(0.0, 1.0) * 255.0).round() as u8)
                .collect(),
            mask: mask.iter().map(|&m| m as u8).collect(),
            depth,
        });
    }
    let np = bank.template_of.len();
    if np < cfg.gmm_components.max(1) {
        return Err(BankError::Empty(format!(
            "object {obj_id}: only {np} patches on {} templates; the model renders too small or transparent",
            bank.templates.len()
        )));
    }
    // The density model, on a seeded subsample.
    let mut idx: Vec<usize> = (0..np).collect();
    let mut rng = x0_core::rng::Rng::new(cfg.seed ^ 0xba4c);
    rng.shuffle(&mut idx);
    idx.truncate(cfg.gmm_max_samples.max(1));
    let sample: Vec<f32> = idx
        .iter()
        .flat_map(|&i| bank.desc[i * dim..(i + 1) * dim].iter().copied())
        .collect();
    bank.gmm = Gmm::fit(
        &sample,
        dim,
        cfg.gmm_components,
        cfg.gmm_iterations,
        cfg.seed,
    );
    let mut nll: Vec<f64> = sample.par_chunks(dim).map(|r| bank.gmm.nll(r)).collect();
    nll.sort_by(|a, b| a.total_cmp(b));
    let q = |p: f64| nll[((nll.len() - 1) as f64 * p).round() as usize] as f32;
    bank.nll_quantiles = [q(0.5), q(0.9), q(0.99)];
    Ok(bank)
}

/// The PCA of the templates' valid descriptors (at most `gmm_max_samples` of them, a seeded
/// subsample).
fn fit_pca(
    described: &[DenseDescriptors],
    dim: usize,
    k: usize,
    cfg: &BankConfig,
) -> Result<crate::pca::Pca, BankError> {
    let mut rows: Vec<&[f32]> = described
        .iter()
        .flat_map(|d| {
            d.desc
                .chunks_exact(dim)
                .zip(&d.valid)
                .filter_map(|(r, v)| v.then_some(r))
        })
        .collect();
    let mut rng = x0_core::rng::Rng::new(cfg.seed ^ 0x9ca);
    rng.shuffle(&mut rows);
    rows.truncate(cfg.gmm_max_samples.max(2));
    crate::pca::Pca::fit(&rows.concat(), dim, k)
}

struct Writer(Vec<u8>);

impl Writer {
    fn u32(&mut self, v: u32) {
        self.0.extend(v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend(v.to_le_bytes());
    }
    fn f32s(&mut self, v: &[f32]) {
        for x in v {
            self.0.extend(x.to_le_bytes());
        }
    }
    fn f64s(&mut self, v: &[f64]) {
        for x in v {
            self.0.extend(x.to_le_bytes());
        }
    }
}

struct Reader<'a> {
    buf: &'a [u8],
    at: usize,
    path: &'a Path,
}

impl Reader<'_> {
    fn take(&mut self, n: usize, what: &str) -> Result<&[u8], BankError> {
        if self.buf.len() - self.at < n {
            return Err(file_err(
                self.path,
                format!(
                    "truncated: {what} needs {n} bytes at offset {}, the file has {} in all (copy it again, or rebuild it with `x0 onboard`)",
                    self.at,
                    self.buf.len() + 32
                ),
            ));
        }
        let s = &self.buf[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    fn u32(&mut self, what: &str) -> Result<u32, BankError> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().unwrap()))
    }
    fn u64(&mut self, what: &str) -> Result<u64, BankError> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().unwrap()))
    }
    fn f32s(&mut self, n: usize, what: &str) -> Result<Vec<f32>, BankError> {
        let b = self.take(n.saturating_mul(4), what)?;
        Ok(b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }
    fn f64s(&mut self, n: usize, what: &str) -> Result<Vec<f64>, BankError> {
        let b = self.take(n.saturating_mul(8), what)?;
        Ok(b.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()))
            .collect())
    }

    /// The PCA section (version 2): its width must be the bank's descriptor width.
    fn pca(&mut self, dim: usize) -> Result<Option<crate::pca::Pca>, BankError> {
        let k = self.u32("the PCA width")? as usize;
        if k == 0 {
            return Ok(None);
        }
        let from = self.u32("the PCA input width")? as usize;
        if k != dim || from < k {
            return Err(file_err(
                self.path,
                format!(
                    "the PCA maps {from} values to {k}, but the descriptors are {dim} wide (corrupt file)"
                ),
            ));
        }
        let mean = self.f32s(from, "the PCA mean")?;
        let basis = self.f32s(k.saturating_mul(from), "the PCA directions")?;
        Ok(Some(crate::pca::Pca {
            dim: from,
            mean,
            basis,
        }))
    }
}

impl FeatureBank {
    pub fn len(&self) -> usize {
        self.template_of.len()
    }

    pub fn is_empty(&self) -> bool {
        self.template_of.is_empty()
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        let mut w = Writer(Vec::new());
        w.0.extend(MAGIC);
        w.u32(VERSION);
        w.u32(self.obj_id);
        w.u32(self.extractor.len() as u32);
        w.0.extend(self.extractor.as_bytes());
        w.u32(self.dim as u32);
        w.u32(self.stride);
        w.u32(self.template_size);
        w.u32(self.templates.len() as u32);
        w.u64(self.len() as u64);
        w.u32(self.gmm.k() as u32);
        w.f64s(&self.template_k);
        for t in &self.templates {
            w.f64s(&t.pose);
            w.0.extend(&t.rgb);
            w.0.extend(&t.mask);
            w.f32s(&t.depth);
        }
        w.f32s(&self.desc);
        w.f32s(&self.points);
        for t in &self.template_of {
            w.u32(*t);
        }
        for p in &self.pixel {
            w.f32s(p);
        }
        w.f32s(&self.gmm.weights);
        w.f32s(&self.gmm.means);
        w.f32s(&self.gmm.vars);
        w.f32s(&self.nll_quantiles);
        match &self.pca {
            Some(p) => {
                w.u32(p.k() as u32);
                w.u32(p.dim as u32);
                w.f32s(&p.mean);
                w.f32s(&p.basis);
            }
            None => w.u32(0),
        }
        let sum = Sha256::digest(&w.0);
        w.0.extend(sum);
        w.0
    }

    /// Writes the bank atomically.
    pub fn write(&self, path: &Path) -> Result<(), BankError> {
        x0_core::fsutil::atomic_write(path, &self.to_bytes())
            .map_err(|e| file_err(path, e.to_string()))
    }

    pub fn read(path: &Path) -> Result<FeatureBank, BankError> {
        let bytes = std::fs::read(path).map_err(|e| file_err(path, e.to_string()))?;
        Self::from_bytes(&bytes, path)
    }

    /// Parses a bank; `path` is for messages.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<FeatureBank, BankError> {
        if bytes.len() < 8 || &bytes[..8] != MAGIC {
            return Err(file_err(
                path,
                "not an x0 feature bank (expected the magic bytes \"X0FBANK\\n\" at the start; banks are the bank.x0fb files `x0 onboard` writes)",
            ));
        }
        if bytes.len() < 8 + 4 + 32 {
            return Err(file_err(
                path,
                format!(
                    "truncated: {} bytes, too short for the header and checksum",
                    bytes.len()
                ),
            ));
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().unwrap());
        if !(1..=VERSION).contains(&version) {
            return Err(file_err(
                path,
                format!(
                    "format version {version}; this x0 reads versions 1 to {VERSION} (rebuild the bank with this x0's `x0 onboard`)"
                ),
            ));
        }
        let (body, sum) = bytes.split_at(bytes.len() - 32);
        let mut r = Reader {
            buf: body,
            at: 12,
            path,
        };
        let obj_id = r.u32("the object id")?;
        let name_len = r.u32("the extractor name length")? as usize;
        let extractor = String::from_utf8(r.take(name_len, "the extractor name")?.to_vec())
            .map_err(|_| file_err(path, "the extractor name is not UTF-8 (corrupt file)"))?;
        let dim = r.u32("the descriptor dimension")? as usize;
        let stride = r.u32("the stride")?;
        let size = r.u32("the template size")?;
        let nt = r.u32("the template count")? as usize;
        let np = r.u64("the patch count")? as usize;
        let k = r.u32("the mixture size")? as usize;
        let kk = r.f64s(4, "the template intrinsics")?;
        let npx = (size as usize) * (size as usize);
        let mut templates = Vec::with_capacity(nt.min(1 << 16));
        for i in 0..nt {
            let pose: [f64; 12] = r
                .f64s(12, &format!("template {i}'s pose"))?
                .try_into()
                .unwrap();
            let rgb = r.take(npx * 3, &format!("template {i}'s RGB"))?.to_vec();
            let mask = r.take(npx, &format!("template {i}'s mask"))?.to_vec();
            let depth = r.f32s(npx, &format!("template {i}'s depth"))?;
            templates.push(Template {
                pose,
                rgb,
                mask,
                depth,
            });
        }
        let desc = r.f32s(np.saturating_mul(dim), "the descriptors")?;
        let points = r.f32s(np.saturating_mul(3), "the 3D points")?;
        let template_of: Vec<u32> = r
            .take(np.saturating_mul(4), "the patch templates")?
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let pixel: Vec<[f32; 2]> = r
            .f32s(np.saturating_mul(2), "the patch pixels")?
            .chunks_exact(2)
            .map(|c| [c[0], c[1]])
            .collect();
        let weights = r.f32s(k, "the mixture weights")?;
        let means = r.f32s(k.saturating_mul(dim), "the mixture means")?;
        let vars = r.f32s(k.saturating_mul(dim), "the mixture variances")?;
        let q = r.f32s(3, "the NLL quantiles")?;
        let pca = if version >= 2 { r.pca(dim)? } else { None };
        if r.at != body.len() {
            return Err(file_err(
                path,
                format!(
                    "{} bytes after the last section; the header's counts do not match the file (corrupt?)",
                    body.len() - r.at
                ),
            ));
        }
        if Sha256::digest(body).as_slice() != sum {
            return Err(file_err(
                path,
                "checksum mismatch: the file is corrupt (rebuild it with `x0 onboard`)",
            ));
        }
        if template_of.iter().any(|&t| t as usize >= nt) {
            return Err(file_err(
                path,
                "a patch names a template that does not exist",
            ));
        }
        Ok(FeatureBank {
            obj_id,
            extractor,
            dim,
            stride,
            template_size: size,
            template_k: kk.try_into().unwrap(),
            templates,
            desc,
            points,
            template_of,
            pixel,
            gmm: Gmm {
                dim,
                weights,
                means,
                vars,
            },
            nll_quantiles: q.try_into().unwrap(),
            pca,
        })
    }
}

/// What `bank.json` records.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BankReport {
    pub extractor: String,
    pub templates: usize,
    pub patches: usize,
    pub dim: usize,
    pub gmm_components: usize,
    pub nll_quantiles: [f32; 3],
    pub bytes: usize,
    pub ms: f64,
}

/// A square crop of an image around a box, resampled (bilinear; the mask by nearest) to
/// `size`² so that the box's longer side fills `fill` of it, as the templates are rendered.
/// Returns the crop's RGB (0..1), its mask, and the crop's intrinsics transform
/// `(scale, x0, y0)`: template pixel `u` = (image pixel − x0) · scale.
pub fn crop_square(
    rgb: &[u8],
    mask: &[bool],
    width: u32,
    height: u32,
    bbox: [f64; 4],
    size: u32,
    fill: f64,
) -> (Vec<f32>, Vec<bool>, (f64, f64, f64)) {
    let c = CropFrame::around(bbox, size, fill, 0.0);
    let (out, m) = c.sample(rgb, mask, width, height);
    let (x0, y0) = (
        c.centre[0] - size as f64 / 2.0 / c.scale,
        c.centre[1] - size as f64 / 2.0 / c.scale,
    );
    (out, m, (c.scale, x0, y0))
}

/// A square crop frame: `size`² crop pixels over the image, centred on `centre`, `scale` crop
/// pixels per image pixel, turned by `angle` (radians, the crop's x axis against the image's).
#[derive(Clone, Copy, Debug)]
pub struct CropFrame {
    pub centre: [f64; 2],
    pub scale: f64,
    pub angle: f64,
    pub size: u32,
}

impl CropFrame {
    /// The frame whose box's longer side fills `fill` of the crop.
    pub fn around(bbox: [f64; 4], size: u32, fill: f64, angle: f64) -> CropFrame {
        let [bx, by, bw, bh] = bbox;
        let side = (bw.max(bh) / fill).max(1.0);
        CropFrame {
            centre: [bx + bw / 2.0, by + bh / 2.0],
            scale: size as f64 / side,
            angle,
            size,
        }
    }

    /// Image point (continuous) of a crop point (continuous; pixel centres at +0.5).
    pub fn to_image(&self, u: f64, v: f64) -> [f64; 2] {
        let h = self.size as f64 / 2.0;
        let (du, dv) = ((u - h) / self.scale, (v - h) / self.scale);
        let (c, s) = (self.angle.cos(), self.angle.sin());
        [
            self.centre[0] + c * du - s * dv,
            self.centre[1] + s * du + c * dv,
        ]
    }

    /// Resamples a depth map (mm, 0 = no reading; nearest, so that no depth is invented across
    /// an edge) into the crop.
    pub fn sample_depth(&self, depth: &[f32], width: u32, height: u32) -> Vec<f32> {
        let size = self.size;
        let mut out = vec![0f32; (size * size) as usize];
        let (w, h) = (width as i64, height as i64);
        for v in 0..size {
            for u in 0..size {
                let [xc, yc] = self.to_image(u as f64 + 0.5, v as f64 + 0.5);
                let (xi, yi) = (xc.floor() as i64, yc.floor() as i64);
                if xi >= 0 && yi >= 0 && xi < w && yi < h {
                    out[(v * size + u) as usize] = depth[(yi * w + xi) as usize];
                }
            }
        }
        out
    }

    /// Resamples the image (bilinear) and the mask (nearest) into the crop.
    pub fn sample(
        &self,
        rgb: &[u8],
        mask: &[bool],
        width: u32,
        height: u32,
    ) -> (Vec<f32>, Vec<bool>) {
        let size = self.size;
        let n = (size * size) as usize;
        let mut out = vec![0f32; n * 3];
        let mut m = vec![false; n];
        let (w, h) = (width as i64, height as i64);
        for v in 0..size {
            for u in 0..size {
                let [xc, yc] = self.to_image(u as f64 + 0.5, v as f64 + 0.5);
                // Array coordinates: pixel (i, j) is centred at (i + 0.5, j + 0.5).
                let (xs, ys) = (xc - 0.5, yc - 0.5);
                let o = (v * size + u) as usize;
                let (xi, yi) = ((xs + 0.5).floor() as i64, (ys + 0.5).floor() as i64);
                if xi >= 0 && yi >= 0 && xi < w && yi < h {
                    m[o] = mask[(yi * w + xi) as usize];
                }
                let (fx, fy) = (xs.floor(), ys.floor());
                let (ax, ay) = (xs - fx, ys - fy);
                for c in 0..3 {
                    let mut acc = 0.0;
                    for (dy, wy) in [(0i64, 1.0 - ay), (1, ay)] {
                        for (dx, wx) in [(0i64, 1.0 - ax), (1, ax)] {
                            let x = (fx as i64 + dx).clamp(0, w - 1);
                            let y = (fy as i64 + dy).clamp(0, h - 1);
                            acc += wx * wy * rgb[((y * w + x) * 3) as usize + c] as f64;
                        }
                    }
                    out[o * 3 + c] = (acc / 255.0) as f32;
                }
            }
        }
        (out, m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mean_nll_is_the_same_bits_on_every_run() {
        let dim = 8;
        let mut rng = x0_core::rng::Rng::new(7);
        let rows: Vec<f32> = (0..20_000 * dim).map(|_| rng.f64() as f32).collect();
        let gmm = Gmm::fit(&rows[..2_000 * dim], dim, 4, 5, 1);
        let sequential: f64 = rows.chunks(dim).map(|r| gmm.nll(r)).sum::<f64>() / 20_000.0;
        for _ in 0..8 {
            assert_eq!(gmm.mean_nll(&rows).to_bits(), sequential.to_bits());
        }
    }
}
