//! Host side of the GPU 3DGS pipeline: uploads, launches in order, and reads back.

use cubecl::prelude::*;
use cubecl::server::Handle;

use super::gpu::*;
use super::{Camera, GaussianGrads, Gaussians, PixelGrads, Pose, RenderOutput, TILE};
use crate::gpu::{AtomicPath, Gpu, GpuError, arg};

/// Gaussians resident on a device (SH split into one plane per colour channel, so that a
/// million degree-3 Gaussians stay under a 128 MiB binding limit). A clone shares the buffers.
#[derive(Clone)]
pub struct DeviceGaussians {
    pub n: usize,
    pub sh_degree: u32,
    pub means: Handle,
    pub log_scales: Handle,
    pub quats: Handle,
    pub opacity_logits: Handle,
    pub sh: [Handle; 3],
}

impl DeviceGaussians {
    pub fn k(&self) -> usize {
        super::sh_coeffs(self.sh_degree)
    }

    pub fn upload<R: Runtime>(gpu: &Gpu<R>, g: &Gaussians) -> Result<Self, GpuError> {
        g.check().map_err(GpuError::Execution)?;
        let n = g.len();
        let k = g.k();
        gpu.check_size("SH plane", n * k * 4)?;
        gpu.check_size("quaternions", n * 16)?;
        gpu.check_size("projected splats", n * PROJ * 4)?;
        gpu.check_size("splat gradients", n * SGRAD * 4)?;
        let flat3: Vec<f32> = g.means.iter().flatten().copied().collect();
        let sc: Vec<f32> = g.log_scales.iter().flatten().copied().collect();
        let q: Vec<f32> = g.quats.iter().flatten().copied().collect();
        let plane = |c: usize| -> Vec<f32> { (0..n * k).map(|j| g.sh[j * 3 + c]).collect() };
        Ok(DeviceGaussians {
            n,
            sh_degree: g.sh_degree,
            means: gpu.upload_f32(&flat3),
            log_scales: gpu.upload_f32(&sc),
            quats: gpu.upload_f32(&q),
            opacity_logits: gpu.upload_f32(&g.opacity_logits),
            sh: [
                gpu.upload_f32(&plane(0)),
                gpu.upload_f32(&plane(1)),
                gpu.upload_f32(&plane(2)),
            ],
        })
    }

    pub fn download<R: Runtime>(&self, gpu: &Gpu<R>) -> Result<Gaussians, GpuError> {
        let bufs = [
            &self.means,
            &self.log_scales,
            &self.quats,
            &self.opacity_logits,
        ];
        let (means, log_scales, quats, opacity_logits, sh) =
            read_params(gpu, bufs, &self.sh, self.n, self.k())?;
        Ok(Gaussians {
            means,
            log_scales,
            quats,
            opacity_logits,
            sh,
            sh_degree: self.sh_degree,
        })
    }
}

type Params = (
    Vec<[f32; 3]>,
    Vec<[f32; 3]>,
    Vec<[f32; 4]>,
    Vec<f32>,
    Vec<f32>,
);

/// Reads per-Gaussian buffers (means, log-scales, quaternions, opacities, SH planes) back into
/// the host layout (SH interleaved by channel).
fn read_params<R: Runtime>(
    gpu: &Gpu<R>,
    bufs: [&Handle; 4],
    sh: &[Handle; 3],
    n: usize,
    k: usize,
) -> Result<Params, GpuError> {
    let m = gpu.read_f32(bufs[0], n * 3)?;
    let s = gpu.read_f32(bufs[1], n * 3)?;
    let q = gpu.read_f32(bufs[2], n * 4)?;
    let planes = [
        gpu.read_f32(&sh[0], n * k)?,
        gpu.read_f32(&sh[1], n * k)?,
        gpu.read_f32(&sh[2], n * k)?,
    ];
    Ok((
        m.chunks(3).map(|c| [c[0], c[1], c[2]]).collect(),
        s.chunks(3).map(|c| [c[0], c[1], c[2]]).collect(),
        q.chunks(4).map(|c| [c[0], c[1], c[2], c[3]]).collect(),
        gpu.read_f32(bufs[3], n)?,
        (0..n * k * 3).map(|j| planes[j % 3][j / 3]).collect(),
    ))
}

