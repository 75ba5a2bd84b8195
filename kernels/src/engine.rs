//! The compute engine a worker uses: one GPU runtime on one pinned device, or the CPU reference.

// Built without any GPU runtime (e.g. `cargo test -p x0-jobs`) only the CPU path remains.
#![cfg_attr(
    not(any(feature = "wgpu", feature = "cuda", feature = "hip")),
    allow(unused)
)]

use std::borrow::Cow;
use std::sync::Arc;

use serde::Serialize;
use x0_core::counts::{Counters, DeviceCounts};

use crate::backend::{self, BackendReport};
use crate::device::{self, Backend, Selection};
use crate::gpu::{AtomicPath, Gpu, GpuError};
use crate::splat::{Camera, GaussianGrads, Gaussians, PixelGrads, Pose, RenderOutput, cpu};

/// The most views [`Engine::render_views`] renders in one chain of launches.
pub const MAX_VIEWS: usize = 32;

/// Which backend to use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum BackendChoice {
    /// CUDA, then HIP, then Vulkan, whichever is compiled in and has a device; else the CPU.
    Auto,
    /// As `Auto`, but no GPU is an error, never the CPU reference: what a job that asked a
    /// scheduler for a GPU wants (`x0 slurm submit` sets it).
    Gpu,
    Vulkan,
    Cuda,
    Hip,
    Cpu,
}

impl std::str::FromStr for BackendChoice {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s.to_ascii_lowercase().as_str() {
            "auto" => BackendChoice::Auto,
            "gpu" => BackendChoice::Gpu,
            "vulkan" | "wgpu" => BackendChoice::Vulkan,
            "cuda" => BackendChoice::Cuda,
            "hip" | "rocm" => BackendChoice::Hip,
            "cpu" => BackendChoice::Cpu,
            other => {
                return Err(format!(
                    "unknown backend {other:?}: expected auto, gpu, vulkan, cuda, hip or cpu"
                ));
            }
        })
    }
}

/// How to open the engine.
#[derive(Clone, Debug)]
pub struct EngineOptions {
    pub backend: BackendChoice,
    /// Explicit device: UUID, PCI bus id or ordinal.
    pub device: Option<String>,
    /// Accept a software (CPU-type) Vulkan device such as lavapipe.
    pub allow_software: bool,
}

impl Default for EngineOptions {
    fn default() -> Self {
        EngineOptions {
            backend: BackendChoice::Auto,
            device: None,
            allow_software: false,
        }
    }
}

/// What the engine runs on, for logs and artifacts.
#[derive(Clone, Debug, Serialize)]
pub struct EngineInfo {
    pub backend: &'static str,
    pub runtime: &'static str,
    pub device: String,
    pub uuid: Option<String>,
    pub pci_bus_id: Option<String>,
    pub atomics: Option<AtomicPath>,
    pub reason: String,
}

pub enum Engine {
    /// The CPU reference, with the count of its renders.
    Cpu(EngineInfo, Arc<Counters>),
    #[cfg(feature = "wgpu")]
    Wgpu(Gpu<cubecl::wgpu::WgpuRuntime>, EngineInfo),
    #[cfg(feature = "cuda")]
    Cuda(Gpu<cubecl::cuda::CudaRuntime>, EngineInfo),
    #[cfg(feature = "hip")]
    Hip(Gpu<cubecl::hip::HipRuntime>, EngineInfo),
}

/// Runs `$body` with `$g` bound to the GPU context of whichever runtime the engine holds, or
/// `$cpu` on the CPU reference.
macro_rules! with_engine {
    ($engine:expr, $g:ident => $body:expr, cpu => $cpu:expr) => {
        match $engine {
            Engine::Cpu(..) => $cpu,
            #[cfg(feature = "wgpu")]
            Engine::Wgpu($g, _) => $body,
            #[cfg(feature = "cuda")]
            Engine::Cuda($g, _) => $body,
            #[cfg(feature = "hip")]
            Engine::Hip($g, _) => $body,
        }
    };
}

