//! `x0 slurm submit`: render the launch files in `slurm/` with a run's paths and submit them.

use anyhow::{Context, bail};
use std::path::{Path, PathBuf};

const RUN_SBATCH: &str = include_str!("../../slurm/x0-run.sbatch");
const COORD_SBATCH: &str = include_str!("../../slurm/x0-coordinator.sbatch");
const ARRAY_SBATCH: &str = include_str!("../../slurm/x0-workers-array.sbatch");

#[derive(clap::Subcommand)]
pub enum Slurm {
    /// Render the batch scripts for RUN and submit them (or print them with --dry-run).
    Submit(SubmitArgs),
}

#[derive(clap::Args)]
pub struct SubmitArgs {
    /// Run folder (made by `x0 plan`), on shared storage such as $SCRATCH.
    run: PathBuf,
    /// GPUs, one worker each.
    #[arg(long, default_value_t = 2)]
    gpus: usize,
    /// GPU type as the cluster names it (Euler: e.g. rtx_4090, a100_80gb, h100; see slurm/README.md).
    #[arg(long)]
    gpu_type: Option<String>,
    /// Time limit per allocation; USR1 arrives 120 s before it and the job requeues itself.
    #[arg(long, default_value = "04:00:00")]
    time: String,
    #[arg(long)]
    partition: Option<String>,
    /// CPUs per worker task (COLMAP's feature extraction, image decoding and the CPU side of
    /// the fit use them).
    #[arg(long, default_value_t = 4, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    cpus_per_task: usize,
    /// CPUs of the coordinator job (with --array; in one allocation it shares the batch step).
    #[arg(long, default_value_t = 1, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..))]
    coordinator_cpus: usize,
    /// Memory per node of a worker job (`--mem`, e.g. 32G).
    #[arg(long, conflicts_with = "mem_per_cpu")]
    mem: Option<String>,
    /// Memory per CPU of a worker job (`--mem-per-cpu`, e.g. 8G).
    #[arg(long)]
    mem_per_cpu: Option<String>,
    /// Account to charge (`--account`), every job.
    #[arg(long)]
    account: Option<String>,
    /// Quality of service (`--qos`), every job.
    #[arg(long)]
    qos: Option<String>,
    /// Node features the worker jobs need (`--constraint`, e.g. "gpu_mem:24g").
    #[arg(long)]
    constraint: Option<String>,
    /// Node-local disk for the queue database (`--tmp`, e.g. 10G), on the job that runs the
    /// coordinator.
    #[arg(long)]
    tmp: Option<String>,
    /// The workers' GPU backend (exported as X0_BACKEND). The default, gpu, refuses a node
    /// without a usable GPU (exit 3) rather than computing on the CPU reference; auto falls
    /// back to it.
    #[arg(long, default_value = "gpu", value_parser = backend_name)]
    backend: String,
    /// A line `#SBATCH ARG` added verbatim to every script (repeatable), e.g.
    /// --sbatch-arg=--mail-type=END.
    #[arg(long = "sbatch-arg", allow_hyphen_values = true)]
    sbatch_args: Vec<String>,
    /// Run the coordinator and every worker in this Apptainer image (`apptainer exec`, see
    /// containers/README.md), binding the run folder, the dataset and the node's $TMPDIR.
    #[arg(long, value_name = "IMAGE.sif")]
    container: Option<PathBuf>,
    /// The GPU flag of `apptainer exec`: nv (NVIDIA: CUDA or Vulkan), rocm (AMD) or none;
    /// default rocm with --backend hip, else nv.
    #[arg(long, value_enum, requires = "container")]
    container_gpu: Option<ContainerGpu>,
    /// A further host path to bind into the container (repeatable), e.g. a detections file's
    /// folder outside the dataset.
    #[arg(long, value_name = "PATH", requires = "container")]
    container_bind: Vec<PathBuf>,
    /// A coordinator CPU job plus a worker array (--array=0-(GPUS-1)) instead of one allocation.
    #[arg(long)]
    array: bool,
    /// Print the scripts instead of submitting them.
    #[arg(long)]
    dry_run: bool,
}

/// Which GPU devices `apptainer exec` brings into the container.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum ContainerGpu {
    /// `--nv`: the NVIDIA driver's libraries and devices (CUDA, and Vulkan's ICD).
    Nv,
    /// `--rocm`: AMD's ROCm devices and libraries.
    Rocm,
    /// No GPU flag (CPU-only jobs).
    None,
}

impl ContainerGpu {
    fn flag(self) -> &'static str {
        match self {
            ContainerGpu::Nv => "--nv",
            ContainerGpu::Rocm => "--rocm",
            ContainerGpu::None => "",
        }
    }
}

/// How the scripts reach x0: the exports they get after their header.
struct Launch {
    run: PathBuf,
    exe: PathBuf,
    /// With --container: the image x0 runs in.
    container: Option<Container>,
}