/// The camera block the kernels read (see [`super::gpu`]).
pub fn camera_block(cam: &Camera, pose: &Pose, background: [f32; 3]) -> [f32; CAM] {
    let mut b = [0.0f32; CAM];
    b[CAM_FX] = cam.fx as f32;
    b[CAM_FY] = cam.fy as f32;
    b[CAM_CX] = cam.cx as f32;
    b[CAM_CY] = cam.cy as f32;
    b[CAM_WIDTH] = cam.width as f32;
    b[CAM_HEIGHT] = cam.height as f32;
    b[CAM_NEAR] = cam.near as f32;
    b[CAM_FAR] = cam.far as f32;
    for i in 0..3 {
        for j in 0..3 {
            b[CAM_R + i * 3 + j] = pose.r[i][j] as f32;
        }
        b[CAM_T + i] = pose.t[i] as f32;
    }
    // camera centre in the object frame: −Rᵀ t
    for j in 0..3 {
        b[CAM_CENTRE + j] = -(0..3).map(|i| pose.r[i][j] * pose.t[i]).sum::<f64>() as f32;
    }
    for (i, l) in cam.clamp_limits().iter().enumerate() {
        b[CAM_CLAMP + i] = *l as f32;
    }
    b[CAM_BACKGROUND..CAM_BACKGROUND + 3].copy_from_slice(&background);
    b
}

/// One rendered view (or a batch of views of one camera) kept on the device for its backward
/// pass (a batch of one only).
pub struct Frame {
    pub camera: Camera,
    /// Views in the batch: each buffer below holds all of them, view after view.
    pub views: usize,
    pub cam: Handle,
    pub proj: Handle,
    pub counts: Handle,
    pub ranges: Handle,
    pub gids: Handle,
    pub intersections: usize,
    pub color: Handle,
    pub alpha: Handle,
    pub depth: Handle,
    pub final_t: Handle,
    pub last: Handle,
}

fn block1d() -> CubeDim {
    CubeDim::new_1d(256)
}

/// Forward pass: projection, binning, sort, ranges and rasterisation.
pub fn forward<R: Runtime>(
    gpu: &Gpu<R>,
    g: &DeviceGaussians,
    camera: &Camera,
    pose: &Pose,
    background: [f32; 3],
) -> Result<Frame, GpuError> {
    forward_views(gpu, g, camera, std::slice::from_ref(pose), background)
}

