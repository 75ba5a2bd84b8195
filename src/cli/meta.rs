//! Commands about x0 itself: shell completions, man pages, and every setting's default.

use clap::CommandFactory;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct CompletionsArgs {
    /// The shell to complete for.
    #[arg(value_enum)]
    pub shell: clap_complete::Shell,
}

/// `x0 completions SHELL`: the completion script on stdout (e.g.
/// `x0 completions bash > ~/.local/share/bash-completion/completions/x0`).
pub fn run_completions(a: CompletionsArgs) -> anyhow::Result<u8> {
    let mut cmd = super::Cli::command();
    clap_complete::generate(a.shell, &mut cmd, "x0", &mut std::io::stdout());
    Ok(super::exit::OK)
}

#[derive(clap::Args)]
pub struct ManArgs {
    /// Write x0.1 and one x0-COMMAND.1 per subcommand into this folder (default: print x0.1).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `x0 man`: roff man pages from the same definitions as `--help`.
pub fn run_man(a: ManArgs) -> anyhow::Result<u8> {
    let cmd = super::Cli::command();
    match a.out {
        None => clap_mangen::Man::new(cmd).render(&mut std::io::stdout())?,
        Some(dir) => {
            std::fs::create_dir_all(&dir)?;
            clap_mangen::generate_to(cmd, &dir)?;
            println!("man pages in {}", dir.display());
        }
    }
    Ok(super::exit::OK)
}

#[derive(clap::Subcommand)]
pub enum Config {
    /// Print every setting of a config with its default, as the JSON its file takes
    /// (`x0 localize --eval-config`, `x0 plan --eval-config`).
    Show(ShowArgs),
}

#[derive(clap::Args)]
pub struct ShowArgs {
    /// Which config.
    #[arg(value_enum, default_value_t = Which::Eval)]
    pub which: Which,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum Which {
    /// The eval job's `EvalConfig` (coarse, refine, routing, temporal).
    Eval,
    /// The onboard job's settings (fit, SfM, bank).
    Onboard,
}

pub fn run_config(c: Config) -> anyhow::Result<u8> {
    let Config::Show(a) = c;
    let v = match a.which {
        Which::Eval => serde_json::to_value(x0_localize::scene::EvalConfig::default())?,
        Which::Onboard => serde_json::to_value(x0_onboard::OnboardConfig::default())?,
    };
    println!("{}", serde_json::to_string_pretty(&v)?);
    Ok(super::exit::OK)
}
