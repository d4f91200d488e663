//! Arguments more than one subcommand takes (the scenario with its disturbance overrides, the
//! results directory, --json and --no-plots; the network options of `ptbc run`) and what they
//! resolve to: the loaded scenario and a results directory known to be writable.

use crate::error::BadInput;
use anyhow::Result;
use clap::Args;
use ptbc_numerics::Scenario;
use ptbc_numerics::scenario::{DisturbanceOverride, ScenarioError, ScenarioErrorKind, StepChoice};
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Args)]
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
    /// Results directory. Default: results/<file stem> (the example: results/paper-example-1).
    // The help text is clap's (with its angle brackets), not HTML.
    #[allow(rustdoc::invalid_html_tags)]
    #[arg(long, short)]
    pub out: Option<PathBuf>,
    /// Print summary.json on stdout instead of the human summary.
    #[arg(long)]
    pub json: bool,
    /// Do not draw DIR/plots/ at the end (`ptbc plot DIR` draws them later).
    #[arg(long)]
    pub no_plots: bool,
    /// Replace the results in the results directory even when they are of another scenario.
    #[arg(long)]
    pub force: bool,
    /// Also record the run as DIR/run.mcap (metrics, clock, each agent; JSON with JSON Schema,
    /// for Foxglove and PlotJuggler). The result files are unchanged.
    #[arg(long)]
    pub mcap: bool,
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
    /// Release the lock-step clock no faster than PACE simulated seconds per wall second
    /// (1 = real time), so a live reader or a person can follow the run; results unchanged.
    #[arg(long, value_parser = ptbc_runtime::bootstrap::parse_pace)]
    pub pace: Option<f64>,
    /// A live reader gets every metrics sample: step 0 waits (within --startup-timeout) until
    /// K readers are attached to `metrics`, and the run then never overwrites a sample they have
    /// not read. It holds back while a reader's buffer (64 samples) is full and fails once one
    /// has read nothing for --progress-timeout. Results unchanged; 0 (default): nobody waited for.
    #[arg(long, value_name = "K", default_value_t = 0, value_parser = ptbc_runtime::bootstrap::parse_wait_for_readers)]
    pub wait_for_readers: u32,
    /// Serve the run's channels (those of --mcap) live over the Foxglove WebSocket protocol on
    /// ADDR (default 127.0.0.1:8765) while it runs; open ws://ADDR in Foxglove. With --pace a
    /// person can watch. A slow or absent viewer never slows the run (what does not fit its
    /// queue is dropped and counted); the server stops with the run. Results unchanged.
    #[arg(long, value_name = "ADDR", num_args = 0..=1, default_missing_value = ptbc_record::live::DEFAULT_ADDR)]
    pub foxglove: Option<std::net::SocketAddr>,
    /// Seconds for the coordinator to get ready and for all agents to connect and report
    /// ready; a run that is not going by then fails.
    #[arg(long, default_value_t = ptbc_runtime::bootstrap::DEFAULT_STARTUP_TIMEOUT.as_secs_f64())]
    pub startup_timeout: f64,
    /// Run the agents on several hosts: a TOML hosts file (host names, Zenoh endpoints, agents
    /// per host; README "Several hosts"). Each other host runs `ptbc host`; the shared secret
    /// comes from $PTBC_HOST_SECRET or the file's `secret_file`. Results unchanged.
    #[arg(long, value_name = "FILE")]
    pub hosts: Option<PathBuf>,
}

pub fn load_scenario(args: &ScenarioArgs) -> Result<Scenario> {
    let (file, origin) = ptbc_runtime::bootstrap::read_scenario(
        args.scenario.as_deref(),
        args.no_disturbance,
        &args.disturb,
    )?;
    Ok(crate::phase::validate(file, origin)?)
}