/// Applies [`device::normalise_amd_env`] to this process before HIP starts: removes a
/// CUDA/HIP_VISIBLE_DEVICES that repeats ROCR_VISIBLE_DEVICES (Slurm's AMD gres exports the
/// same index in both, which HIP would apply twice). Returns the variables removed.
///
/// Call it at process start, before other threads exist (it edits the environment).
pub fn prepare_process_env() -> Vec<&'static str> {
    #[cfg(feature = "hip")]
    {
        let env = |k: &str| std::env::var(k).ok();
        let remove = device::normalise_amd_env(&env);
        for var in &remove {
            tracing::info!(
                "removing {var} (it repeats ROCR_VISIBLE_DEVICES, which HIP already applies)"
            );
            // SAFETY: documented precondition: no other threads yet.
            unsafe { std::env::remove_var(var) };
        }
        remove
    }
    #[cfg(not(feature = "hip"))]
    Vec::new()
}

impl Engine {
    /// The CPU reference backend.
    pub fn cpu(reason: &str) -> Engine {
        let info = EngineInfo {
            backend: "cpu",
            runtime: "rayon",
            device: format!("CPU reference ({} threads)", rayon::current_num_threads()),
            uuid: None,
            pci_bus_id: None,
            atomics: None,
            reason: reason.into(),
        };
        Engine::Cpu(info, Arc::default())
    }

    pub fn info(&self) -> &EngineInfo {
        match self {
            Engine::Cpu(i, _) => i,
            #[cfg(feature = "wgpu")]
            Engine::Wgpu(_, i) => i,
            #[cfg(feature = "cuda")]
            Engine::Cuda(_, i) => i,
            #[cfg(feature = "hip")]
            Engine::Hip(_, i) => i,
        }
    }

    pub fn is_gpu(&self) -> bool {
        !matches!(self, Engine::Cpu(..))
    }

    fn counters(&self) -> &Counters {
        match self {
            Engine::Cpu(_, c) => c,
            #[cfg(feature = "wgpu")]
            Engine::Wgpu(g, _) => &g.counters,
            #[cfg(feature = "cuda")]
            Engine::Cuda(g, _) => &g.counters,
            #[cfg(feature = "hip")]
            Engine::Hip(g, _) => &g.counters,
        }
    }

    /// What this engine has done so far: renders on every backend; launches, uploads and
    /// reads on a GPU. Take two snapshots and [`DeviceCounts::since`] for what lies between.
    pub fn counts(&self) -> DeviceCounts {
        self.counters().snapshot()
    }

