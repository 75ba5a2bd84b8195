//! The `x0` command line. See `x0 --help`; exit codes are listed there.

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    cli::main()
}