/// The error of a scenario whose `disturbance.agents[k]` entry came from `--disturb`, told in the
/// terms of the command line: the flag and the value as typed (`typed[j]` is the j-th
/// --disturb), not the entry the override became. Any other error is returned as it is.
pub fn name_the_flag(e: anyhow::Error, args: &ScenarioArgs, typed: &[String]) -> anyhow::Error {
    let Some(ScenarioError {
        kind: ScenarioErrorKind::Invalid { field, message },
        ..
    }) = e.downcast_ref::<ScenarioError>()
    else {
        return e;
    };
    let Some((k, part)) = field
        .strip_prefix("disturbance.agents[")
        .and_then(|rest| rest.split_once(']'))
        .and_then(|(k, part)| Some((k.parse::<usize>().ok()?, part)))
    else {
        return e;
    };
    // Which agent entry k is: read the file again with the overrides applied, as the command
    // did (the error carries only the index). An override replaces every entry of its agent,
    // so the entry is the last --disturb of that agent, if any.
    let Some(id) = ptbc_runtime::bootstrap::read_scenario(
        args.scenario.as_deref(),
        args.no_disturbance,
        &args.disturb,
    )
    .ok()
    .and_then(|(file, _)| file.disturbance.agents.get(k).map(|a| a.id)) else {
        return e;
    };
    let Some(j) = args.disturb.iter().rposition(|o| o.agent == id) else {
        return e;
    };
    let typed = typed
        .get(j)
        .cloned()
        .unwrap_or_else(|| args.disturb[j].to_string());
    let what = match part {
        ".onset" => format!("the onset {message}"),
        ".d0" => {
            let values = typed.split_once('=').map_or("", |(_, v)| v);
            format!("`{values}` {message}")
        }
        p => match p.strip_prefix(".d0[").and_then(|i| i.strip_suffix(']')) {
            Some(i) => {
                let i = i.parse::<usize>().map_or(0, |i| i + 1);
                format!("d{i}: {message}")
            }
            None => message.clone(),
        },
    };
    BadInput(format!("--disturb {typed}: {what}")).into()
}

/// What a command writes into its results directory.
#[derive(Debug, Clone, Copy)]
pub enum Results<'a> {
    /// One run's files in DIR itself (`ptbc run`, `ptbc simulate`).
    Run(&'a Scenario),
    /// `ptbc compare`: DIR/compare.json and one run of each protocol in DIR/prescribed and
    /// DIR/asymptotic.
    Compare {
        prescribed: &'a Scenario,
        asymptotic: &'a Scenario,
    },
}

/// The files that make a directory hold a run's results.
const RUN_FILES: [&str; 5] = [
    "scenario.toml",
    "summary.json",
    "metrics.csv",
    "trajectory.csv",
    "initial_conditions.json",
];

