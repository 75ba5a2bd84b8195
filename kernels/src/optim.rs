//! Adam and the 3DGS densification statistics: kernels and CPU references.

use cubecl::prelude::*;
use cubecl::server::Handle;
use serde::{Deserialize, Serialize};

use crate::gpu::{Gpu, GpuError, arg};
use crate::splat::gpu::{PROJ, grid, linear_id};

/// Adam hyper-parameters for one parameter group.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-15,
        }
    }
}

impl AdamConfig {
    /// Bias corrections for step `t` (1-based).
    fn corrections(&self, t: u32) -> (f32, f32) {
        (
            1.0 - self.beta1.powi(t as i32),
            1.0 - self.beta2.powi(t as i32),
        )
    }
}

#[cube(launch)]
#[allow(clippy::too_many_arguments)]
pub fn adam_step(
    param: &mut Array<f32>,
    grad: &Array<f32>,
    m: &mut Array<f32>,
    v: &mut Array<f32>,
    lr: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    bc1: f32,
    bc2: f32,
    n: u32,
) {
    let i = linear_id();
    if i < n as usize {
        let g = grad[i];
        let mi = beta1 * m[i] + (1.0 - beta1) * g;
        let vi = beta2 * v[i] + (1.0 - beta2) * g * g;
        m[i] = mi;
        v[i] = vi;
        let mhat = mi / bc1;
        let vhat = vi / bc2;
        param[i] -= lr * mhat / (vhat.sqrt() + eps);
    }
}

/// CPU reference of one Adam step (step `t` is 1-based).
pub fn adam_cpu(
    param: &mut [f32],
    grad: &[f32],
    m: &mut [f32],
    v: &mut [f32],
    cfg: &AdamConfig,
    t: u32,
) {
    let (bc1, bc2) = cfg.corrections(t);
    for i in 0..param.len() {
        let g = grad[i];
        m[i] = cfg.beta1 * m[i] + (1.0 - cfg.beta1) * g;
        v[i] = cfg.beta2 * v[i] + (1.0 - cfg.beta2) * g * g;
        let mhat = m[i] / bc1;
        let vhat = v[i] / bc2;
        param[i] -= cfg.lr * mhat / (vhat.sqrt() + cfg.eps);
    }
}

/// Adam moments of one device buffer.
pub struct DeviceAdam {
    pub n: usize,
    pub m: Handle,
    pub v: Handle,
    pub t: u32,
}

impl DeviceAdam {
    pub fn new<R: Runtime>(gpu: &Gpu<R>, n: usize) -> Self {
        DeviceAdam {
            n,
            m: gpu.full_f32(n, 0.0),
            v: gpu.full_f32(n, 0.0),
            t: 0,
        }
    }

    /// One step on `param` with `grad` (both `n` floats on the device).
    pub fn step<R: Runtime>(
        &mut self,
        gpu: &Gpu<R>,
        param: &Handle,
        grad: &Handle,
        cfg: &AdamConfig,
    ) {
        self.t += 1;
        let (bc1, bc2) = cfg.corrections(self.t);
        let n = self.n;
        gpu.launched();
        adam_step::launch::<R>(
            &gpu.client,
            grid(n, 256),
            CubeDim::new_1d(256),
            arg(param, n),
            arg(grad, n),
            arg(&self.m, n),
            arg(&self.v, n),
            cfg.lr,
            cfg.beta1,
            cfg.beta2,
            cfg.eps,
            bc1,
            bc2,
            n as u32,
        );
    }
}

/// Densification statistics over the views seen since the last refinement (3DGS adaptive
/// density control): Σ‖∂L/∂μ₂D‖, the number of views each Gaussian was visible in, and its
/// largest screen radius.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DensifyStats {
    pub grad_sum: Vec<f32>,
    pub views: Vec<f32>,
    pub max_radius: Vec<f32>,
}

impl DensifyStats {
    pub fn new(n: usize) -> Self {
        DensifyStats {
            grad_sum: vec![0.0; n],
            views: vec![0.0; n],
            max_radius: vec![0.0; n],
        }
    }

    /// CPU reference: adds one view's statistics.
    pub fn accumulate(&mut self, mean2d_norm: &[f32], radii: &[f32]) {
        for i in 0..self.grad_sum.len() {
            if radii[i] > 0.0 {
                self.grad_sum[i] += mean2d_norm[i];
                self.views[i] += 1.0;
                self.max_radius[i] = self.max_radius[i].max(radii[i]);
            }
        }
    }

    /// Mean gradient norm per Gaussian over the views it was visible in.
    pub fn mean_grad(&self) -> Vec<f32> {
        self.grad_sum
            .iter()
            .zip(&self.views)
            .map(|(g, v)| if *v > 0.0 { g / v } else { 0.0 })
            .collect()
    }
}

#[cube(launch)]
pub fn densify_accumulate(
    mean2d_norm: &Array<f32>,
    proj: &Array<f32>,
    grad_sum: &mut Array<f32>,
    views: &mut Array<f32>,
    max_radius: &mut Array<f32>,
    n: u32,
) {
    let i = linear_id();
    if i < n as usize {
        let r = proj[i * PROJ + 10];
        if r > 0.0 {
            grad_sum[i] += mean2d_norm[i];
            views[i] += 1.0;
            if r > max_radius[i] {
                max_radius[i] = r;
            }
        }
    }
}

/// The statistics on the device.
pub struct DeviceDensifyStats {
    pub n: usize,
    pub grad_sum: Handle,
    pub views: Handle,
    pub max_radius: Handle,
}

impl DeviceDensifyStats {
    pub fn new<R: Runtime>(gpu: &Gpu<R>, n: usize) -> Self {
        DeviceDensifyStats {
            n,
            grad_sum: gpu.full_f32(n, 0.0),
            views: gpu.full_f32(n, 0.0),
            max_radius: gpu.full_f32(n, 0.0),
        }
    }

    /// Adds one view: `mean2d_norm` from the backward pass, `proj` from the forward frame.
    pub fn accumulate<R: Runtime>(&self, gpu: &Gpu<R>, mean2d_norm: &Handle, proj: &Handle) {
        let n = self.n;
        gpu.launched();
        densify_accumulate::launch::<R>(
            &gpu.client,
            grid(n, 256),
            CubeDim::new_1d(256),
            arg(mean2d_norm, n),
            arg(proj, n * PROJ),
            arg(&self.grad_sum, n),
            arg(&self.views, n),
            arg(&self.max_radius, n),
            n as u32,
        );
    }

    pub fn read<R: Runtime>(&self, gpu: &Gpu<R>) -> Result<DensifyStats, GpuError> {
        Ok(DensifyStats {
            grad_sum: gpu.read_f32(&self.grad_sum, self.n)?,
            views: gpu.read_f32(&self.views, self.n)?,
            max_radius: gpu.read_f32(&self.max_radius, self.n)?,
        })
    }
}
