//! `x0 devices`: what each compiled GPU backend sees, and which device the selection rules
//! pick here.

use x0_kernels::backend;
use x0_kernels::engine::{BackendChoice, Engine, EngineOptions};

/// Device selection flags shared by `devices`, `worker` and `bench kernels`.
#[derive(clap::Args, Clone, Debug)]
pub struct DeviceArgs {
    /// GPU backend: auto (CUDA, then HIP, then Vulkan, else the CPU reference), gpu (as auto,
    /// but no GPU is an error: exit 3 for a worker), vulkan, cuda, hip or cpu.
    #[arg(long, env = "X0_BACKEND", default_value = "auto", value_parser = parse_backend)]
    pub backend: BackendChoice,
    /// Explicit device: UUID (as `nvidia-smi -L` prints it), PCI bus id or ordinal. Without it
    /// the scheduler's CUDA/NVIDIA/ROCR/HIP_VISIBLE_DEVICES and SLURM_LOCALID decide.
    #[arg(long, env = "X0_DEVICE")]
    pub device: Option<String>,
    /// Accept a software Vulkan device (Mesa lavapipe); refused by default on workers.
    #[arg(long, env = "X0_ALLOW_SOFTWARE_DEVICE")]
    pub allow_software_device: bool,
}

fn parse_backend(s: &str) -> Result<BackendChoice, String> {
    s.parse()
}

impl DeviceArgs {
    pub fn options(&self) -> EngineOptions {
        EngineOptions {
            backend: self.backend,
            device: self.device.clone(),
            allow_software: self.allow_software_device,
        }
    }
}

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub select: DeviceArgs,
    /// Machine-readable output: {"backends": [...], "selected": {...} | null, "error": ...}.
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> anyhow::Result<u8> {
    x0_kernels::engine::prepare_process_env();
    let reports = backend::enumerate_all();
    let selected = Engine::open(&a.select.options());
    if a.json {
        let v = serde_json::json!({
            "backends": reports,
            "selected": selected.as_ref().ok().map(|e| e.info().clone()),
            "error": selected.as_ref().err().map(|e| e.to_string()),
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        for r in &reports {
            let state = match (&r.compiled, &r.error) {
                (false, _) => "not compiled in".to_string(),
                (true, Some(e)) => format!("unavailable: {e}"),
                (true, None) => format!("{} device(s)", r.devices.len()),
            };
            println!("{}: {state}", r.backend);
            for d in &r.devices {
                println!(
                    "  #{} {} [{} {}] uuid={} pci={} memory={}{}",
                    d.ordinal,
                    d.name,
                    d.vendor,
                    d.device_type,
                    d.uuid.as_deref().unwrap_or("-"),
                    d.pci_bus_id.as_deref().unwrap_or("-"),
                    d.memory_bytes
                        .map(|m| format!("{:.1} GiB", m as f64 / (1u64 << 30) as f64))
                        .unwrap_or_else(|| "-".into()),
                    if d.usable { "" } else { " (not usable)" }
                );
            }
        }
        match &selected {
            Ok(e) => {
                let i = e.info();
                println!(
                    "selected: {} {} ({}){}",
                    i.backend,
                    i.device,
                    i.reason,
                    i.atomics
                        .map(|a| format!(", float atomics {a:?}"))
                        .unwrap_or_default()
                );
            }
            Err(e) => println!("selected: none: {e}"),
        }
    }
    Ok(if selected.is_ok() { 0 } else { 2 })
}
