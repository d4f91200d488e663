//! `ptbc-agent`: parses the command line, runs one agent ([`ptbc_agent::run`]) and reports how
//! it ended (exit codes: see the library).

use ptbc_agent::{AgentError, Args, Outcome, exit_code, run};
use ptbc_runtime::bootstrap;
use std::process::ExitCode;

fn main() -> ExitCode {
    let args: Args = match bootstrap::start_process() {
        Ok(a) => a,
        Err(code) => return code,
    };
    let result = run(&args);
    match &result {
        Ok(Outcome::Finished) => {}
        Ok(Outcome::Aborted) => tracing::info!(agent = args.agent, "stopped by the coordinator"),
        // One line for the whole run: the coordinator's reason, printed by `ptbc run`.
        Err(e @ AgentError::Step(_)) if args.launched => {
            tracing::debug!(agent = args.agent, "{e}; reported to the coordinator")
        }
        Err(e) => bootstrap::eprint_line(&format!("ptbc-agent {}: error: {e:#}", args.agent)),
    }
    exit_code(&result)
}
