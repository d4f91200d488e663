//! `ptbc clean`: what dead runs left in /dev/shm and this user's iceoryx2 root (the one
//! `ptbc run` uses in the same environment: see `ipc::iceoryx2_root`).

use crate::error::BadInput;
use crate::stdout::outln;
use anyhow::{Context, Result, anyhow};
use ptbc_runtime::ipc;
use std::process::ExitCode;
use std::time::Duration;

/// The arguments of `ptbc clean`.
#[derive(Debug, clap::Args)]
pub struct CleanArgs {
    /// Leave runs alone whose newest file is younger than this many seconds (a run that is
    /// just starting has files before its first node is registered).
    #[arg(long, default_value_t = 10.0, value_name = "SECONDS")]
    pub grace: f64,
    /// Only list what would be removed.
    #[arg(long)]
    pub dry_run: bool,
}

/// Removes the iceoryx2 files of every ptbc run that has no live process left; a run with a
/// live (or not yet inspectable) node is never touched.
pub fn clean(args: CleanArgs, quiet: bool) -> Result<ExitCode> {
    if !(args.grace.is_finite() && args.grace >= 0.0) {
        return Err(BadInput(format!(
            "--grace {}: give a number of seconds >= 0",
            args.grace
        ))
        .into());
    }
    let grace = Duration::from_secs_f64(args.grace);
    let root = ipc::iceoryx2_root()?.display().to_string();
    let runs =
        ipc::list_runs().with_context(|| format!("listing ptbc runs under /dev/shm and {root}"))?;
    let stale = ipc::list_stale_runs(grace).context("inspecting ptbc runs")?;
    let mut removed = Vec::new();
    if args.dry_run {
        for &run in &stale {
            let planned = ipc::list_run_resources(run).map_err(|e| anyhow!(e))?;
            outln!(
                "run {run}: would remove {} files and {} folders",
                planned.files.len(),
                planned.dirs.len()
            );
            if !quiet {
                for f in planned.files.iter().chain(&planned.dirs) {
                    outln!("  {}", f.display());
                }
            }
        }
    } else {
        removed = ipc::clean_stale(grace).context("removing stale runs")?;
        for (run, report) in &removed {
            outln!(
                "run {run}: removed {} files and {} folders ({} dead nodes cleaned up)",
                report.removed_files,
                report.removed_dirs,
                report.dead_nodes_cleaned
            );
        }
    }
    if !quiet {
        for run in &runs {
            let done = stale.contains(run) || removed.iter().any(|(r, _)| r == run);
            if !done {
                outln!(
                    "run {run}: live or younger than {} s, left alone",
                    args.grace
                );
            }
        }
        if runs.is_empty() {
            outln!("nothing to clean (in /dev/shm and {root})");
        }
    }
    Ok(ExitCode::SUCCESS)
}
