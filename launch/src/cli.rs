//! Command-line surface of `ptbc` and the dispatch to each subcommand.

use crate::{CliResult, EXIT_BAD_INPUT, EXIT_FAILED, report};
use anyhow::{Context, Result, anyhow};
use clap::{Args, Parser, Subcommand};
use ptbc_numerics::scenario::{DisturbanceOverride, ScenarioError};
use ptbc_numerics::{Clock, Scenario, Status};
use ptbc_runtime::signals;
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Debug, Parser)]
#[command(
    name = "ptbc",
    version,
    about = "Prescribed-time bipartite output consensus (Wang & Guo 2025) as a multi-process agent network",
    long_about = None,
    after_help = "Examples:\n  ptbc run                         # the paper's Example 1 over 10 agent processes\n  ptbc simulate --out results/ref  # the same, all agents in one process\n  ptbc check my.toml               # spectra and Theorem 1's conditions\n  ptbc example > my.toml           # start a scenario from the paper's example"
)]
pub struct Cli {
    /// Only warnings and errors on stderr (RUST_LOG overrides).
    #[arg(long, short, global = true)]
    pub quiet: bool,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the network: one coordinator and one OS process per agent over iceoryx2.
    #[command(
        after_help = "Examples:\n  ptbc run\n  ptbc run scenarios/paper-example-1.toml --out results/net\n  ptbc run --no-disturbance --disturb 3@1.0=1,2,3,0   # only agent 3, from t = 1 s\n  ptbc run --wait block --json"
    )]
    Run(NetArgs),
    /// Run all agents in this process (the reference the distributed run must equal bit for bit).
    #[command(
        after_help = "Examples:\n  ptbc simulate\n  ptbc simulate scenarios/paper-example-1.toml --out results/ref --json\n  ptbc simulate --disturb 3@1.0=1,2,3,0 --no-disturbance"
    )]
    Simulate(RunArgs),
    /// Print the spectra and Theorem 1's sufficient conditions of a scenario (warns, never refuses).
    #[command(after_help = "Examples:\n  ptbc check\n  ptbc check my.toml --json")]
    Check(CheckArgs),
    /// Measure performance: step function, in-process reference, and the process network for several N.
    #[command(
        after_help = "Examples:\n  ptbc bench                                   # N = 10, 50, 100 with spin-block\n  ptbc bench --agents 10 --wait block,spin-block,yield\n  ptbc bench --agents 256 --repeat 1\n  ptbc bench --agents 10 --wait block,spin-block --hogs 2   # beside two busy loops\n  ptbc bench --agents 10,100 --idle --repeat 1             # CPU while an agent is stopped\n  ptbc bench --agents none                     # step function and simulate only"
    )]
    Bench(crate::bench::BenchArgs),
    /// Remove what dead runs left under /dev/shm and /tmp/iceoryx2 (never touches a live run).
    #[command(
        after_help = "Examples:\n  ptbc clean\n  ptbc clean --dry-run\n  ptbc clean --grace 0"
    )]
    Clean(crate::run::CleanArgs),
    /// Print the default scenario (the paper's Example 1) as TOML.
    #[command(after_help = "Example:\n  ptbc example > my-scenario.toml")]
    Example,
    /// Redraw DIR/plots/ (PNG and SVG, one per figure of the paper) from the result files alone.
    #[command(
        after_help = "Examples:\n  ptbc plot results/paper-example-1\n  ptbc simulate --out results/ref --no-plots && ptbc plot results/ref"
    )]
    Plot(crate::plot::PlotArgs),
    /// Run the prescribed and the asymptotic protocol on one scenario and compare them.
    #[command(
        after_help = "Examples:\n  ptbc compare                       # the paper's Example 1 into results/paper-example-1-compare\n  ptbc compare my.toml --out results/cmp\n  ptbc compare --json                # the table as JSON on stdout"
    )]
    Compare(crate::compare::CompareArgs),
}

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
}

#[derive(Debug, Args)]
pub struct CheckArgs {
    #[command(flatten)]
    pub scenario: ScenarioArgs,
    /// Print the table as JSON.
    #[arg(long)]
    pub json: bool,
}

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

pub fn load_scenario(args: &ScenarioArgs) -> Result<Scenario> {
    Ok(ptbc_runtime::bootstrap::load_scenario(
        args.scenario.as_deref(),
        args.no_disturbance,
        &args.disturb,
    )?)
}

/// Refuses an --out that cannot be written before any work is done, so nothing is half-written.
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
    Ok(dir)
}

pub fn dispatch(cli: Cli) -> CliResult {
    match cli.command {
        Command::Example => {
            print!("{}", ptbc_numerics::scenario::PAPER_EXAMPLE);
            Ok(ExitCode::SUCCESS)
        }
        Command::Check(args) => {
            let scenario = load_scenario(&args.scenario)?;
            let clock = Clock::new(&scenario).map_err(|e| BadInput(e.to_string()))?;
            if args.json {
                println!("{}", report::check_json(&scenario, &clock));
            } else {
                print!("{}", report::check_text(&scenario, &clock));
            }
            Ok(ExitCode::SUCCESS)
        }
        Command::Simulate(args) => simulate(args, cli.quiet),
        Command::Run(args) => crate::run::run(args, cli.quiet),
        Command::Clean(args) => crate::run::clean(args, cli.quiet),
        Command::Bench(args) => crate::bench::bench(args),
        Command::Plot(args) => crate::plot::plot_command(args, cli.quiet),
        Command::Compare(args) => crate::compare::compare(args, cli.quiet),
    }
}

fn simulate(args: RunArgs, quiet: bool) -> CliResult {
    let scenario = load_scenario(&args.scenario)?;
    let clock = Clock::new(&scenario).map_err(|e| BadInput(e.to_string()))?;
    let out = prepare_out_dir(args.out.as_deref(), &scenario)?;
    tracing::info!(
        scenario = %scenario.name,
        agents = scenario.n_agents(),
        steps = clock.steps(),
        out = %out.display(),
        "simulating in one process"
    );
    signals::install();
    let tty = std::io::stderr().is_terminal() && !quiet && !args.json;
    let mut bar = report::Progress::new(tty, clock.len());
    let result = ptbc_numerics::simulate::simulate(
        &scenario,
        &clock,
        &out,
        |p| bar.update(p.point, p.t),
        || signals::received().is_some(),
    );
    bar.finish();
    if !args.no_plots {
        crate::plot::after_run(&out);
    }
    let summary = result.with_context(|| format!("simulation of {}", scenario.name))?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&summary).map_err(|e| anyhow!(e))?
        );
    } else if !quiet {
        print!("{}", report::summary_text(&summary, &out));
    }
    Ok(match summary.status {
        Status::Completed => ExitCode::SUCCESS,
        Status::Interrupted => ExitCode::from(signals::exit_code()),
        Status::Failed => {
            eprintln!(
                "error: {}",
                summary.reason.as_deref().unwrap_or("the simulation failed")
            );
            ExitCode::from(EXIT_FAILED)
        }
    })
}
