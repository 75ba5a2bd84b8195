//! Subcommands. Each returns the process exit code; errors are printed with their cause chain.

mod bank;
mod bench;
mod bench_features;
mod bench_kernels;
mod bench_onboard;
mod bench_pnp;
mod demo;
mod devices;
mod eval;
mod features;
mod gt_results;
mod localize;
mod meta;
mod onboard;
mod outputs;
mod queue;
mod slurm;
mod synth;
mod validate;

use clap::{Parser, Subcommand, ValueEnum};
use std::process::ExitCode;

/// Exit codes, shared by every subcommand.
pub mod exit {
    /// Success (for `validate`: the file is valid).
    pub const OK: u8 = 0;
    /// The check failed: `validate` found the file invalid, or `--project` refused rows.
    pub const INVALID: u8 = 1;
    /// Usage error, unreadable input, or an I/O failure.
    pub const ERROR: u8 = 2;
}

const AFTER_HELP: &str = "\
Exit codes:
  0  success (validate: the results file is valid)
  1  the check failed (validate: invalid file, or --project refused rows; merge: coverage
     below 95% without --allow-partial, or the merged rows do not validate; run: jobs failed)
  2  usage error, unreadable or malformed input, or an I/O error
  3  (worker) configuration error: bad token or run folder; do not retry
  4  (worker) the coordinator stayed unreachable; transient

Logs go to stderr; set RUST_LOG (e.g. RUST_LOG=debug) for more, --log-format json for clusters.";

#[derive(Parser)]
#[command(name = "x0", version, about = "Model-free 6D object pose estimation at cluster scale (BOP model-free tasks)", after_help = AFTER_HELP)]
pub struct Cli {
    /// Log format on stderr.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum LogFormat {
    Text,
    Json,
}

#[derive(Subcommand)]
enum Command {
    /// Run the whole pipeline on the embedded default: generate a synthetic BOP dataset, plan
    /// and run it with local workers (onboarding + evaluation), merge, score with the BOP
    /// metrics and write the report. Exit 1 when a job failed.
    Demo(demo::Args),
    /// Generate a synthetic BOP dataset (models, test scenes, targets, default detections,
    /// onboarding).
    Synth(synth::Args),
    /// Validate a BOP results CSV (strict by default, or as the toolkit does).
    Validate(validate::Args),
    /// Write a BOP results CSV from a dataset's ground truth, optionally perturbed.
    GtResults(gt_results::Args),
    /// Score a results file with the BOP metrics (MSSD, MSPD, VSD; AR for bop19, AP for bop24),
    /// as the official toolkit does.
    Eval(eval::Args),
    /// Create or extend a run: one onboard job per object and one eval job per test scene
    /// (or COUNT compute jobs); idempotent.
    Plan(queue::PlanArgs),
    /// Serve a run's queue over HTTP until SIGTERM/SIGINT/SIGUSR1 (cluster use).
    Coordinator(queue::CoordinatorArgs),
    /// Lease and run jobs until the queue is drained (one per GPU). Exit codes: 0 drained,
    /// 3 configuration error (do not retry), 4 coordinator unreachable (transient).
    Worker(queue::WorkerArgs),
    /// Plan (if asked) and run on this machine: coordinator in-process, N worker processes.
    Run(queue::RunArgs),
    /// Continue a run where it stopped (from its database or newest snapshot).
    Resume(queue::ResumeArgs),
    /// Job counts by state, per kind, failures, ETA.
    Status(queue::StatusArgs),
    /// Merge the run's recorded per-scene results into RUN/results/METHOD_DATASET-SPLIT.csv
    /// (checksums verified, sorted, deduplicated, strictly validated, atomic) with a sidecar
    /// JSON. Exit 1 when refused: coverage below 95% (without --allow-partial) or invalid rows.
    Merge(outputs::MergeArgs),
    /// Write the run's report: a self-contained index.html with the BOP scores `x0 eval` wrote
    /// (overall, per object, per scene), each object's onboarding quality (held-out PSNR/SSIM,
    /// Gaussians, device, training curve) and SVG plots (time by stage, images/s, worker
    /// timeline, routes, queue wait, scaling); report.json and per_scene.csv.
    Report(outputs::ReportArgs),
    /// Put one failed job back to pending.
    Retry(queue::RetryArgs),
    /// Print a job attempt's log.
    Logs(queue::LogsArgs),
    /// Fit one object's 3DGS model from its static onboarding views (visual hull, then 3DGS
    /// training); writes gaussians.ply and train.json with held-out PSNR/SSIM.
    Onboard(onboard::Args),
    /// Localise the objects of one test scene from their onboarding artifacts (the `eval`
    /// job outside a run): results.csv, routes.jsonl, stats.json.
    Localize(localize::Args),
    /// Build an object's feature bank from a fitted gaussians.ply (templates over an
    /// icosphere, dense descriptors with 3D points, the novelty mixture).
    Bank(bank::Args),
    /// List GPU devices per backend (Vulkan through ash, CUDA, HIP) and the one the selection
    /// rules pick here. Exit 2 when the requested device cannot be opened.
    Devices(devices::Args),
    /// Slurm launchers (see slurm/README.md).
    #[command(subcommand)]
    Slurm(slurm::Slurm),
    /// Benchmarks (numbers, not tests).
    #[command(subcommand)]
    Bench(bench::Bench),
    /// Every setting of the eval or onboard config with its default (`x0 config show eval`).
    #[command(subcommand)]
    Config(meta::Config),
    /// Print a shell completion script (bash, zsh, fish, elvish, powershell).
    Completions(meta::CompletionsArgs),
    /// Print x0's man page, or write one per subcommand with --out DIR.
    Man(meta::ManArgs),
}

