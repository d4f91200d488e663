//! How `ptbc` ends: the exit codes, the bad-input error every subcommand raises for a problem
//! of the user's making, and the mapping of an error to its exit code.

use ptbc_numerics::scenario::ScenarioError;
use std::process::ExitCode;

/// Exit codes: 0 success, 1 the run failed, 2 bad input (scenario or command line),
/// 128 + signal when interrupted.
pub const EXIT_FAILED: u8 = 1;
pub const EXIT_BAD_INPUT: u8 = 2;

/// What a subcommand returns: its exit code, or an error that [`exit_code_for`] maps to one.
pub type CliResult = anyhow::Result<ExitCode>;

/// A user-facing input problem: exit code 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct BadInput(pub String);

pub fn exit_code_for(e: &anyhow::Error) -> u8 {
    if e.downcast_ref::<BadInput>().is_some() || e.downcast_ref::<ScenarioError>().is_some() {
        EXIT_BAD_INPUT
    } else {
        EXIT_FAILED
    }
}
