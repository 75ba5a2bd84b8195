//! `x0 bench kernels`: the GPU backend against the CPU reference in the same run.

use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use x0_kernels::engine::Engine;
use x0_kernels::retrieval::{CpuBank, DeviceBank};
use x0_kernels::splat::pipeline::{DeviceGaussians, backward_device, forward};
use x0_kernels::splat::{PixelGrads, SplitMix, cpu, random_scene, test_camera};

use super::devices::DeviceArgs;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub select: DeviceArgs,
    /// Gaussian counts for the render benchmark.
    #[arg(long, value_delimiter = ',', default_value = "10000,100000")]
    pub gaussians: Vec<usize>,
    /// Square image size.
    #[arg(long, default_value_t = 256)]
    pub resolution: u32,
    /// Retrieval bank rows (0 skips retrieval).
    #[arg(long, default_value_t = 100_000)]
    pub bank: usize,
    #[arg(long, default_value_t = 384)]
    pub dim: usize,
    #[arg(long, default_value_t = 1024)]
    pub queries: usize,
    #[arg(long, default_value_t = 5)]
    pub k: usize,
    /// Timed repetitions per measurement (the median is reported; one warm-up run first).
    #[arg(long, default_value_t = 3)]
    pub reps: usize,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Timing {
    backend: String,
    ms: f64,
}

#[derive(Serialize)]
struct RenderRow {
    gaussians: usize,
    pixels: usize,
    intersections: usize,
    cpu_ms: f64,
    gpu_ms: Option<f64>,
    /// CPU time / GPU time.
    speedup: Option<f64>,
    gpu_gaussians_per_s: Option<f64>,
    gpu_pixels_per_s: Option<f64>,
    cpu_gaussians_per_s: f64,
    cpu_pixels_per_s: f64,
    /// Largest difference of the pose gradients of the two backends, relative to the largest
    /// CPU component (a check that the timed runs computed the same thing).
    pose_grad_rel_diff: Option<f64>,
}

#[derive(Serialize)]
struct RetrievalRow {
    bank: usize,
    dim: usize,
    queries: usize,
    k: usize,
    cpu_queries_per_s: f64,
    gpu_queries_per_s: Option<f64>,
    speedup: Option<f64>,
    /// Top-k indices identical between the two backends (where scores do not tie).
    agree: Option<bool>,
}