    /// `g` with its copy on this engine's device (uploaded now, once; none on the CPU), so
    /// that renders of it upload only their camera.
    pub fn load<'a>(&self, host: Cow<'a, Gaussians>) -> Result<Model<'a>, GpuError> {
        let device = with_engine!(self, gpu => Some(Resident {
            engine: gpu.id,
            gaussians: crate::splat::pipeline::DeviceGaussians::upload(gpu, &host)?,
        }), cpu => None);
        Ok(Model { host, device })
    }

    /// Opens the engine by the selection rules of [`device::select`], reading the process
    /// environment.
    pub fn open(opts: &EngineOptions) -> Result<Engine, GpuError> {
        let env = |k: &str| std::env::var(k).ok();
        Self::open_with_env(opts, &env)
    }

    pub fn open_with_env(
        opts: &EngineOptions,
        env: &dyn Fn(&str) -> Option<String>,
    ) -> Result<Engine, GpuError> {
        let order: &[Backend] = match opts.backend {
            BackendChoice::Cpu => return Ok(Engine::cpu("--backend cpu")),
            BackendChoice::Vulkan => &[Backend::Vulkan],
            BackendChoice::Cuda => &[Backend::Cuda],
            BackendChoice::Hip => &[Backend::Hip],
            BackendChoice::Auto | BackendChoice::Gpu => {
                &[Backend::Cuda, Backend::Hip, Backend::Vulkan]
            }
        };
        // Auto and Gpu try every backend in turn; the others need theirs.
        let tries_all = matches!(opts.backend, BackendChoice::Auto | BackendChoice::Gpu);
        let mut why = Vec::new();
        for &b in order {
            let report = backend::enumerate(b);
            if !report.compiled || report.error.is_some() {
                let msg = format!(
                    "{}: {}",
                    report.backend,
                    report.error.clone().unwrap_or_default()
                );
                if !tries_all {
                    return Err(GpuError::NoDevice(msg));
                }
                why.push(msg);
                continue;
            }
            let infos = backend::device_infos(&report, b);
            let sel = device::select(b, &infos, opts.device.as_deref(), env, opts.allow_software)
                .map_err(|e| GpuError::NoDevice(e.to_string()))?;
            match sel {
                Selection::Device { device, reason } => {
                    return open_device(b, &report, device.ordinal, reason);
                }
                Selection::CpuReference { reason } => {
                    if !tries_all {
                        return Err(GpuError::NoDevice(format!("{}: {reason}", report.backend)));
                    }
                    let reason = reason
                        .trim_end_matches(": using the CPU reference backend")
                        .to_string();
                    why.push(format!("{}: {reason}", report.backend));
                }
            }
        }
        if opts.backend == BackendChoice::Gpu {
            return Err(GpuError::NoDevice(format!(
                "no usable GPU ({}); --backend gpu does not fall back to the CPU reference (--backend auto does)",
                why.join("; ")
            )));
        }
        let reason = format!(
            "no usable GPU ({}); using the CPU reference backend",
            why.join("; ")
        );
        tracing::warn!("{reason}");
        Ok(Engine::cpu(&reason))
    }

    /// Renders one view of `m` (its device copy where [`Engine::load`] made one here, else
    /// uploaded for this render): a batch of one view ([`Engine::render_views`]).
    pub fn render(
        &self,
        m: &Model,
        cam: &Camera,
        pose: &Pose,
        background: [f32; 3],
    ) -> Result<RenderOutput, GpuError> {
        let mut views = self.render_views(m, cam, std::slice::from_ref(pose), background)?;
        Ok(views.swap_remove(0))
    }

    /// Renders `m` at each of `poses` through one camera: on a GPU up to [`MAX_VIEWS`] views
    /// per chain of launches and one read per buffer for them all (on the CPU one after the
    /// other). Each view is what [`Engine::render`] gives for its pose.
    pub fn render_views(
        &self,
        m: &Model,
        cam: &Camera,
        poses: &[Pose],
        background: [f32; 3],
    ) -> Result<Vec<RenderOutput>, GpuError> {
        let mut out = Vec::with_capacity(poses.len());
        for chunk in poses.chunks(MAX_VIEWS) {
            for _ in chunk {
                self.counters().render();
            }
            with_engine!(self, gpu => {
                let d = m.on_device(gpu)?;
                let f = crate::splat::pipeline::forward_views(gpu, &d, cam, chunk, background)?;
                out.extend(crate::splat::pipeline::read_views(gpu, m.len(), &f)?);
            }, cpu => out.extend(chunk.iter().map(|p| cpu::render(m, cam, p, background))))
        }
        Ok(out)
    }

    /// Renders one view and back-propagates per-pixel loss gradients.
    pub fn render_backward(
        &self,
        m: &Model,
        cam: &Camera,
        pose: &Pose,
        background: [f32; 3],
        dl: &PixelGrads,
    ) -> Result<(RenderOutput, GaussianGrads), GpuError> {
        self.render_then_backward(m, cam, pose, background, &mut |_| dl.clone())
    }

    /// Renders one view, asks `loss` for the per-pixel gradients of that render, and
    /// back-propagates them (one forward on a GPU).
    pub fn render_then_backward(
        &self,
        m: &Model,
        cam: &Camera,
        pose: &Pose,
        background: [f32; 3],
        loss: &mut dyn FnMut(&RenderOutput) -> PixelGrads,
    ) -> Result<(RenderOutput, GaussianGrads), GpuError> {
        self.counters().render();
        self.counters().backward();
        with_engine!(self, gpu => {
            let d = m.on_device(gpu)?;
            let f = crate::splat::pipeline::forward(gpu, &d, cam, pose, background)?;
            let out = crate::splat::pipeline::read_frame(gpu, m.len(), &f)?;
            let dl = loss(&out);
            let grads = crate::splat::pipeline::backward(gpu, &d, &f, &dl)?;
            Ok((out, grads))
        }, cpu => {
            let out = cpu::render(m, cam, pose, background);
            let dl = loss(&out);
            Ok((out, cpu::backward(m, cam, pose, background, &dl)))
        })
    }

    /// Dense patch descriptors ([`crate::features`]) of an RGB image (0..1, interleaved).
    pub fn describe(
        &self,
        rgb: &[f32],
        mask: &[bool],
        width: u32,
        height: u32,
        stride: u32,
    ) -> Result<crate::features::DenseDescriptors, GpuError> {
        assert_eq!(rgb.len(), (width * height * 3) as usize, "rgb size");
        assert_eq!(mask.len(), (width * height) as usize, "mask size");
        with_engine!(self, gpu => crate::features::describe_gpu(gpu, rgb, mask, width, height, stride),
            cpu => Ok(crate::features::describe_cpu(rgb, mask, width, height, stride)))
    }

    /// Exact cosine top-k of `queries` against `bank` (rows of `d` floats).
    pub fn topk(
        &self,
        queries: &[f32],
        bank: &[f32],
        d: usize,
        k: usize,
    ) -> Result<crate::retrieval::TopK, crate::retrieval::RetrievalError> {
        with_engine!(self, gpu => crate::retrieval::topk_gpu(gpu, queries, bank, d, k),
            cpu => crate::retrieval::topk_cpu(queries, bank, d, k))
    }

    /// `bank` (rows of `d` floats) made ready for [`Engine::search`]: normalised once, and on
    /// a GPU resident on this engine's device, so that a search uploads only its queries.
    pub fn index(
        &self,
        bank: &[f32],
        d: usize,
    ) -> Result<SearchIndex, crate::retrieval::RetrievalError> {
        let store = with_engine!(self, gpu => IndexStore::Device {
            engine: gpu.id,
            bank: crate::retrieval::DeviceBank::upload(gpu, bank, d, 1 << 16)?,
        }, cpu => IndexStore::Cpu(crate::retrieval::CpuBank::new(bank, d)?));
        Ok(SearchIndex { store })
    }

    /// Exact cosine top-k of `queries` against an index this engine made; the same answer
    /// as [`Engine::topk`] over the bank it was made from.
    pub fn search(
        &self,
        index: &SearchIndex,
        queries: &[f32],
        k: usize,
    ) -> Result<crate::retrieval::TopK, crate::retrieval::RetrievalError> {
        use crate::retrieval::RetrievalError::OtherEngine;
        with_engine!(self, gpu => match &index.store {
            IndexStore::Device { engine, bank } if *engine == gpu.id => bank.search(gpu, queries, k),
            _ => Err(OtherEngine),
        }, cpu => match &index.store {
            IndexStore::Cpu(bank) => bank.search(queries, k),
            IndexStore::Device { .. } => Err(OtherEngine),
        })
    }

    /// Runs `steps` Adam steps on `param` with a fixed `grad` (a test and benchmark hook for
    /// the kernel; training keeps everything on the device).
    pub fn adam(
        &self,
        param: &mut [f32],
        grad: &[f32],
        cfg: &crate::optim::AdamConfig,
        steps: u32,
    ) -> Result<(), GpuError> {
        with_engine!(self, gpu => {
            let p = gpu.upload_f32(param);
            let g = gpu.upload_f32(grad);
            let mut st = crate::optim::DeviceAdam::new(gpu, param.len());
            for _ in 0..steps {
                st.step(gpu, &p, &g, cfg);
            }
            param.copy_from_slice(&gpu.read_f32(&p, param.len())?);
            Ok(())
        }, cpu => {
            let mut m = vec![0.0; param.len()];
            let mut v = vec![0.0; param.len()];
            for t in 1..=steps {
                crate::optim::adam_cpu(param, grad, &mut m, &mut v, cfg, t);
            }
            Ok(())
        })
    }

    /// Forces the compare-and-swap atomic path (tests).
    pub fn with_atomics(self, path: AtomicPath) -> Result<Engine, GpuError> {
        Ok(match self {
            Engine::Cpu(i, c) => Engine::Cpu(i, c),
            #[cfg(feature = "wgpu")]
            Engine::Wgpu(g, mut i) => {
                i.atomics = Some(path);
                Engine::Wgpu(g.with_atomics(path)?, i)
            }
            #[cfg(feature = "cuda")]
            Engine::Cuda(g, mut i) => {
                i.atomics = Some(path);
                Engine::Cuda(g.with_atomics(path)?, i)
            }
            #[cfg(feature = "hip")]
            Engine::Hip(g, mut i) => {
                i.atomics = Some(path);
                Engine::Hip(g.with_atomics(path)?, i)
            }
        })
    }
}

