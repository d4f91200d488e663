//! `ptbc-host`: `daemon` is `ptbc host` (one per machine); `link` is the launcher's end of a
//! run across hosts, started by `ptbc run --hosts FILE`.

use anyhow::Context;
use clap::{Parser, Subcommand};
use ptbc_bridge::{daemon, launcher_side};
use ptbc_runtime::hosts;
use ptbc_runtime::ipc::RunId;
use ptbc_runtime::wait_args::WaitArgs;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

#[derive(Debug, Parser)]
#[command(name = "ptbc-host", version, about = "ptbc across hosts over Zenoh")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Serve runs on this machine (what `ptbc host` runs).
    Daemon(DaemonCli),
    /// The launcher's end of run RUN (started by `ptbc run --hosts`).
    Link(LinkCli),
}

#[derive(Debug, clap::Args)]
struct DaemonCli {
    /// Zenoh endpoint to listen on (repeatable).
    #[arg(long, default_value = "tcp/0.0.0.0:7447")]
    listen: Vec<String>,
    /// This host's name in hosts files (default: the machine's host name).
    #[arg(long)]
    name: Option<String>,
    /// File holding the shared secret (else $PTBC_HOST_SECRET).
    #[arg(long)]
    secret_file: Option<PathBuf>,
}

#[derive(Debug, clap::Args)]
struct LinkCli {
    #[arg(long)]
    run_id: RunId,
    #[arg(long)]
    hosts: PathBuf,
    #[arg(long)]
    agents: usize,
    #[arg(long, default_value_t = 60.0)]
    startup_timeout: f64,
    /// Seconds of silence after which a host counts as lost.
    #[arg(long, default_value_t = 2.0)]
    link_timeout: f64,
    /// Seconds a host has to answer the start request.
    #[arg(long, default_value_t = 5.0)]
    answer_timeout: f64,
    #[command(flatten)]
    wait: WaitArgs,
}

fn secs(s: f64, flag: &str) -> anyhow::Result<Duration> {
    Duration::try_from_secs_f64(s)
        .map_err(|_| anyhow::anyhow!("--{flag} {s}: not a duration in seconds"))
}

fn main() -> ExitCode {
    ptbc_runtime::bootstrap::init_logging("warn");
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { 2 } else { 0 });
        }
    };
    ptbc_runtime::signals::install();
    let result = match cli.command {
        Cmd::Daemon(a) => run_daemon(a),
        Cmd::Link(a) => run_link(a),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("ptbc-host: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run_daemon(a: DaemonCli) -> anyhow::Result<ExitCode> {
    let secret = match hosts::read_secret(a.secret_file.as_deref()) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("ptbc host: {e}");
            return Ok(ExitCode::from(2));
        }
    };
    let name = match a.name {
        Some(n) => n,
        None => rustix::system::uname()
            .nodename()
            .to_string_lossy()
            .into_owned(),
    };
    let exe = std::env::current_exe().context("locating ptbc-host")?;
    let agent_exe = exe
        .parent()
        .map(|d| d.join("ptbc-agent"))
        .filter(|p| p.is_file())
        .context("ptbc-agent not found next to ptbc-host")?;
    daemon::serve(daemon::DaemonArgs {
        name,
        listen: a.listen,
        secret,
        agent_exe,
    })?;
    Ok(ExitCode::SUCCESS)
}

fn run_link(a: LinkCli) -> anyhow::Result<ExitCode> {
    let args = launcher_side::LinkArgs {
        run: a.run_id,
        hosts: a.hosts,
        n_agents: a.agents,
        wait: a.wait,
        startup_timeout: secs(a.startup_timeout, "startup-timeout")?,
        link_timeout: secs(a.link_timeout, "link-timeout")?,
        answer_timeout: secs(a.answer_timeout, "answer-timeout")?,
    };
    match launcher_side::run(&args) {
        Ok(()) => Ok(ExitCode::SUCCESS),
        // Already said on stderr, naming the host.
        Err(_) => Ok(ExitCode::FAILURE),
    }
}
