//! `ptbc run`: starts the coordinator and one process per agent, supervises them, forwards
//! Ctrl-C / SIGTERM, and makes sure no process and no iceoryx2 resource of the run outlives it.

use crate::cli::{BadInput, NetArgs, load_scenario, prepare_out_dir};
use crate::report;
use anyhow::{Context, Result, anyhow};
use ptbc_common::ipc::{self, PortCounts, RunId};
use ptbc_common::runtime;
use ptbc_common::{Clock, Summary};
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::process::{ExitCode, ExitStatus, Stdio};
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};
use tokio::signal::unix::{SignalKind, signal};

/// How long agents get to exit on their own after the coordinator has ended.
const AGENT_GRACE: Duration = Duration::from_secs(3);

fn sibling(name: &str) -> Result<PathBuf> {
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

/// Checks what this machine allows before anything is spawned.
fn check_limits(n_agents: usize, topo: &ipc::Topology) -> Result<()> {
    let need = ipc::estimate_fds(&PortCounts::coordinator(topo));
    ipc::ensure_fd_limit(need).map_err(|e| {
        BadInput(format!(
            "{n_agents} agents need about {need} open files in the coordinator: {e}"
        ))
    })?;
    let mut nproc = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes into the struct we own.
    let ok = unsafe { libc::getrlimit(libc::RLIMIT_NPROC, &mut nproc) } == 0;
    if ok && nproc.rlim_cur != libc::RLIM_INFINITY && (n_agents as u64 + 2) > nproc.rlim_cur {
        return Err(BadInput(format!(
            "{n_agents} agents need {} processes but RLIMIT_NPROC allows {}; raise it with `ulimit -u`",
            n_agents + 2,
            nproc.rlim_cur
        ))
        .into());
    }
    Ok(())
}

struct Launched {
    coordinator: Child,
    agents: Vec<Child>,
}

fn common_args(cmd: &mut Command, net: &NetArgs) {
    cmd.arg("--wait")
        .arg(&net.wait)
        .arg("--spin-us")
        .arg(net.spin_us.to_string());
}

pub fn run(net: NetArgs, quiet: bool) -> Result<ExitCode> {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("starting the supervisor runtime")?;
    rt.block_on(run_async(net, quiet))
}

async fn run_async(net: NetArgs, quiet: bool) -> Result<ExitCode> {
    let args = &net.run;
    let scenario = load_scenario(&args.scenario)?;
    let clock = Clock::new(&scenario).map_err(|e| BadInput(e.to_string()))?;
    runtime::wait_strategy(&net.wait, net.spin_us).map_err(BadInput)?;
    let topo = runtime::topology(&scenario, net.window).map_err(|e| BadInput(e.to_string()))?;
    check_limits(scenario.n_agents(), &topo)?;
    let out = prepare_out_dir(args.out.as_deref(), &scenario)?;
    let coordinator_exe = sibling("ptbc-coordinator")?;
    let agent_exe = sibling("ptbc-agent")?;
    let run = RunId::random();
    let n = scenario.n_agents();
    tracing::info!(%run, agents = n, steps = clock.steps(), out = %out.display(), "starting the network");

    let mut sigint = signal(SignalKind::interrupt()).context("installing the SIGINT handler")?;
    let mut sigterm = signal(SignalKind::terminate()).context("installing the SIGTERM handler")?;

    let mut cmd = Command::new(&coordinator_exe);
    cmd.arg("--run-id")
        .arg(run.to_string())
        .arg("--agents")
        .arg(n.to_string())
        .arg("--out")
        .arg(&out)
        .arg("--window")
        .arg(net.window.to_string())
        .arg("--progress-timeout")
        .arg(net.progress_timeout.to_string());
    if let Some(p) = &args.scenario.scenario {
        cmd.arg("--scenario").arg(p);
    }
    for d in &args.scenario.disturb {
        cmd.arg("--disturb").arg(d.to_string());
    }
    if args.scenario.no_disturbance {
        cmd.arg("--no-disturbance");
    }
    common_args(&mut cmd, &net);
    // Own process group: a terminal's Ctrl-C reaches only the launcher, which stops the run
    // in order (coordinator first) instead of every process dying at once.
    cmd.process_group(0)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .kill_on_drop(true);
    let started = Instant::now();
    let coordinator = cmd
        .spawn()
        .with_context(|| format!("starting {}", coordinator_exe.display()))?;
    let pgid = coordinator.id().unwrap_or(0) as i32;
    let mut launched = Launched {
        coordinator,
        agents: Vec::with_capacity(n),
    };
    for i in 0..n {
        let mut cmd = Command::new(&agent_exe);
        cmd.arg("--run-id")
            .arg(run.to_string())
            .arg("--agent")
            .arg((i + 1).to_string())
            .arg("--agents")
            .arg(n.to_string());
        common_args(&mut cmd, &net);
        cmd.process_group(pgid)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit())
            .kill_on_drop(true);
        match cmd.spawn() {
            Ok(child) => launched.agents.push(child),
            Err(e) => {
                terminate_all(&mut launched, pgid).await;
                let _ = cleanup(run);
                return Err(anyhow!(e).context(format!("starting agent {}", i + 1)));
            }
        }
    }

    let stdout = launched
        .coordinator
        .stdout
        .take()
        .ok_or_else(|| anyhow!("coordinator stdout not captured"))?;
    let mut lines = BufReader::new(stdout).lines();
    let tty = std::io::stderr().is_terminal() && !quiet && !args.json;
    let mut bar = report::Progress::new(tty, clock.len());
    let mut last_log = Instant::now();
    let mut launcher_signal: Option<i32> = None;
    let mut stdout_open = true;
    let coordinator_status: ExitStatus = loop {
        tokio::select! {
            status = launched.coordinator.wait() => break status.context("waiting for the coordinator")?,
            line = lines.next_line(), if stdout_open => match line {
                Ok(Some(l)) => {
                    if let Some(rest) = l.strip_prefix("progress ") {
                        let f: Vec<&str> = rest.split_whitespace().collect();
                        if let (Some(done), Some(t)) = (f.first().and_then(|v| v.parse::<usize>().ok()), f.get(2).and_then(|v| v.parse::<f64>().ok())) {
                            bar.update(done, t);
                            if !tty && !quiet && last_log.elapsed() >= Duration::from_secs(2) {
                                last_log = Instant::now();
                                let rate = done as f64 / started.elapsed().as_secs_f64().max(1e-9);
                                tracing::info!("t = {t:.6}  ({done}/{} grid points, {rate:.0} steps/s)", clock.len());
                            }
                        }
                    } else if let Some(r) = l.strip_prefix("ready ") {
                        tracing::debug!(run = r, "coordinator ready");
                    }
                }
                _ => stdout_open = false,
            },
            _ = sigint.recv() => forward(&mut launched, pgid, libc::SIGINT, &mut launcher_signal),
            _ = sigterm.recv() => forward(&mut launched, pgid, libc::SIGTERM, &mut launcher_signal),
        }
    };
    bar.finish();

    // Agents stop on the coordinator's final or abort entry, or notice its death themselves.
    let deadline = tokio::time::Instant::now() + AGENT_GRACE;
    let mut agent_failures = Vec::new();
    for (i, a) in launched.agents.iter_mut().enumerate() {
        match tokio::time::timeout_at(deadline, a.wait()).await {
            Ok(Ok(s)) if s.success() => {}
            Ok(Ok(s)) => {
                agent_failures.push(format!("agent {} exited with {}", i + 1, describe(s)))
            }
            Ok(Err(e)) => agent_failures.push(format!("agent {}: {e}", i + 1)),
            Err(_) => agent_failures.push(format!(
                "agent {} did not exit within {:?} and was killed",
                i + 1,
                AGENT_GRACE
            )),
        }
    }
    terminate_all(&mut launched, pgid).await;
    if let Err(e) = cleanup(run) {
        tracing::warn!("cleaning up run {run}: {e}");
    }

    if !args.no_plots {
        crate::plot::after_run(&out);
    }
    let summary = read_summary(&out);
    for f in &agent_failures {
        tracing::debug!("{f}");
    }
    if let Some(s) = &summary {
        if args.json {
            println!("{}", serde_json::to_string_pretty(s).unwrap_or_default());
        } else if !quiet {
            print!("{}", report::summary_text(s, &out));
        }
    }
    if let Some(sig) = launcher_signal {
        eprintln!(
            "ptbc run: interrupted by signal {sig}; results so far are in {}",
            out.display()
        );
        return Ok(ExitCode::from((128 + sig) as u8));
    }
    if coordinator_status.success() {
        return Ok(ExitCode::SUCCESS);
    }
    let why = match (&summary, coordinator_status.code()) {
        (Some(s), Some(_)) => s.reason.clone().unwrap_or_else(|| "the run failed".into()),
        (_, None) => format!(
            "the coordinator was killed ({}); the agents stopped on their own. Results gathered so far are in {} (no summary.json)",
            describe(coordinator_status),
            out.display()
        ),
        (None, Some(c)) => format!("the coordinator exited with code {c} before writing a summary"),
    };
    eprintln!("ptbc run: error: {why}");
    Ok(ExitCode::from(match coordinator_status.code() {
        Some(2) => 2,
        _ => 1,
    }))
}

