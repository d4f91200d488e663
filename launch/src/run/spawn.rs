//! Starting the run's processes: the coordinator (its own process group, a parent-death
//! signal, the resolved scenario on its stdin, its stdout piped for the line protocol) and,
//! once it is ready, one process per agent in the same group.

use super::ending::terminate_all;
use crate::args::NetArgs;
use anyhow::{Context, Result, anyhow};
use ptbc_runtime::ipc::RunId;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use tokio::io::AsyncWriteExt;
use tokio::process::{Child, ChildStdout, Command};

pub fn sibling(name: &str) -> Result<PathBuf> {
    let exe = std::env::current_exe().context("locating the ptbc executable")?;
    let dir = exe
        .parent()
        .ok_or_else(|| anyhow!("the ptbc executable has no parent directory"))?;
    let path = dir.join(name);
    if !path.is_file() {
        return Err(anyhow!(
            "{} not found next to {}: build all binaries with `cargo build --release --workspace`",
            name,
            exe.display()
        ));
    }
    Ok(path)
}

/// The run's processes.
pub struct Launched {
    pub coordinator: Child,
    pub agents: Vec<Child>,
    /// The 1-based number of each agent in `agents`.
    pub numbers: Vec<usize>,
    /// The link to the other hosts (`ptbc-host link`) of a run with `--hosts`.
    pub link: Option<Child>,
}

/// Makes a child die with the launcher: if `ptbc run` is killed (even with SIGKILL), the
/// coordinator gets SIGTERM and stops the run in order instead of running on unsupervised.
fn stop_with_launcher(cmd: &mut Command) {
    use rustix::process::{Signal, getpid, getppid, kill_process, set_parent_process_death_signal};
    let launcher = getpid();
    // SAFETY: between fork and exec only async-signal-safe calls (prctl, getppid, getpid, kill).
    unsafe {
        cmd.pre_exec(move || {
            set_parent_process_death_signal(Some(Signal::TERM)).map_err(std::io::Error::from)?;
            // The launcher may have died between fork and prctl.
            if getppid() != Some(launcher) {
                let _ = kill_process(getpid(), Signal::TERM);
            }
            Ok(())
        });
    }
}

/// The executables of the run's processes, next to `ptbc`.
pub struct Executables {
    pub coordinator: PathBuf,
    pub agent: PathBuf,
}

impl Executables {
    pub fn find() -> Result<Self> {
        Ok(Self {
            coordinator: sibling("ptbc-coordinator")?,
            agent: sibling("ptbc-agent")?,
        })
    }
}

/// The coordinator, started.
pub struct Started {
    pub launched: Launched,
    /// Its stdout: the line protocol (`ready`, `progress`, `done`).
    pub stdout: ChildStdout,
    /// The run's process group (the coordinator's pid).
    pub pgid: i32,
}

