//! Arguments more than one subcommand takes (the scenario with its disturbance overrides, the
//! results directory, --json and --no-plots; the network options of `ptbc run`) and what they
//! resolve to: the loaded scenario and a results directory known to be writable.

use crate::error::BadInput;
use anyhow::Result;
use clap::Args;
use ptbc_numerics::Scenario;
use ptbc_numerics::scenario::DisturbanceOverride;
use std::path::{Path, PathBuf};

#[derive(Debug, Args)]
pub struct ScenarioArgs {
    /// Scenario file (TOML). Default: the paper's Example 1.
    pub scenario: Option<PathBuf>,
    /// Disturb AGENT from ONSET on with exosystem state d1,d2,... at the onset (repeatable).
    /// Overrides the scenario for that agent.
    #[arg(long = "disturb", value_name = "AGENT[@ONSET][=d1,d2,...]")]
    pub disturb: Vec<DisturbanceOverride>,
    /// No disturbance at any agent (σ = 0) except those given with --disturb.
    #[arg(long)]
    pub no_disturbance: bool,
}

/// A command that runs a scenario into a results directory (`run`, `simulate`, `compare`).
/// `compare` words the help of --out, --json and --no-plots its own way (see `cli.rs`).
#[derive(Debug, Args)]
pub struct RunArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Results directory. Default: results/<scenario name>.
    #[arg(long, short)]
    pub out: Option<PathBuf>,
    /// Print summary.json on stdout instead of the human summary.
    #[arg(long)]
    pub json: bool,
    /// Do not draw DIR/plots/ at the end (`ptbc plot DIR` draws them later).
    #[arg(long)]
    pub no_plots: bool,
}

#[derive(Debug, Args)]
pub struct NetArgs {
    #[command(flatten)]
    pub run: RunArgs,
    #[command(flatten)]
    pub wait: ptbc_runtime::wait_args::WaitArgs,
    /// Grid points the clock may run ahead of the slowest agent.
    #[arg(long, default_value_t = ptbc_runtime::bootstrap::DEFAULT_WINDOW)]
    pub window: u32,
    /// Seconds without progress before a live agent counts as hung.
    #[arg(long, default_value_t = ptbc_runtime::bootstrap::DEFAULT_PROGRESS_TIMEOUT.as_secs_f64())]
    pub progress_timeout: f64,
    /// Seconds for the coordinator to get ready and for all agents to connect and report
    /// ready; a run that is not going by then fails.
    #[arg(long, default_value_t = ptbc_runtime::bootstrap::DEFAULT_STARTUP_TIMEOUT.as_secs_f64())]
    pub startup_timeout: f64,
}

pub fn load_scenario(args: &ScenarioArgs) -> Result<Scenario> {
    let (file, origin) = ptbc_runtime::bootstrap::read_scenario(
        args.scenario.as_deref(),
        args.no_disturbance,
        &args.disturb,
    )?;
    Ok(crate::phase::validate(file, origin)?)
}

/// Refuses an --out that cannot be written before any work is done, so nothing is half-written,
/// and removes what an earlier run wrote there ([`crate::results_dir`]).
pub fn prepare_out_dir(out: Option<&Path>, scenario: &Scenario) -> Result<PathBuf> {
    let dir = out
        .map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("results").join(&scenario.name));
    if dir.exists() && !dir.is_dir() {
        return Err(BadInput(format!(
            "--out {}: exists and is not a directory",
            dir.display()
        ))
        .into());
    }
    std::fs::create_dir_all(&dir).map_err(|e| {
        BadInput(format!(
            "--out {}: cannot create the directory: {e}",
            dir.display()
        ))
    })?;
    let probe = dir.join(".ptbc-write-test");
    std::fs::write(&probe, b"").map_err(|e| {
        BadInput(format!(
            "--out {}: the directory is not writable: {e}",
            dir.display()
        ))
    })?;
    let _ = std::fs::remove_file(&probe);
    crate::results_dir::clear_earlier_run(&dir)?;
    Ok(dir)
}
