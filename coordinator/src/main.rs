//! `ptbc-coordinator`: parses the command line, runs the coordinator
//! ([`ptbc_coordinator::run`]) and reports (exit codes: see the library).

use ptbc_coordinator::session::{exit_code_for, tell_failure};
use ptbc_coordinator::{Args, launcher, orphan, run};
use ptbc_runtime::bootstrap;
use ptbc_runtime::ipc::RunId;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Args = match bootstrap::start_process() {
        Ok(a) => a,
        Err(code) => return code,
    };
    if args.launched {
        launcher::make_stdout_non_blocking();
    }
    let parent = std::os::unix::process::parent_id();
    let code = match run(&args) {
        Ok(code) => code,
        Err(e) if args.launched => {
            tell_failure(true, &format!("{e:#}"));
            ExitCode::from(exit_code_for(&e))
        }
        Err(e) => {
            bootstrap::eprint_line(&format!("ptbc-coordinator: error: {e:#}"));
            ExitCode::from(exit_code_for(&e))
        }
    };
    if std::os::unix::process::parent_id() != parent
        && let Ok(run) = args.process.run_id.parse::<RunId>()
    {
        orphan::clean_up_without_launcher(run);
    }
    code
}
