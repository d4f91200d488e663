//! `ptbc`: the command a researcher types. Loads and validates scenarios, runs the in-process
//! reference (`simulate`), checks Theorem 1's conditions (`check`), prints the default scenario
//! (`example`), and launches the multi-process network (`run`).

mod args;
mod bench;
mod check;
mod cli;
mod compare;
mod error;
mod phase;
mod plot;
mod report;
mod results_dir;
mod run;
mod simulate;
mod usage_error;

use clap::Parser;
use clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args = match cli::Cli::try_parse() {
        Ok(a) => a,
        // Help and version, and the help shown for a missing subcommand, as clap prints them.
        Err(e) if !e.use_stderr() || e.kind() == DisplayHelpOnMissingArgumentOrSubcommand => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() {
                error::EXIT_BAD_INPUT
            } else {
                0
            });
        }
        Err(e) => {
            let args: Vec<String> = std::env::args().skip(1).collect();
            eprintln!("{}", usage_error::two_lines(&e, &args));
            return ExitCode::from(error::EXIT_BAD_INPUT);
        }
    };
    ptbc_runtime::bootstrap::init_logging(if args.quiet { "warn" } else { "info" });
    match cli::dispatch(args) {
        Ok(code) => code,
        Err(e) => {
            report_error(&e);
            ExitCode::from(error::exit_code_for(&e))
        }
    }
}

fn report_error(e: &anyhow::Error) {
    let mut msg = format!("error: {e}");
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !msg.contains(&c) {
            msg.push_str(&format!(": {c}"));
        }
    }
    eprintln!("{msg}");
}