fn open_device(
    b: Backend,
    report: &BackendReport,
    ordinal: usize,
    reason: String,
) -> Result<Engine, GpuError> {
    let d = report
        .devices
        .iter()
        .find(|d| d.ordinal == ordinal)
        .ok_or_else(|| GpuError::NoDevice(format!("device {ordinal} vanished")))?;
    let mut info = EngineInfo {
        backend: report.backend,
        runtime: "",
        device: d.name.clone(),
        uuid: d.uuid.clone(),
        pci_bus_id: d.pci_bus_id.clone(),
        atomics: None,
        reason,
    };
    match b {
        #[cfg(feature = "wgpu")]
        Backend::Vulkan => {
            let gpu = open_wgpu(ordinal, &d.name)?;
            info.runtime = "cubecl-wgpu (WGSL on Vulkan)";
            info.atomics = Some(gpu.atomics);
            Ok(Engine::Wgpu(gpu, info))
        }
        #[cfg(feature = "cuda")]
        Backend::Cuda => {
            use cubecl::prelude::Runtime;
            let device = cubecl::cuda::CudaDevice { index: ordinal };
            let client = cubecl::cuda::CudaRuntime::client(&device);
            let gpu = Gpu::new(client, device, d.name.clone(), u32::MAX as u64);
            info.runtime = "cubecl-cuda (NVRTC)";
            info.atomics = Some(gpu.atomics);
            Ok(Engine::Cuda(gpu, info))
        }
        #[cfg(feature = "hip")]
        Backend::Hip => {
            use cubecl::prelude::Runtime;
            let device = cubecl::hip::AmdDevice { index: ordinal };
            let client = cubecl::hip::HipRuntime::client(&device);
            let gpu = Gpu::new(client, device, d.name.clone(), u32::MAX as u64);
            info.runtime = "cubecl-hip (hiprtc)";
            info.atomics = Some(gpu.atomics);
            Ok(Engine::Hip(gpu, info))
        }
        #[allow(unreachable_patterns)]
        _ => Err(GpuError::NoDevice(format!(
            "{} is not compiled in",
            report.backend
        ))),
    }
}

