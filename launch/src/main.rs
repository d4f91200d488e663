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
mod stdout;
mod sweep;
mod usage_error;

use clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand;
use clap::{CommandFactory, FromArgMatches};
use std::process::ExitCode;

fn main() -> ExitCode {
    let parsed = cli::Cli::command()
        .try_get_matches()
        .and_then(|m| cli::Cli::from_arg_matches(&m).map(|a| (a, m)));
    let (args, matches) = match parsed {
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
    // The --disturb values as typed ("3@1.0"), which messages quote; parsing keeps only the
    // numbers ("3@1").
    let typed_disturb: Vec<String> = matches
        .subcommand()
        .and_then(|(_, m)| m.try_get_raw("disturb").ok().flatten())
        .map(|v| v.map(|s| s.to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    ptbc_runtime::bootstrap::init_logging(if args.quiet { "warn" } else { "info" });
    match cli::dispatch(args, &typed_disturb) {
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