fn init_logging(format: LogFormat, default_level: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_level));
    use std::io::IsTerminal;
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Text => builder.with_target(false).init(),
        LogFormat::Json => builder.json().init(),
    }
}

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    // Progress bars own the terminal during local runs: only warnings interleave with them.
    let level = match cli.command {
        Command::Run(_) | Command::Resume(_) | Command::Bench(_) | Command::Onboard(_) => "warn",
        _ => "info",
    };
    init_logging(cli.log_format, level);
    if !cli.command.serves() {
        exit_quietly_on_broken_pipe();
    }
    let result = match cli.command {
        Command::Demo(a) => demo::run(a),
        Command::Synth(a) => synth::run(a),
        Command::Validate(a) => validate::run(a),
        Command::GtResults(a) => gt_results::run(a),
        Command::Eval(a) => eval::run(a),
        Command::Plan(a) => queue::run_plan(a),
        Command::Coordinator(a) => queue::run_coordinator(a),
        Command::Worker(a) => queue::run_worker(a),
        Command::Run(a) => queue::run_run(a),
        Command::Resume(a) => queue::run_resume(a),
        Command::Status(a) => queue::run_status(a),
        Command::Retry(a) => queue::run_retry(a),
        Command::Merge(a) => outputs::run_merge(a),
        Command::Report(a) => outputs::run_report(a),
        Command::Logs(a) => queue::run_logs(a),
        Command::Bench(b) => bench::run(b),
        Command::Devices(a) => devices::run(a),
        Command::Onboard(a) => onboard::run(a),
        Command::Localize(a) => localize::run(a),
        Command::Bank(a) => bank::run(a),
        Command::Slurm(s) => slurm::run(s),
        Command::Config(c) => meta::run_config(c),
        Command::Completions(a) => meta::run_completions(a),
        Command::Man(a) => meta::run_man(a),
    };
    match result {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(exit::ERROR)
        }
    }
}

impl Command {
    /// Whether the command serves or runs the job system (coordinator, workers, local runs): it
    /// writes to sockets and child pipes, where a reader that went away is an error to handle,
    /// not a reason to stop.
    fn serves(&self) -> bool {
        matches!(
            self,
            Command::Coordinator(_)
                | Command::Worker(_)
                | Command::Run(_)
                | Command::Resume(_)
                | Command::Demo(_)
                | Command::Bench(_)
                | Command::Slurm(_)
        )
    }
}

/// A command that prints for a reader (`| head`, a pager) ends quietly when the reader stops
/// reading, as Unix tools do: the default SIGPIPE action, where Rust's runtime ignores the
/// signal and `println!` then panics on EPIPE (exit 101).
fn exit_quietly_on_broken_pipe() {
    #[cfg(unix)]
    // SAFETY: called once at start-up, before any thread is spawned; SIG_DFL is a valid action.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub fn progress_bar(label: &'static str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(0);
    pb.set_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{label} {{msg:>8}} [{{elapsed_precise}}] {{wide_bar}} {{pos}}/{{len}} (eta {{eta}})"
        ))
        .expect("valid template"),
    );
    pb
}
