//! The command line of `ptbc`: the subcommands and the dispatch to the module of each.

use crate::error::CliResult;
use crate::stdout::out;
use clap::{Parser, Subcommand};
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
    /// Only warnings and errors on stderr (RUST_LOG overrides); run, simulate, compare and plot
    /// print their result in one line (--json: the JSON in full)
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
    Run(crate::args::NetArgs),
    /// Run all agents in this process (the reference the distributed run must equal bit for bit).
    #[command(
        after_help = "Examples:\n  ptbc simulate\n  ptbc simulate scenarios/paper-example-1.toml --out results/ref --json\n  ptbc simulate --disturb 3@1.0=1,2,3,0 --no-disturbance"
    )]
    Simulate(crate::args::RunArgs),
    /// Print the spectra and Theorem 1's sufficient conditions of a scenario (warns, never refuses).
    #[command(after_help = "Examples:\n  ptbc check\n  ptbc check my.toml --json")]
    Check(crate::check::CheckArgs),
    /// Measure performance: step function, in-process reference, and the process network for several N.
    #[command(
        after_help = "Examples:\n  ptbc bench                                   # N = 10, 50, 100 with spin-block\n  ptbc bench --agents 10 --wait block,spin-block,yield\n  ptbc bench --agents 256 --repeat 1\n  ptbc bench --agents 10 --wait block,spin-block --hogs 2   # beside two busy loops\n  ptbc bench --agents 10,100 --idle --repeat 1             # CPU while an agent is stopped\n  ptbc bench --agents none                     # step function and simulate only"
    )]
    Bench(crate::bench::BenchArgs),
    /// Remove what dead runs left under /dev/shm and your iceoryx2 root (never touches a live run).
    #[command(
        after_help = "Examples:\n  ptbc clean\n  ptbc clean --dry-run\n  ptbc clean --grace 0"
    )]
    Clean(crate::run::CleanArgs),
    /// Print the default scenario (the paper's Example 1) as TOML.
    #[command(
        after_help = "Examples:\n  ptbc example > my.toml && ptbc run my.toml    # edit my.toml in between; results in results/my\n  ptbc example | grep -A3 '\\[protocol\\]'       # the gains of the paper's example"
    )]
    Example,
    /// Redraw DIR/plots/ (PNG and SVG, one per figure of the paper) from the result files alone.
    #[command(
        after_help = "Examples:\n  ptbc plot results/paper-example-1\n  ptbc simulate --out results/ref --no-plots && ptbc plot results/ref\n  ptbc plot results/paper-example-1-compare   # both protocols and compare.png"
    )]
    Plot(crate::plot::PlotArgs),
    /// Run the prescribed and the asymptotic protocol on one scenario and compare them.
    #[command(
        after_help = "Examples:\n  ptbc compare                       # the paper's Example 1 into results/paper-example-1-compare\n  ptbc compare my.toml --out results/cmp\n  ptbc compare --json                # the table as JSON on stdout\n  ptbc compare --vary protocol.T=1,2,3 --out results/T   # E(t) of the variants overlaid, with a table",
        mut_arg("out", |a| a.help("Results directory. Default: results/<file stem>-compare (the example: results/paper-example-1-compare)")),
        mut_arg("json", |a| a.help("Print compare.json on stdout instead of the table")),
        mut_arg("no_plots", |a| a.help("Do not draw DIR/prescribed/plots and DIR/asymptotic/plots (compare.png/.svg are drawn)"))
    )]
    Compare(crate::compare::CompareArgs),
    /// Run a scenario over a grid of settings and seeds (in process, in parallel): a table of
    /// every run, aggregates and figures.
    #[command(
        after_help = "Examples:\n  ptbc sweep --set protocol.T=0.5,1,2,3,5 --out results/T\n  ptbc sweep --seeds 1..1000 --jobs 2          # Monte Carlo over the initial values\n  ptbc sweep --set protocol.k1=1:5:5 --set protocol.alpha=2,3\n  ptbc sweep --set initial.x_range=[-20,20] --seeds 1..100\n  ptbc sweep ... --resume                      # after Ctrl-C: only the rows not done"
    )]
    Sweep(crate::sweep::SweepArgs),
    /// Serve runs of `ptbc run --hosts` on this machine: start and bridge this host's agents
    /// over Zenoh (runs `ptbc-host daemon`).
    #[command(
        after_help = "Examples:\n  PTBC_HOST_SECRET=... ptbc host --name B --listen tcp/0.0.0.0:7447\n  ptbc host --name B --secret-file /etc/ptbc.secret"
    )]
    Host(HostArgs),
}

/// The options of `ptbc host`, handed to `ptbc-host daemon` unchanged.
#[derive(Debug, clap::Args)]
pub struct HostArgs {
    /// Zenoh endpoint to listen on (repeatable; default tcp/0.0.0.0:7447).
    #[arg(long)]
    pub listen: Vec<String>,
    /// This host's name in hosts files (default: the machine's host name).
    #[arg(long)]
    pub name: Option<String>,
    /// File holding the shared secret (else $PTBC_HOST_SECRET).
    #[arg(long)]
    pub secret_file: Option<std::path::PathBuf>,
}

/// Replaces this process by `ptbc-host daemon`: the launcher itself does not link Zenoh.
fn host(args: HostArgs) -> CliResult {
    use std::os::unix::process::CommandExt;
    let exe = crate::run::sibling("ptbc-host")?;
    let mut cmd = std::process::Command::new(&exe);
    cmd.arg("daemon");
    for l in &args.listen {
        cmd.arg("--listen").arg(l);
    }
    if let Some(n) = &args.name {
        cmd.arg("--name").arg(n);
    }
    if let Some(f) = &args.secret_file {
        cmd.arg("--secret-file").arg(f);
    }
    let e = cmd.exec();
    Err(anyhow::anyhow!(e).context(format!("starting {}", exe.display())))
}

/// Runs the command; `typed_disturb` holds the --disturb values as typed, for messages.
pub fn dispatch(cli: Cli, typed_disturb: &[String]) -> CliResult {
    let scenario_args = match &cli.command {
        Command::Run(a) => Some(&a.run.scenario),
        Command::Simulate(a) => Some(&a.scenario),
        Command::Compare(a) => Some(&a.run.scenario),
        Command::Check(a) => Some(&a.scenario),
        _ => None,
    }
    .cloned();
    let result = run_command(cli);
    match scenario_args {
        Some(a) => result.map_err(|e| crate::args::name_the_flag(e, &a, typed_disturb)),
        None => result,
    }
}

fn run_command(cli: Cli) -> CliResult {
    match cli.command {
        Command::Example => {
            out!("{}", ptbc_numerics::scenario::PAPER_EXAMPLE);
            Ok(ExitCode::SUCCESS)
        }
        Command::Check(args) => crate::check::check(args),
        Command::Simulate(args) => crate::simulate::simulate(args, cli.quiet),
        Command::Run(args) => crate::run::run(args, cli.quiet),
        Command::Clean(args) => crate::run::clean(args, cli.quiet),
        Command::Bench(args) => crate::bench::bench(args),
        Command::Plot(args) => crate::plot::plot_command(args, cli.quiet),
        Command::Compare(args) => crate::compare::compare(args, cli.quiet),
        Command::Sweep(args) => crate::sweep::sweep(args, cli.quiet),
        Command::Host(args) => host(args),
    }
}