/// The forward pass of several poses of one model through one camera, in one chain of
/// launches: every (pose, Gaussian) projected at once, one scan, one sort of every view's
/// keys (their tiles numbered across the batch), one rasterisation over every view's tiles.
/// Each view renders exactly as [`forward`] renders it alone.
pub fn forward_views<R: Runtime>(
    gpu: &Gpu<R>,
    g: &DeviceGaussians,
    camera: &Camera,
    poses: &[Pose],
    background: [f32; 3],
) -> Result<Frame, GpuError> {
    if poses.is_empty() {
        return Err(GpuError::Execution("a batch of no views".into()));
    }
    let c = &gpu.client;
    let views = poses.len();
    let per_pose = g.n;
    let n = per_pose * poses.len();
    let k = g.k();
    let (tx, ty) = (camera.tiles_x(), camera.tiles_y());
    let ntiles = (tx * ty) as usize;
    let npx = camera.pixels();
    gpu.check_size("colour images", views * npx * 12)?;
    gpu.check_size("projected splats", n * PROJ * 4)?;
    let blocks: Vec<f32> = poses
        .iter()
        .flat_map(|p| camera_block(camera, p, background))
        .collect();
    let cam = gpu.upload_f32(&blocks);
    let proj = c.empty(n.max(1) * PROJ * 4);
    let rect = c.empty(n.max(1) * 16);
    let counts = c.empty(n.max(1) * 4);
    gpu.launched();
    project_forward::launch::<R>(
        c,
        grid(n, 256),
        block1d(),
        arg(&g.means, per_pose * 3),
        arg(&g.log_scales, per_pose * 3),
        arg(&g.quats, per_pose * 4),
        arg(&g.opacity_logits, per_pose),
        arg(&g.sh[0], per_pose * k),
        arg(&g.sh[1], per_pose * k),
        arg(&g.sh[2], per_pose * k),
        arg(&cam, views * CAM),
        arg(&proj, n * PROJ),
        arg(&rect, n * 4),
        arg(&counts, n),
        n as u32,
        per_pose.max(1) as u32,
        k as u32,
        tx,
        ty,
    );
    // Inclusive scan of the tile counts (Hillis–Steele, ping-pong); the first step copies.
    let mut a = c.empty(n.max(1) * 4);
    let mut b = c.empty(n.max(1) * 4);
    gpu.launched();
    scan_step::launch::<R>(
        c,
        grid(n, 256),
        block1d(),
        arg(&counts, n),
        arg(&a, n),
        u32::MAX,
        n as u32,
    );
    let mut offset = 1usize;
    while offset < n {
        gpu.launched();
        scan_step::launch::<R>(
            c,
            grid(n, 256),
            block1d(),
            arg(&a, n),
            arg(&b, n),
            offset as u32,
            n as u32,
        );
        std::mem::swap(&mut a, &mut b);
        offset *= 2;
    }
    let offsets = a;
    let m = if n == 0 {
        0
    } else {
        let one = c.empty(4);
        gpu.launched();
        read_at::launch::<R>(
            c,
            CubeCount::Static(1, 1, 1),
            CubeDim::new_1d(1),
            arg(&offsets, n),
            arg(&one, 1),
            (n - 1) as u32,
        );
        gpu.read_u32(&one, 1)?[0] as usize
    };
    let p = m.next_power_of_two().max(1);
    gpu.check_size("intersection keys", p * 4)?;
    let key_tile = gpu.full_u32(p, u32::MAX);
    let key_depth = gpu.full_u32(p, u32::MAX);
    let key_gid = gpu.full_u32(p, u32::MAX);
    if m > 0 {
        gpu.launched();
        emit_intersections::launch::<R>(
            c,
            grid(n, 256),
            block1d(),
            arg(&proj, n * PROJ),
            arg(&rect, n * 4),
            arg(&offsets, n),
            arg(&key_tile, p),
            arg(&key_depth, p),
            arg(&key_gid, p),
            n as u32,
            per_pose.max(1) as u32,
            ntiles as u32,
            tx,
        );
        let mut kk = 2usize;
        while kk <= p {
            let mut j = kk / 2;
            while j > 0 {
                gpu.launched();
                bitonic_step::launch::<R>(
                    c,
                    grid(p, 256),
                    block1d(),
                    arg(&key_tile, p),
                    arg(&key_depth, p),
                    arg(&key_gid, p),
                    j as u32,
                    kk as u32,
                    p as u32,
                );
                j /= 2;
            }
            kk *= 2;
        }
    }
    let all_tiles = views * ntiles;
    let ranges = gpu.full_u32(all_tiles * 2, 0);
    if m > 0 {
        gpu.launched();
        tile_ranges::launch::<R>(
            c,
            grid(m, 256),
            block1d(),
            arg(&key_tile, p),
            arg(&ranges, all_tiles * 2),
            m as u32,
        );
    }
    let all_px = views * npx;
    let color = c.empty(all_px * 12);
    let alpha = c.empty(all_px * 4);
    let depth = c.empty(all_px * 4);
    let final_t = c.empty(all_px * 4);
    let last = c.empty(all_px * 4);
    gpu.launched();
    rasterize::launch::<R>(
        c,
        CubeCount::Static(tx, ty, views as u32),
        CubeDim::new_2d(TILE, TILE),
        arg(&ranges, all_tiles * 2),
        arg(&key_gid, p),
        arg(&proj, n * PROJ),
        arg(&cam, views * CAM),
        arg(&color, all_px * 3),
        arg(&alpha, all_px),
        arg(&depth, all_px),
        arg(&final_t, all_px),
        arg(&last, all_px),
        camera.width,
        camera.height,
        tx,
        ntiles as u32,
    );
    Ok(Frame {
        camera: *camera,
        views,
        cam,
        proj,
        counts,
        ranges,
        gids: key_gid,
        intersections: m,
        color,
        alpha,
        depth,
        final_t,
        last,
    })
}

