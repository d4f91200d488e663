//! The command line of `ptbc-agent`.

use clap::Parser;
use ptbc_runtime::process_args::RunProcessArgs;

const AFTER_HELP: &str = "Example:\n  ptbc-agent --run-id 0123456789abcdef --agent 3 --agents 10";

/// One agent process of a ptbc network (started by `ptbc run`; can be started by hand to join a run)
#[derive(Debug, Parser)]
#[command(version, after_help = AFTER_HELP)]
pub struct Args {
    /// This agent's number, 1-based as in the scenario.
    #[arg(long)]
    pub agent: u32,
    /// How long to wait for the coordinator to answer the config request, in seconds.
    #[arg(long, default_value_t = 30.0)]
    pub connect_timeout: f64,
    /// The coordinator's pid, if known (`ptbc run` passes it): its liveness is then checked in
    /// /proc during the handshake instead of by listing the run's iceoryx2 nodes.
    #[arg(long)]
    pub coordinator_pid: Option<u32>,
    /// Started by `ptbc run`, which reports the run's failure: a step error (a non-finite
    /// value), which the coordinator is told of and names in full, is not printed again here.
    #[arg(long, hide = true)]
    pub launched: bool,
    /// The arguments every process of a run takes.
    #[command(flatten)]
    pub process: RunProcessArgs,
}