/// Starts the coordinator of run `run` with the scenario `resolved`
/// ([`ptbc_runtime::bootstrap::ResolvedScenario`]) on its stdin.
pub fn spawn_coordinator(
    exe: &Path,
    run: RunId,
    n: usize,
    out: &Path,
    net: &NetArgs,
    resolved: Vec<u8>,
) -> Result<Started> {
    let mut cmd = Command::new(exe);
    cmd.arg("--run-id")
        .arg(run.to_string())
        .arg("--agents")
        .arg(n.to_string())
        .arg("--out")
        .arg(out)
        .arg("--window")
        .arg(net.window.to_string())
        .arg("--progress-timeout")
        .arg(net.progress_timeout.to_string())
        .arg("--startup-timeout")
        .arg(net.startup_timeout.to_string())
        .arg("--resolved-stdin")
        .arg("--launched")
        .args(net.wait.to_args());
    if let Some(pace) = net.pace {
        cmd.arg("--pace").arg(pace.to_string());
    }
    if net.run.mcap {
        cmd.arg("--mcap");
    }
    if let Some(addr) = net.foxglove {
        cmd.arg("--foxglove").arg(addr.to_string());
    }
    if net.wait_for_readers > 0 {
        cmd.arg("--wait-for-readers")
            .arg(net.wait_for_readers.to_string());
    }
    stop_with_launcher(&mut cmd);
    // Own process group: a terminal's Ctrl-C reaches only the launcher, which stops the run
    // in order (coordinator first) instead of every process dying at once.
    cmd.process_group(0)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .kill_on_drop(true);
    let mut coordinator = cmd
        .spawn()
        .with_context(|| format!("starting {}", exe.display()))?;
    let pgid = coordinator.id().unwrap_or(0) as i32;
    let stdin = coordinator.stdin.take();
    let stdout = coordinator.stdout.take();
    let launched = Launched {
        coordinator,
        agents: Vec::with_capacity(n),
        numbers: Vec::with_capacity(n),
        link: None,
    };
    let stdout = stdout.ok_or_else(|| anyhow!("coordinator stdout not captured"))?;
    let mut stdin = stdin.ok_or_else(|| anyhow!("coordinator stdin not captured"))?;
    // A task of its own: a large scenario fills the pipe, and a coordinator that never reads
    // it (stopped, dead) must not hold up the supervision. Closing stdin ends the hand-over.
    tokio::spawn(async move {
        if let Err(e) = stdin.write_all(&resolved).await {
            tracing::debug!("handing the scenario to the coordinator: {e}");
        }
    });
    Ok(Started {
        launched,
        stdout,
        pgid,
    })
}

/// Starts the agents `ids` (0-based; all of 0..n without `--hosts`) of the run's n in the
/// coordinator's process group; on failure, ends the whole run.
pub async fn spawn_agents(
    l: &mut Launched,
    exe: &Path,
    run: RunId,
    (n, ids): (usize, &[usize]),
    pgid: i32,
    net: &NetArgs,
) -> Result<()> {
    for &i in ids {
        let mut cmd = Command::new(exe);
        cmd.arg("--run-id")
            .arg(run.to_string())
            .arg("--agent")
            .arg((i + 1).to_string())
            .arg("--agents")
            .arg(n.to_string())
            .arg("--coordinator-pid")
            .arg(pgid.to_string())
            .arg("--launched")
            .args(net.wait.to_args());
        // No parent-death signal here: should the launcher die, the coordinator (which gets
        // one) stops the agents in order; a signal of their own would make them abort first
        // and the run would read "failed" instead of "interrupted".
        in_run_group(&mut cmd, pgid);
        match cmd.spawn() {
            Ok(child) => {
                l.agents.push(child);
                l.numbers.push(i + 1);
            }
            Err(e) => {
                terminate_all(l, pgid).await;
                let _ = super::ending::cleanup(run);
                return Err(anyhow!(e).context(format!("starting agent {}", i + 1)));
            }
        }
    }
    Ok(())
}

/// Starts `ptbc-host link` (the launcher's end of a run across hosts) in the run's process
/// group; it stands in for the remote agents. The secret reaches it through the environment
/// or the hosts file, never the command line.
pub fn spawn_link(
    l: &mut Launched,
    exe: &Path,
    run: RunId,
    n: usize,
    hosts: &Path,
    pgid: i32,
    net: &NetArgs,
) -> Result<()> {
    let mut cmd = Command::new(exe);
    cmd.arg("link")
        .arg("--run-id")
        .arg(run.to_string())
        .arg("--hosts")
        .arg(hosts)
        .arg("--agents")
        .arg(n.to_string())
        .arg("--startup-timeout")
        .arg(net.startup_timeout.to_string())
        .args(net.wait.to_args());
    in_run_group(&mut cmd, pgid);
    let child = cmd
        .spawn()
        .with_context(|| format!("starting {}", exe.display()))?;
    l.link = Some(child);
    Ok(())
}

/// A process of the run beside the coordinator: in its group, no stdin or stdout, stderr to
/// the launcher's.
fn in_run_group(cmd: &mut Command, pgid: i32) {
    cmd.process_group(pgid)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .kill_on_drop(true);
}