/// Reads a frame's images (of a batch of one; the first view of a larger one).
pub fn read_frame<R: Runtime>(gpu: &Gpu<R>, n: usize, f: &Frame) -> Result<RenderOutput, GpuError> {
    let mut views = read_views(gpu, n, f)?;
    Ok(views.swap_remove(0))
}

/// Reads every view of a frame, with one read per buffer for the whole batch. A view's
/// `intersections` is its own count of (tile, splat) pairs.
pub fn read_views<R: Runtime>(
    gpu: &Gpu<R>,
    n: usize,
    f: &Frame,
) -> Result<Vec<RenderOutput>, GpuError> {
    let npx = f.camera.pixels();
    let counts = gpu.read_u32(&f.counts, n * f.views)?;
    let color = gpu.read_f32(&f.color, npx * 3 * f.views)?;
    let alpha = gpu.read_f32(&f.alpha, npx * f.views)?;
    let depth = gpu.read_f32(&f.depth, npx * f.views)?;
    Ok((0..f.views)
        .map(|v| {
            let mine = &counts[v * n..(v + 1) * n];
            RenderOutput {
                width: f.camera.width,
                height: f.camera.height,
                color: color[v * npx * 3..(v + 1) * npx * 3].to_vec(),
                alpha: alpha[v * npx..(v + 1) * npx].to_vec(),
                depth: depth[v * npx..(v + 1) * npx].to_vec(),
                visible: mine.iter().filter(|&&c| c > 0).count(),
                intersections: mine.iter().map(|&c| c as usize).sum(),
            }
        })
        .collect())
}

/// Gradients resident on the device.
pub struct DeviceGrads {
    pub means: Handle,
    pub log_scales: Handle,
    pub quats: Handle,
    pub opacity_logits: Handle,
    pub sh: [Handle; 3],
    pub pose: [f64; 6],
    pub mean2d_norm: Handle,
}