/// Opens the Vulkan physical device `ordinal` (as enumerated through ash) on wgpu's own
/// Vulkan-only instance and hands it to CubeCL.
#[cfg(feature = "wgpu")]
fn open_wgpu(ordinal: usize, name: &str) -> Result<Gpu<cubecl::wgpu::WgpuRuntime>, GpuError> {
    use cubecl::prelude::Runtime;
    let instance = backend::vk::instance();
    let list = backend::vk::list(&instance).map_err(GpuError::NoDevice)?;
    let adapter = list
        .into_iter()
        .find(|(d, _)| d.ordinal == ordinal)
        .and_then(|(_, a)| a)
        .ok_or_else(|| {
            GpuError::NoDevice(format!("wgpu does not expose Vulkan device {ordinal}"))
        })?;
    let limits = adapter.limits();
    let (device, queue) = pollster::block_on(
        adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("x0"),
            required_features: adapter
                .features()
                .difference(wgpu::Features::MAPPABLE_PRIMARY_BUFFERS),
            required_limits: limits.clone(),
            memory_hints: wgpu::MemoryHints::MemoryUsage,
            trace: wgpu::Trace::Off,
            // SAFETY: CubeCL's own wgpu setup enables the same experimental features.
            experimental_features: unsafe { wgpu::ExperimentalFeatures::enabled() },
        }),
    )
    .map_err(|e| GpuError::NoDevice(format!("request_device on {name}: {e}")))?;
    let setup = cubecl::wgpu::WgpuSetup {
        instance,
        adapter,
        device,
        queue,
        backend: wgpu::Backend::Vulkan,
    };
    let dev = cubecl::wgpu::init_device(setup, Default::default());
    let client = cubecl::wgpu::WgpuRuntime::client(&dev);
    Ok(Gpu::new(
        client,
        dev,
        name.to_string(),
        limits.max_storage_buffer_binding_size,
    ))
}