fn describe(s: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (s.code(), s.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(sig)) => format!("signal {sig}"),
        _ => "unknown status".into(),
    }
}

/// First signal: passed on to the coordinator, which stops the run in order. Second: kill all.
fn forward(l: &mut Launched, pgid: i32, sig: i32, seen: &mut Option<i32>) {
    if seen.is_some() {
        // SAFETY: plain syscall on a process group we created.
        unsafe { libc::killpg(pgid, libc::SIGKILL) };
        return;
    }
    *seen = Some(sig);
    if let Some(pid) = l.coordinator.id() {
        // SAFETY: plain syscall on our child.
        unsafe { libc::kill(pid as i32, sig) };
    }
}

async fn terminate_all(l: &mut Launched, pgid: i32) {
    if pgid > 0 {
        // SAFETY: the group holds only processes this launcher started.
        unsafe { libc::killpg(pgid, libc::SIGKILL) };
    }
    let _ = l.coordinator.wait().await;
    for a in &mut l.agents {
        let _ = a.wait().await;
    }
}

/// How long the end of a run waits for outside readers (examples/python/live_metrics.py,
/// `iox2`) to leave: while one is attached the run's files cannot be removed, and if it left
/// after the removal it would leave iceoryx2's management segment of the run behind.
const READER_GRACE: Duration = Duration::from_secs(2);

fn cleanup(run: RunId) -> Result<()> {
    let _ = ipc::cleanup_dead_nodes(run);
    let deadline = Instant::now() + READER_GRACE;
    loop {
        match ipc::remove_run_resources(run) {
            Err(ipc::CleanupError::RunAlive { .. }) if Instant::now() < deadline => {
                std::thread::sleep(Duration::from_millis(20));
            }
            r => return r.map(|_| ()).map_err(|e| anyhow!(e)),
        }
    }
}

fn read_summary(out: &Path) -> Option<Summary> {
    let text = std::fs::read_to_string(out.join("summary.json")).ok()?;
    serde_json::from_str(&text).ok()
}
