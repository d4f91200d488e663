//! How an agent ends, and the exit code each ending gets.

use ptbc_numerics::agent::StepError;
use std::process::ExitCode;

/// How the agent ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Finished,
    Aborted,
}

#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    #[error("rejected by the coordinator: {0}")]
    Rejected(String),
    #[error("{0}")]
    BadArgs(String),
    /// Nobody serves the run's `config` service: wrong run id, or the run is over.
    #[error("{0}")]
    NoSuchRun(String),
    #[error(transparent)]
    Step(#[from] StepError),
    #[error("the coordinator is gone ({0}); stopping")]
    CoordinatorGone(String),
    #[error("interrupted by signal {0}")]
    Interrupted(i32),
    /// The whole chain of causes, not only the outermost context.
    #[error("{0:#}")]
    Other(#[from] anyhow::Error),
}

/// 0 finished, 1 failed, 2 bad input or no such run, 3 aborted, 128 + signal.
pub fn exit_code(result: &Result<Outcome, AgentError>) -> ExitCode {
    match result {
        Ok(Outcome::Finished) => ExitCode::SUCCESS,
        Ok(Outcome::Aborted) => ExitCode::from(3),
        Err(e) => ExitCode::from(match e {
            AgentError::Rejected(_) | AgentError::BadArgs(_) | AgentError::NoSuchRun(_) => 2,
            AgentError::Interrupted(s) => (128 + s).clamp(0, 255) as u8,
            _ => 1,
        }),
    }
}