/// The results directory of a command, refused (exit 2) before any work is done when it cannot
/// be written or when it holds results that the new ones must not silently replace:
///
/// - without --out: `results/<file stem>` for a scenario file, `results/<name>` for the
///   embedded example (`-compare` appended for `ptbc compare`);
/// - a directory that already holds results must hold results of this very scenario: its
///   scenario.toml (every value resolved, --disturb applied) equal to this run's, and the same
///   kind of results (one run, or a compare run). Otherwise the new results would replace
///   results of something else without a word: refused, naming where the scenarios differ,
///   unless --force.
pub fn prepare_out_dir(args: &RunArgs, results: Results<'_>) -> Result<PathBuf> {
    let dir = args
        .out
        .clone()
        .unwrap_or_else(|| default_out_dir(args, results));
    if dir.exists() && !dir.is_dir() {
        return Err(BadInput(format!(
            "--out {}: exists and is not a directory",
            dir.display()
        ))
        .into());
    }
    if !args.force
        && let Err(why) = replaceable(&dir, results)
    {
        let named = if args.out.is_some() {
            format!("--out {}", dir.display())
        } else {
            format!("{} (the default --out)", dir.display())
        };
        return Err(BadInput(format!(
            "{named}: {why}; give another --out, or --force to replace them"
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

fn default_out_dir(args: &RunArgs, results: Results<'_>) -> PathBuf {
    let scenario = match results {
        Results::Run(s) | Results::Compare { prescribed: s, .. } => s,
    };
    let mut leaf = args
        .scenario
        .scenario
        .as_deref()
        .and_then(Path::file_stem)
        .map_or_else(|| scenario.name.clone().into(), ToOwned::to_owned);
    if matches!(results, Results::Compare { .. }) {
        leaf.push("-compare");
    }
    PathBuf::from("results").join(leaf)
}

/// Whether `dir` may receive `results`: `Err` says what it holds instead.
fn replaceable(dir: &Path, results: Results<'_>) -> Result<(), String> {
    let holds_compare = dir.join("compare.json").exists();
    match results {
        Results::Run(s) => {
            if holds_compare {
                return Err("it holds the results of `ptbc compare`".into());
            }
            same_scenario(dir, s).map_err(|why| format!("it holds {why}"))
        }
        Results::Compare {
            prescribed,
            asymptotic,
        } => {
            if RUN_FILES.iter().any(|f| dir.join(f).exists()) {
                return Err(
                    "it holds the results of a single run (`ptbc run` or `ptbc simulate`), not of `ptbc compare`"
                        .into(),
                );
            }
            for (sub, s) in [("prescribed", prescribed), ("asymptotic", asymptotic)] {
                same_scenario(&dir.join(sub), s).map_err(|why| format!("{sub}/ holds {why}"))?;
            }
            Ok(())
        }
    }
}

/// `Ok` when `dir` holds no run's results or those of `s`; else what it holds.
fn same_scenario(dir: &Path, s: &Scenario) -> Result<(), String> {
    let held: Vec<&str> = RUN_FILES
        .into_iter()
        .filter(|f| dir.join(f).exists())
        .collect();
    if held.is_empty() {
        return Ok(());
    }
    let mut theirs = std::fs::read_to_string(dir.join("scenario.toml"))
        .ok()
        .map(|t| with_defaults(&t, s))
        .and_then(|t| t.parse::<toml::Table>().ok());
    let mut ours = s.resolved_toml().parse::<toml::Table>().ok();
    // A scale chosen for the tolerance is stated in scenario.toml but is the run's answer, not
    // its question: without a given scale this run chooses again (the same one, for the same
    // scenario). A scale the user gives, now or in the earlier run, is part of the scenario.
    if s.solver.step_choice != StepChoice::Given && !scale_was_given(dir) {
        for table in [&mut theirs, &mut ours].into_iter().flatten() {
            if let Some(toml::Value::Table(solver)) = table.get_mut("solver") {
                solver.remove("step_scale");
                solver.remove("post_T_step_scale");
            }
        }
    }
    match (theirs, ours) {
        (Some(a), Some(b)) if a == b => Ok(()),
        (Some(a), Some(b)) => Err(format!(
            "the results of a different scenario (its scenario.toml differs from this run's at {})",
            first_difference(&toml::Value::Table(a), &toml::Value::Table(b), "")
        )),
        _ => Err(format!(
            "results ({}) without a readable scenario.toml, of an unknown scenario",
            held.join(", ")
        )),
    }
}

/// An earlier run's scenario.toml as this version resolves it (every default it left out
/// written in), so that a key a newer ptbc states (e.g. `solver.tolerance`) is no difference
/// when its value is the default; the text as it is when this version cannot read it. The
/// spectra are `s`'s: only the resolved file is compared, and they are not part of it.
fn with_defaults(text: &str, s: &Scenario) -> String {
    Scenario::from_resolved_toml(text, "scenario.toml", s.spectra.clone())
        .map_or_else(|_| text.to_owned(), |earlier| earlier.resolved_toml())
}

/// Whether the run whose results `dir` holds was given its `solver.step_scale` (its
/// summary.json `step_control.source`; a run without one, or without a summary, chose it).
fn scale_was_given(dir: &Path) -> bool {
    std::fs::read_to_string(dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .is_some_and(|v| v["step_control"]["source"] == "given")
}

/// The dotted path of the first place where two TOML values differ (`protocol.k1`,
/// `initial.agents[3].x0[1]`); `""` is the root.
fn first_difference(a: &toml::Value, b: &toml::Value, at: &str) -> String {
    use toml::Value::{Array, Table};
    match (a, b) {
        (Table(x), Table(y)) => {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            for k in keys {
                let path = if at.is_empty() {
                    k.clone()
                } else {
                    format!("{at}.{k}")
                };
                match (x.get(k), y.get(k)) {
                    (Some(p), Some(q)) if p == q => {}
                    (Some(p), Some(q)) => return first_difference(p, q, &path),
                    _ => return path,
                }
            }
            at.to_string()
        }
        (Array(x), Array(y)) if x.len() == y.len() => {
            x.iter().zip(y).position(|(p, q)| p != q).map_or_else(
                || at.to_string(),
                |i| first_difference(&x[i], &y[i], &format!("{at}[{i}]")),
            )
        }
        _ => at.to_string(),
    }
}
