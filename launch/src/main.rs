//! `ptbc`: the command a researcher types. Loads and validates scenarios, runs the in-process
//! reference (`simulate`), checks Theorem 1's conditions (`check`), prints the default scenario
//! (`example`), and launches the multi-process network (`run`).

mod args;
mod bench;
mod check;
mod cli;
mod compare;
mod error;
mod plot;
mod report;
mod results_dir;
mod run;
mod simulate;

use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args = match cli::Cli::try_parse() {
        Ok(a) => a,
        Err(e) => {
            let code = if e.use_stderr() {
                error::EXIT_BAD_INPUT
            } else {
                0
            };
            let _ = e.print();
            return ExitCode::from(code);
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
