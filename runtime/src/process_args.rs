//! The command line both run processes (`ptbc-agent`, `ptbc-coordinator`) start with: which run,
//! how many agents, and how to wait. One clap definition flattened into both, so the names and
//! meaning cannot drift apart.

use crate::wait_args::WaitArgs;

#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct RunProcessArgs {
    /// The run (16 hex digits, printed by `ptbc run` and the coordinator).
    #[arg(long)]
    pub run_id: String,
    /// Number of agents in the run; must match the scenario.
    #[arg(long)]
    pub agents: u32,
    #[command(flatten)]
    pub wait: WaitArgs,
}