#[derive(Serialize)]
struct Report {
    engine: x0_kernels::engine::EngineInfo,
    cpu_threads: usize,
    render: Vec<RenderRow>,
    retrieval: Option<RetrievalRow>,
    timings: Vec<Timing>,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn time<F: FnMut() -> anyhow::Result<()>>(reps: usize, mut f: F) -> anyhow::Result<f64> {
    f()?; // warm-up: kernel compilation, page faults
    let mut v = Vec::new();
    for _ in 0..reps.max(1) {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(v))
}

pub fn run(a: Args) -> anyhow::Result<u8> {
    let engine = Engine::open(&a.select.options())?;
    let steps = a.gaussians.len() as u64 * 2 + if a.bank > 0 { 2 } else { 0 };
    let pb = ProgressBar::new(steps).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {msg}").expect("valid template"),
    );
    let cam = test_camera(a.resolution, a.resolution);
    let mut report = Report {
        engine: engine.info().clone(),
        cpu_threads: rayon::current_num_threads(),
        render: Vec::new(),
        retrieval: None,
        timings: Vec::new(),
    };
    for &n in &a.gaussians {
        let (g, pose) = random_scene(1000 + n as u64, n, 3);
        let mut dl = PixelGrads::zeros(&cam);
        let mut r = SplitMix(7);
        dl.color
            .iter_mut()
            .for_each(|v| *v = r.range(-1.0, 1.0) as f32);
        pb.set_message(format!("render {n} Gaussians: CPU reference"));
        let g64: cpu::Gaussians64 = (&g).into();
        let dl64: cpu::PixelGrads64 = (&dl).into();
        let mut isect = 0;
        let mut cpu_pose = [0.0; 6];
        let cpu_ms = time(a.reps, || {
            let out = cpu::render64(&g64, &cam, &pose, [0.0; 3]);
            isect = out.intersections;
            cpu_pose = cpu::backward64(&g64, &cam, &pose, [0.0; 3], &dl64).pose;
            Ok(())
        })?;
        pb.inc(1);
        pb.set_message(format!("render {n} Gaussians: {}", engine.info().backend));
        let gpu = gpu_render(&engine, &g, &cam, &pose, &dl, a.reps)?;
        let gpu_ms = gpu.map(|(ms, _)| ms);
        let scale = cpu_pose.iter().fold(0f64, |m, v| m.max(v.abs())).max(1e-12);
        let pose_grad_rel_diff = gpu.map(|(_, p)| {
            (0..6)
                .map(|i| (p[i] - cpu_pose[i]).abs())
                .fold(0.0, f64::max)
                / scale
        });
        pb.inc(1);
        let px = cam.pixels();
        report.render.push(RenderRow {
            gaussians: n,
            pixels: px,
            intersections: isect,
            cpu_ms,
            gpu_ms,
            speedup: gpu_ms.map(|g| cpu_ms / g),
            gpu_gaussians_per_s: gpu_ms.map(|g| n as f64 / (g / 1e3)),
            gpu_pixels_per_s: gpu_ms.map(|g| px as f64 / (g / 1e3)),
            cpu_gaussians_per_s: n as f64 / (cpu_ms / 1e3),
            cpu_pixels_per_s: px as f64 / (cpu_ms / 1e3),
            pose_grad_rel_diff,
        });
    }
    if a.bank > 0 {
        let mut r = SplitMix(11);
        let bank: Vec<f32> = (0..a.bank * a.dim)
            .map(|_| r.range(-1.0, 1.0) as f32)
            .collect();
        let queries: Vec<f32> = (0..a.queries * a.dim)
            .map(|_| r.range(-1.0, 1.0) as f32)
            .collect();
        pb.set_message("retrieval: CPU reference");
        let cb = CpuBank::new(&bank, a.dim)?;
        let mut want = None;
        let cpu_ms = time(a.reps, || {
            want = Some(cb.search(&queries, a.k)?);
            Ok(())
        })?;
        pb.inc(1);
        pb.set_message(format!("retrieval: {}", engine.info().backend));
        let gpu = gpu_retrieval(&engine, &bank, &queries, a.dim, a.k, a.reps)?;
        pb.inc(1);
        let agree = gpu.as_ref().map(|(_, got)| {
            let w = want.as_ref().expect("measured");
            (0..a.queries).all(|q| {
                (0..a.k).all(|j| {
                    let at = q * a.k + j;
                    got.indices[at] == w.indices[at] || (got.scores[at] - w.scores[at]).abs() < 1e-5
                })
            })
        });
        let qps = |ms: f64| a.queries as f64 / (ms / 1e3);
        report.retrieval = Some(RetrievalRow {
            bank: a.bank,
            dim: a.dim,
            queries: a.queries,
            k: a.k,
            cpu_queries_per_s: qps(cpu_ms),
            gpu_queries_per_s: gpu.as_ref().map(|(ms, _)| qps(*ms)),
            speedup: gpu.as_ref().map(|(ms, _)| cpu_ms / ms),
            agree,
        });
    }
    pb.finish_and_clear();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
        return Ok(0);
    }
    let e = &report.engine;
    println!(
        "GPU backend: {} {} ({}); CPU reference: {} threads",
        e.backend, e.device, e.runtime, report.cpu_threads
    );
    println!(
        "render forward+backward at {0}x{0}, SH degree 3 (median of {1}):",
        a.resolution, a.reps
    );
    println!(
        "  {:>9} {:>12} {:>10} {:>10} {:>8} {:>14} {:>14} {:>10}",
        "gaussians",
        "intersect",
        "cpu ms",
        "gpu ms",
        "speedup",
        "gpu gauss/s",
        "gpu px/s",
        "pose diff"
    );
    for r in &report.render {
        let f =
            |v: Option<f64>, p: usize| v.map(|x| format!("{x:.p$}")).unwrap_or_else(|| "-".into());
        println!(
            "  {:>9} {:>12} {:>10.1} {:>10} {:>8} {:>14} {:>14} {:>10}",
            r.gaussians,
            r.intersections,
            r.cpu_ms,
            f(r.gpu_ms, 1),
            f(r.speedup, 2),
            f(r.gpu_gaussians_per_s, 0),
            f(r.gpu_pixels_per_s, 0),
            r.pose_grad_rel_diff
                .map(|v| format!("{v:.1e}"))
                .unwrap_or_else(|| "-".into())
        );
    }
    if let Some(r) = &report.retrieval {
        println!(
            "retrieval top-{} of {} queries against {} x {}: CPU {:.0} q/s, GPU {} q/s, speedup {}, agree {}",
            r.k,
            r.queries,
            r.bank,
            r.dim,
            r.cpu_queries_per_s,
            r.gpu_queries_per_s
                .map(|v| format!("{v:.0}"))
                .unwrap_or_else(|| "-".into()),
            r.speedup
                .map(|v| format!("{v:.2}"))
                .unwrap_or_else(|| "-".into()),
            r.agree.map(|v| v.to_string()).unwrap_or_else(|| "-".into()),
        );
    }
    Ok(0)
}

macro_rules! on_gpu {
    ($engine:expr, $gpu:ident => $body:expr) => {
        match $engine {
            Engine::Cpu(..) => None,
            #[cfg(feature = "wgpu")]
            Engine::Wgpu($gpu, _) => Some($body),
            #[cfg(feature = "cuda")]
            Engine::Cuda($gpu, _) => Some($body),
            #[cfg(feature = "hip")]
            Engine::Hip($gpu, _) => Some($body),
        }
    };
}

fn gpu_render(
    engine: &Engine,
    g: &x0_kernels::splat::Gaussians,
    cam: &x0_kernels::splat::Camera,
    pose: &x0_kernels::splat::Pose,
    dl: &PixelGrads,
    reps: usize,
) -> anyhow::Result<Option<(f64, [f64; 6])>> {
    on_gpu!(engine, gpu => {
        let d = DeviceGaussians::upload(gpu, g)?;
        let dc = gpu.upload_f32(&dl.color);
        let da = gpu.upload_f32(&dl.alpha);
        let dd = gpu.upload_f32(&dl.depth);
        let mut pose_grad = [0.0; 6];
        let ms = time(reps, || {
            let f = forward(gpu, &d, cam, pose, [0.0; 3])?;
            // The pose gradient is read back, so the timing covers all device work.
            pose_grad = backward_device(gpu, &d, &f, &dc, &da, &dd)?.pose;
            Ok(())
        });
        ms.map(|m| (m, pose_grad))
    })
    .transpose()
}

fn gpu_retrieval(
    engine: &Engine,
    bank: &[f32],
    queries: &[f32],
    d: usize,
    k: usize,
    reps: usize,
) -> anyhow::Result<Option<(f64, x0_kernels::retrieval::TopK)>> {
    on_gpu!(engine, gpu => {
        let b = DeviceBank::upload(gpu, bank, d, 1 << 16)?;
        let mut got = None;
        let ms = time(reps, || {
            got = Some(b.search(gpu, queries, k)?);
            Ok(())
        });
        ms.map(|m| (m, got.expect("measured")))
    })
    .transpose()
}