/// An Apptainer image and how `apptainer exec` runs it.
struct Container {
    /// Absolute: the scripts run from RUN/slurm.
    image: PathBuf,
    gpu: ContainerGpu,
    /// Host paths bound into it: the run folder, the dataset, every `--container-bind`.
    binds: Vec<PathBuf>,
}

impl Launch {
    fn exports(&self, backend: &str) -> Vec<(&'static str, String)> {
        let mut e = vec![
            ("X0_RUN", self.run.display().to_string()),
            ("X0_BIN", self.exe.display().to_string()),
            ("X0_BACKEND", backend.to_string()),
        ];
        if let Some(c) = &self.container {
            let binds: Vec<String> = c.binds.iter().map(|p| p.display().to_string()).collect();
            e.push(("X0_CONTAINER", c.image.display().to_string()));
            e.push(("X0_CONTAINER_GPU", c.gpu.flag().to_string()));
            e.push(("X0_BINDS", binds.join(",")));
        }
        e
    }
}

/// A backend name the workers' `X0_BACKEND` takes (as `x0 worker --backend` parses it).
fn backend_name(s: &str) -> Result<String, String> {
    s.parse::<x0_kernels::engine::BackendChoice>()?;
    Ok(s.to_string())
}

fn header_set(script: &str, key: &str, value: &str) -> String {
    let prefix = format!("#SBATCH --{key}=");
    let mut found = false;
    let mut out: Vec<String> = script
        .lines()
        .map(|l| {
            if l.starts_with(&prefix) {
                found = true;
                format!("{prefix}{value}")
            } else {
                l.to_string()
            }
        })
        .collect();
    if !found {
        let at = out
            .iter()
            .rposition(|l| l.starts_with("#SBATCH"))
            .map_or(1, |i| i + 1);
        out.insert(at, format!("{prefix}{value}"));
    }
    out.join("\n") + "\n"
}

/// The options every script gets (account, QoS, verbatim lines), then those of the job that
/// runs the coordinator (`coord`: node-local disk) or runs workers (`workers`: memory, node
/// features).
fn options(a: &SubmitArgs, script: &str, coord: bool, workers: bool) -> String {
    let mut s = header_set(script, "time", &a.time);
    let mut set = |key: &str, value: &Option<String>, on: bool| {
        if let (Some(v), true) = (value, on) {
            s = header_set(&s, key, v);
        }
    };
    set("partition", &a.partition, true);
    set("account", &a.account, true);
    set("qos", &a.qos, true);
    set("tmp", &a.tmp, coord);
    set("mem", &a.mem, workers);
    set("mem-per-cpu", &a.mem_per_cpu, workers);
    set("constraint", &a.constraint, workers);
    let verbatim = a.sbatch_args.iter().map(|arg| format!("#SBATCH {arg}"));
    after_header(&s, verbatim)
}

/// `script` with `lines` inserted after its last `#SBATCH` line.
fn after_header(script: &str, lines: impl IntoIterator<Item = String>) -> String {
    let mut out: Vec<String> = script.lines().map(String::from).collect();
    let at = out
        .iter()
        .rposition(|l| l.starts_with("#SBATCH"))
        .map_or(1, |i| i + 1);
    out.splice(at..at, lines);
    out.join("\n") + "\n"
}

fn with_env(script: &str, launch: &Launch, backend: &str) -> String {
    let exports = launch.exports(backend);
    after_header(
        script,
        exports
            .into_iter()
            .map(|(k, v)| format!("export {k}={}", shell_quote(&v))),
    )
}

/// `s` as one bash word that expands to nothing but itself: single quotes, each `'` inside
/// written as `'\''`. (Rust's `{:?}` gives double quotes, in which `$(...)` and backticks run.)
fn shell_quote(s: &str) -> String {
    format!("'{}'", s.replace('\'', "'\\''"))
}

fn render(a: &SubmitArgs, launch: &Launch) -> Vec<(&'static str, String)> {
    let gpu = |n: &str| match &a.gpu_type {
        Some(t) => format!("{t}:{n}"),
        None => n.to_string(),
    };
    let env = |s: &str| with_env(s, launch, &a.backend);
    if a.array {
        let coord = options(a, COORD_SBATCH, true, false);
        let coord = header_set(&coord, "cpus-per-task", &a.coordinator_cpus.to_string());
        let mut w = header_set(&options(a, ARRAY_SBATCH, false, true), "gpus", &gpu("1"));
        w = header_set(&w, "cpus-per-task", &a.cpus_per_task.to_string());
        w = header_set(&w, "array", &format!("0-{}", a.gpus.saturating_sub(1)));
        vec![
            ("x0-coordinator.sbatch", env(&coord)),
            ("x0-workers-array.sbatch", env(&w)),
        ]
    } else {
        let s = options(a, RUN_SBATCH, true, true);
        let mut s = header_set(&s, "ntasks", &a.gpus.to_string());
        s = header_set(&s, "gpus-per-task", &gpu("1"));
        s = header_set(&s, "cpus-per-task", &a.cpus_per_task.to_string());
        vec![("x0-run.sbatch", env(&s))]
    }
}