/// Backward pass from per-pixel loss gradients already on the device.
pub fn backward_device<R: Runtime>(
    gpu: &Gpu<R>,
    g: &DeviceGaussians,
    f: &Frame,
    dl_color: &Handle,
    dl_alpha: &Handle,
    dl_depth: &Handle,
) -> Result<DeviceGrads, GpuError> {
    let c = &gpu.client;
    let n = g.n;
    let k = g.k();
    let cam = &f.camera;
    let (tx, ty) = (cam.tiles_x(), cam.tiles_y());
    let ntiles = (tx * ty) as usize;
    let npx = cam.pixels();
    let p = f.intersections.next_power_of_two().max(1);
    let sgrad = gpu.full_f32(n * SGRAD, 0.0);
    macro_rules! launch_bwd {
        ($add:ty) => {
            rasterize_backward::launch::<$add, R>(
                c,
                CubeCount::Static(tx, ty, 1),
                CubeDim::new_2d(TILE, TILE),
                arg(&f.ranges, ntiles * 2),
                arg(&f.gids, p),
                arg(&f.proj, n * PROJ),
                arg(&f.cam, CAM),
                arg(&f.final_t, npx),
                arg(&f.last, npx),
                arg(dl_color, npx * 3),
                arg(dl_alpha, npx),
                arg(dl_depth, npx),
                arg(&sgrad, n * SGRAD),
                cam.width,
                cam.height,
                tx,
            )
        };
    }
    gpu.launched();
    match gpu.atomics {
        AtomicPath::Native => launch_bwd!(NativeAdd),
        AtomicPath::CompareAndSwap => launch_bwd!(CasAdd),
    }
    let out = DeviceGrads {
        means: c.empty(n.max(1) * 12),
        log_scales: c.empty(n.max(1) * 12),
        quats: c.empty(n.max(1) * 16),
        opacity_logits: c.empty(n.max(1) * 4),
        sh: [
            c.empty((n * k).max(1) * 4),
            c.empty((n * k).max(1) * 4),
            c.empty((n * k).max(1) * 4),
        ],
        pose: [0.0; 6],
        mean2d_norm: c.empty(n.max(1) * 4),
    };
    let pose_rows = c.empty(n.max(1) * 24);
    gpu.launched();
    project_backward::launch::<R>(
        c,
        grid(n, 256),
        block1d(),
        arg(&g.means, n * 3),
        arg(&g.log_scales, n * 3),
        arg(&g.quats, n * 4),
        arg(&g.opacity_logits, n),
        arg(&g.sh[0], n * k),
        arg(&g.sh[1], n * k),
        arg(&g.sh[2], n * k),
        arg(&f.cam, CAM),
        arg(&f.proj, n * PROJ),
        arg(&sgrad, n * SGRAD),
        arg(&out.means, n * 3),
        arg(&out.log_scales, n * 3),
        arg(&out.quats, n * 4),
        arg(&out.opacity_logits, n),
        arg(&out.sh[0], n * k),
        arg(&out.sh[1], n * k),
        arg(&out.sh[2], n * k),
        arg(&pose_rows, n * 6),
        arg(&out.mean2d_norm, n),
        n as u32,
        k as u32,
    );
    // Pose: tree reduction of the per-Gaussian rows, 256 rows per cube, until one is left.
    let mut rows = n.max(1);
    let mut cur = pose_rows;
    while rows > 1 {
        let cubes = rows.div_ceil(256);
        let next = c.empty(cubes * 24);
        gpu.launched();
        reduce_pose::launch::<R>(
            c,
            grid(rows, 256),
            block1d(),
            arg(&cur, rows * 6),
            arg(&next, cubes * 6),
            rows as u32,
        );
        cur = next;
        rows = cubes;
    }
    let pose = if n == 0 {
        [0.0; 6]
    } else {
        let v = gpu.read_f32(&cur, 6)?;
        [0, 1, 2, 3, 4, 5].map(|i| v[i] as f64)
    };
    Ok(DeviceGrads { pose, ..out })
}

/// Backward pass from host pixel gradients, read back to the host.
pub fn backward<R: Runtime>(
    gpu: &Gpu<R>,
    g: &DeviceGaussians,
    f: &Frame,
    dl: &PixelGrads,
) -> Result<GaussianGrads, GpuError> {
    let dc = gpu.upload_f32(&dl.color);
    let da = gpu.upload_f32(&dl.alpha);
    let dd = gpu.upload_f32(&dl.depth);
    let d = backward_device(gpu, g, f, &dc, &da, &dd)?;
    read_grads(gpu, g, f, &d)
}

/// Reads device gradients to the host.
pub fn read_grads<R: Runtime>(
    gpu: &Gpu<R>,
    g: &DeviceGaussians,
    f: &Frame,
    d: &DeviceGrads,
) -> Result<GaussianGrads, GpuError> {
    let n = g.n;
    let bufs = [&d.means, &d.log_scales, &d.quats, &d.opacity_logits];
    let (means, log_scales, quats, opacity_logits, sh) = read_params(gpu, bufs, &d.sh, n, g.k())?;
    let proj = gpu.read_f32(&f.proj, n * PROJ)?;
    Ok(GaussianGrads {
        means,
        log_scales,
        quats,
        opacity_logits,
        sh,
        pose: d.pose,
        mean2d_norm: gpu.read_f32(&d.mean2d_norm, n)?,
        radii: (0..n).map(|i| proj[i * PROJ + 10]).collect(),
    })
}
