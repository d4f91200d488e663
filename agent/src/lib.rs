//! `ptbc-agent` as a library: one agent of the network as its own OS process. It asks the
//! coordinator for its configuration ([`join`]), creates its ports ([`network`]), simulates its
//! own plant and exosystem and runs its own state observer, disturbance observer and protocol
//! with the shared step function, grid point by grid point ([`step_loop`]), waiting for the
//! clock and its neighbours' estimates in bounded slices ([`wait`]).
//!
//! Exit codes ([`exit_code`]): 0 finished, 1 failed (also: the coordinator died), 2 bad
//! arguments, rejected by the coordinator, `--agents` not matching the run, or no such run
//! (nobody answered within `--connect-timeout`), 3 stopped by the coordinator (abort),
//! 128 + signal when interrupted.

mod args;
mod error;
pub mod join;
pub mod network;
pub mod step_loop;
pub mod wait;

pub use args::Args;
pub use error::{AgentError, Outcome, exit_code};

use ptbc_runtime::ipc::{self, RunId};

/// Checks the arguments, joins the run and steps through its grid.
pub fn run(args: &Args) -> Result<Outcome, AgentError> {
    let run: RunId = args
        .process
        .run_id
        .parse()
        .map_err(|e| AgentError::BadArgs(format!("--run-id: {e}")))?;
    if args.agent == 0 {
        return Err(AgentError::BadArgs(
            "--agent: agents are numbered from 1".into(),
        ));
    }
    if args.agent > args.process.agents {
        return Err(AgentError::BadArgs(format!(
            "--agent {} is beyond --agents {}: agents are numbered 1..={}",
            args.agent, args.process.agents, args.process.agents
        )));
    }
    if !(args.connect_timeout.is_finite() && args.connect_timeout > 0.0) {
        return Err(AgentError::BadArgs(
            "--connect-timeout must be a positive number of seconds".into(),
        ));
    }
    let result = join::join(args, run, args.process.wait.strategy());
    if matches!(result, Err(AgentError::NoSuchRun(_))) {
        // This process created the run's namespace itself; leave nothing behind. Refused (and
        // harmless) should a process of that run be alive after all.
        if let Err(e) = ipc::remove_run_resources(run) {
            tracing::debug!("not removing the files of run {run}: {e}");
        }
    }
    result
}