/// The container `--container IMAGE` asks for, its paths checked and made absolute.
fn container(
    a: &SubmitArgs,
    image: &Path,
    run: &Path,
    dataset: Option<&str>,
) -> anyhow::Result<Container> {
    let image = image.canonicalize().with_context(|| {
        format!(
            "--container {}: no such image (build it with `apptainer build`, see containers/README.md)",
            image.display()
        )
    })?;
    let gpu = a.container_gpu.unwrap_or(if a.backend == "hip" {
        ContainerGpu::Rocm
    } else {
        ContainerGpu::Nv
    });
    let mut binds = vec![run.to_path_buf()];
    binds.extend(dataset.map(PathBuf::from));
    for b in &a.container_bind {
        let p = b
            .canonicalize()
            .with_context(|| format!("--container-bind {}: no such path", b.display()))?;
        binds.push(p);
    }
    Ok(Container { image, gpu, binds })
}

fn sbatch(path: &Path, extra: &[String]) -> anyhow::Result<String> {
    let o = std::process::Command::new("sbatch")
        .arg("--parsable")
        .args(extra)
        .arg(path)
        .current_dir(path.parent().unwrap_or(Path::new(".")))
        .output()
        .context("running sbatch (is Slurm installed and SLURM_CONF set?)")?;
    if !o.status.success() {
        bail!(
            "sbatch {}: {}",
            path.display(),
            String::from_utf8_lossy(&o.stderr).trim()
        );
    }
    Ok(String::from_utf8_lossy(&o.stdout)
        .trim()
        .split(';')
        .next()
        .unwrap_or("")
        .to_string())
}

pub fn run(s: Slurm) -> anyhow::Result<u8> {
    let Slurm::Submit(a) = s;
    let run = a.run.canonicalize().with_context(|| {
        format!(
            "{} does not exist; run `x0 plan --run {0}` first",
            a.run.display()
        )
    })?;
    let config = x0_protocol::rundir::RunDir::new(&run)
        .read_config()
        .with_context(|| format!("{} is not a planned run", run.display()))?;
    let container = match &a.container {
        Some(image) => Some(container(&a, image, &run, config.dataset.as_deref())?),
        None => None,
    };
    let launch = Launch {
        exe: std::env::current_exe()?,
        run: run.clone(),
        container,
    };
    let scripts = render(&a, &launch);
    if a.dry_run {
        for (name, text) in &scripts {
            println!("# ---- {name}\n{text}");
        }
        return Ok(super::exit::OK);
    }
    let dir = run.join("slurm");
    std::fs::create_dir_all(&dir)?;
    let mut first: Option<String> = None;
    for (name, text) in &scripts {
        let p = dir.join(name);
        x0_core::fsutil::atomic_write(&p, text.as_bytes())?;
        let extra: Vec<String> = first
            .iter()
            .map(|id| format!("--dependency=after:{id}"))
            .collect();
        let id = sbatch(&p, &extra)?;
        println!("submitted {name} as job {id}");
        first.get_or_insert(id);
    }
    Ok(super::exit::OK)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shell_quoting_keeps_every_character_literal() {
        assert_eq!(shell_quote("/runs/a b"), "'/runs/a b'");
        assert_eq!(shell_quote("it's"), "'it'\\''s'");
        let dir = tempfile::tempdir().unwrap();
        let marker = dir.path().join("pwned");
        let nasty = format!(
            "/runs/$(touch {}) `touch {0}` \"q\" 'x' $HOME",
            marker.display()
        );
        let o = std::process::Command::new("bash")
            .arg("-c")
            .arg(format!("printf %s {}", shell_quote(&nasty)))
            .output()
            .unwrap();
        assert_eq!(String::from_utf8_lossy(&o.stdout), nasty);
        assert!(!marker.exists(), "a command in the path ran");
    }

    #[test]
    fn header_lines_are_replaced_or_added() {
        let s = header_set(
            "#!/bin/bash\n#SBATCH --ntasks=2\n#SBATCH --time=1:00\necho\n",
            "ntasks",
            "8",
        );
        assert!(s.contains("#SBATCH --ntasks=8\n") && !s.contains("--ntasks=2"));
        let s = header_set(&s, "partition", "gpu");
        assert!(
            s.contains("#SBATCH --time=1:00\n#SBATCH --partition=gpu\necho"),
            "{s}"
        );
    }
}
