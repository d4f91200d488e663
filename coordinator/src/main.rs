//! `ptbc-coordinator`: parses the command line, runs the coordinator
//! ([`ptbc_coordinator::run`]) and reports (exit codes: see the library).

use clap::Parser;
use ptbc_coordinator::{Args, orphan, run};
use ptbc_runtime::ipc::{RunError, RunId};
use ptbc_runtime::{bootstrap, signals};
use std::process::ExitCode;

fn main() -> ExitCode {
    let args = match Args::try_parse() {
        Ok(a) => a,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { 2 } else { 0 });
        }
    };
    bootstrap::init_logging("warn");
    signals::install();
    let parent = std::os::unix::process::parent_id();
    let code = match run(&args) {
        Ok(code) => code,
        Err(e) => {
            bootstrap::eprint_line(&format!("ptbc-coordinator: error: {e:#}"));
            // The machine, not the input: no node or no iceoryx2 root for this user.
            ExitCode::from(if e.downcast_ref::<RunError>().is_some() {
                1
            } else {
                2
            })
        }
    };
    if std::os::unix::process::parent_id() != parent
        && let Ok(run) = args.run_id.parse::<RunId>()
    {
        orphan::clean_up_without_launcher(run);
    }
    code
}