/// A model's Gaussians (borrowed or owned) and, where [`Engine::load`] made one, their copy on
/// one engine's device. It dereferences to the Gaussians for everything done on the host.
pub struct Model<'a> {
    host: Cow<'a, Gaussians>,
    device: Option<Resident>,
}

/// Gaussians uploaded through the device context whose [`Gpu::id`] is `engine`.
struct Resident {
    engine: u64,
    gaussians: crate::splat::pipeline::DeviceGaussians,
}

impl<'a> Model<'a> {
    /// `g` with no device copy: every GPU render of it uploads it (a model that changes
    /// between renders, as in training).
    pub fn on_host(g: &'a Gaussians) -> Model<'a> {
        Model {
            host: Cow::Borrowed(g),
            device: None,
        }
    }

    /// Whether a device copy exists (on some engine).
    pub fn is_resident(&self) -> bool {
        self.device.is_some()
    }

    /// The device copy for `gpu`'s context: the resident one when it was uploaded there,
    /// else uploaded now.
    #[cfg(any(feature = "wgpu", feature = "cuda", feature = "hip"))]
    fn on_device<R: cubecl::prelude::Runtime>(
        &self,
        gpu: &Gpu<R>,
    ) -> Result<Cow<'_, crate::splat::pipeline::DeviceGaussians>, GpuError> {
        match &self.device {
            Some(r) if r.engine == gpu.id => Ok(Cow::Borrowed(&r.gaussians)),
            _ => Ok(Cow::Owned(crate::splat::pipeline::DeviceGaussians::upload(
                gpu, &self.host,
            )?)),
        }
    }
}

impl std::ops::Deref for Model<'_> {
    type Target = Gaussians;
    fn deref(&self) -> &Gaussians {
        &self.host
    }
}

/// A feature bank made ready for search by [`Engine::index`].
pub struct SearchIndex {
    store: IndexStore,
}

enum IndexStore {
    /// Normalised on the host, for the CPU reference.
    Cpu(crate::retrieval::CpuBank),
    /// Normalised on the device of the context whose [`Gpu::id`] is `engine`.
    Device {
        engine: u64,
        bank: crate::retrieval::DeviceBank,
    },
}
