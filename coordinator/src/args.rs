//! The command line of `ptbc-coordinator`.

use clap::Parser;
use ptbc_numerics::scenario::DisturbanceOverride;
use ptbc_runtime::bootstrap;
use ptbc_runtime::process_args::RunProcessArgs;
use std::path::PathBuf;

const AFTER_HELP: &str =
    "Example:\n  ptbc-coordinator --run-id 0123456789abcdef --agents 10 --out results/run";

/// Coordinator process of a ptbc network (started by `ptbc run`)
#[derive(Debug, Parser)]
#[command(version, after_help = AFTER_HELP)]
pub struct Args {
    #[command(flatten)]
    pub process: RunProcessArgs,
    /// Scenario file (TOML). Default: the paper's Example 1.
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    #[arg(long = "disturb", value_name = "AGENT[@ONSET][=d1,d2,...]")]
    pub disturb: Vec<DisturbanceOverride>,
    #[arg(long)]
    pub no_disturbance: bool,
    /// Read the scenario `ptbc run` resolved and validated from stdin
    /// (`bootstrap::ResolvedScenario`) instead of loading one.
    #[arg(
        long,
        hide = true,
        conflicts_with_all = ["scenario", "disturb", "no_disturbance"]
    )]
    pub resolved_stdin: bool,
    #[arg(long)]
    pub out: PathBuf,
    /// Also record the run as OUT/run.mcap.
    #[arg(long)]
    pub mcap: bool,
    /// Serve the run's channels live over the Foxglove WebSocket protocol on ADDR.
    #[arg(long, value_name = "ADDR")]
    pub foxglove: Option<std::net::SocketAddr>,
    /// Grid points the clock runs ahead of the slowest agent.
    #[arg(long, default_value_t = bootstrap::DEFAULT_WINDOW)]
    pub window: u32,
    /// Seconds without progress before a live agent counts as hung.
    #[arg(long, default_value_t = bootstrap::DEFAULT_PROGRESS_TIMEOUT.as_secs_f64())]
    pub progress_timeout: f64,
    /// Release the lock-step clock no faster than PACE simulated seconds per wall second
    /// (1 = real time), so a live reader or a person can follow the run; results unchanged.
    #[arg(long, value_parser = bootstrap::parse_pace)]
    pub pace: Option<f64>,
    /// Before step 0, wait (within --startup-timeout) until K readers are attached to `metrics`,
    /// and then never overwrite a sample they have not read: the run holds back while a
    /// reader's buffer is full, and fails once one has read nothing for --progress-timeout.
    #[arg(long, value_name = "K", default_value_t = 0, value_parser = bootstrap::parse_wait_for_readers)]
    pub wait_for_readers: u32,
    /// Seconds for all agents to connect and report ready (and, with --resolved-stdin, for
    /// the scenario to arrive).
    #[arg(long, default_value_t = bootstrap::DEFAULT_STARTUP_TIMEOUT.as_secs_f64())]
    pub startup_timeout: f64,
    /// Started by `ptbc run`, which reports the run's outcome: the reason of a failure goes to
    /// it on the line protocol instead of to stderr, and the protocol never blocks.
    #[arg(long, hide = true)]
    pub launched: bool,
}

impl Args {
    /// Agents give up when nothing moves for this long and the coordinator still looks alive.
    /// Waiting for readers, step 0 may come as late as the start-up limit.
    pub fn stall_timeout_ms(&self) -> u64 {
        let stall = (self.progress_timeout * 5000.0).max(20_000.0);
        if self.wait_for_readers > 0 {
            stall.max(self.startup_timeout * 1000.0 + 5000.0) as u64
        } else {
            stall as u64
        }
    }
}
