//! Test fixtures shared by the crate's unit tests: a textured box of Gaussians, a camera, a
//! pose and the crop the model renders there.

use x0_kernels::splat::{Camera, Gaussians, Pose};

/// A 60 x 40 x 30 mm box of small Gaussians on its faces, with a colour that depends on
/// where on the surface a Gaussian is (no symmetry in the texture).
pub fn textured_box() -> Gaussians {
    let half = [30.0f32, 20.0, 15.0];
    let step = 2.5f32;
    let mut means = Vec::new();
    for axis in 0..3 {
        for sign in [-1.0f32, 1.0] {
            let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
            let nu = (2.0 * half[u] / step) as i32;
            let nv = (2.0 * half[v] / step) as i32;
            for i in 0..=nu {
                for j in 0..=nv {
                    let mut p = [0f32; 3];
                    p[axis] = sign * half[axis];
                    p[u] = -half[u] + i as f32 * step;
                    p[v] = -half[v] + j as f32 * step;
                    means.push(p);
                }
            }
        }
    }
    let n = means.len();
    let sh = means
        .iter()
        .flat_map(|p| {
            let c = [
                0.5 + 0.45 * (p[0] * 0.11 + p[1] * 0.05).sin(),
                0.5 + 0.45 * (p[1] * 0.13 - p[2] * 0.07).cos(),
                0.5 + 0.45 * (p[2] * 0.09 + p[0] * 0.03 + 1.0).sin(),
            ];
            c.map(|v| (v - 0.5) / 0.282_094_8)
        })
        .collect();
    Gaussians {
        means,
        log_scales: vec![[1.6f32.ln(); 3]; n],
        quats: vec![[1.0, 0.0, 0.0, 0.0]; n],
        opacity_logits: vec![3.0; n],
        sh,
        sh_degree: 0,
    }
}

/// Small round Gaussians (1.6 mm, nearly opaque) at `means` with RGB `colours` (0..1, degree-0
/// SH): the test models' common make-up.
pub fn dots(means: Vec<[f32; 3]>, colours: &[[f64; 3]]) -> Gaussians {
    let n = means.len();
    Gaussians {
        means,
        log_scales: vec![[1.6f32.ln(); 3]; n],
        quats: vec![[1.0, 0.0, 0.0, 0.0]; n],
        opacity_logits: vec![3.0; n],
        sh: colours
            .iter()
            .flat_map(|c| c.map(|v| ((v - 0.5) / 0.282_094_8) as f32))
            .collect(),
        sh_degree: 0,
    }
}

pub fn camera() -> Camera {
    Camera {
        fx: 300.0,
        fy: 300.0,
        cx: 64.0,
        cy: 64.0,
        width: 128,
        height: 128,
        near: 1.0,
        far: 1e6,
    }
}

/// A pose 400 mm in front of the camera, turned so that three faces show.
pub fn gt_pose() -> Pose {
    let r = nalgebra::Rotation3::from_euler_angles(0.5, -0.6, 0.3);
    Pose {
        r: std::array::from_fn(|i| std::array::from_fn(|j| r[(i, j)])),
        t: [5.0, -8.0, 400.0],
    }
}

/// The crop the model renders at `pose`: colour, mask and depth.
pub fn observe(g: &Gaussians, pose: &Pose) -> (Vec<f32>, Vec<bool>, Vec<f32>) {
    let out = x0_kernels::splat::cpu::render(g, &camera(), pose, [0.0; 3]);
    let (mask, depth) = out.silhouette_and_depth();
    (out.color, mask, depth)
}

/// A bank with no templates or patches, of `dim`-wide descriptors at stride 14 on
/// `template_size` templates (through `pca` where given): what tests of the stages around a
/// bank need of one.
pub fn bare_bank(
    template_size: u32,
    dim: usize,
    pca: Option<x0_onboard::pca::Pca>,
) -> x0_onboard::bank::FeatureBank {
    x0_onboard::bank::FeatureBank {
        obj_id: 1,
        extractor: "none".into(),
        dim,
        stride: 14,
        template_size,
        template_k: [0.0; 4],
        templates: Vec::new(),
        desc: Vec::new(),
        points: Vec::new(),
        template_of: Vec::new(),
        pixel: Vec::new(),
        gmm: x0_onboard::bank::Gmm {
            dim,
            weights: Vec::new(),
            means: Vec::new(),
            vars: Vec::new(),
        },
        nll_quantiles: [0.0; 3],
        pca,
    }
}
