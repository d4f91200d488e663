//! `ptbc run`: starts the coordinator and one process per agent, supervises them, forwards
//! Ctrl-C / SIGTERM, and makes sure no process and no iceoryx2 resource of the run outlives it.

use crate::args::{NetArgs, Results, prepare_out_dir};
use crate::error::BadInput;
use crate::report;
use anyhow::{Context, Result, anyhow};
use ptbc_numerics::{Clock, Summary};
use ptbc_runtime::bootstrap;
use ptbc_runtime::ipc::{self, RunId};
use std::io::IsTerminal;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{ExitCode, ExitStatus, Stdio};
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, BufReader};
use tokio::process::{Child, Command};
use tokio::signal::unix::{SignalKind, signal};

/// How long agents get to exit on their own after the coordinator has ended.
const AGENT_GRACE: Duration = Duration::from_secs(3);

/// How long a coordinator may outlive all its agents before it counts as hung: longer than
/// its own start-up timeout (60 s) and progress deadline, so it normally ends the run itself
/// and writes its summary first.
const ORPHANED_COORDINATOR_GRACE: Duration = Duration::from_secs(70);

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

/// Makes a child die with the launcher: if `ptbc run` is killed (even with SIGKILL), the
/// coordinator gets SIGTERM and stops the run in order instead of running on unsupervised.
fn stop_with_launcher(cmd: &mut Command) {
    let launcher = std::process::id() as libc::pid_t;
    // SAFETY: between fork and exec only async-signal-safe calls (prctl, getppid, raise).
    unsafe {
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM as libc::c_ulong) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The launcher may have died between fork and prctl.
            if libc::getppid() != launcher {
                libc::raise(libc::SIGTERM);
            }
            Ok(())
        });
    }
}

async fn run_async(net: NetArgs, quiet: bool) -> Result<ExitCode> {
    let args = &net.run;
    let (file, origin) = bootstrap::read_scenario(
        args.scenario.scenario.as_deref(),
        args.scenario.no_disturbance,
        &args.scenario.disturb,
    )?;
    // Limits that depend on N only come before validation, whose spectra cost O(N³): a huge N
    // is refused at once, and nothing is spawned or written for a network that cannot run.
    bootstrap::check_network_limits(file.network.agents).map_err(BadInput)?;
    let scenario = bootstrap::validate_scenario(file, origin)?;
    let clock = Clock::new(&scenario).map_err(|e| BadInput(e.to_string()))?;
    bootstrap::wait_strategy(&net.wait, net.spin_us).map_err(BadInput)?;
    bootstrap::topology(&scenario, net.window).map_err(|e| BadInput(e.to_string()))?;
    let out = prepare_out_dir(args, Results::Run(&scenario))?;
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
    stop_with_launcher(&mut cmd);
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
    let stdout = launched
        .coordinator
        .stdout
        .take()
        .ok_or_else(|| anyhow!("coordinator stdout not captured"))?;
    let mut lines = BufReader::new(stdout).lines();
    let mut launcher_signal: Option<i32> = None;
    let mut stdout_open = true;
    // A coordinator that can no longer end the run itself is ended here (see `Watchdog`).
    let mut watchdog = Watchdog::new(Duration::from_secs_f64(net.progress_timeout.max(0.1)));
    let mut tick = tokio::time::interval(Duration::from_millis(250));

    // Agents start once the coordinator's services exist ("ready"): their connect timeout then
    // covers the handshake alone, not the coordinator's set-up, which takes seconds for a
    // large N on a loaded machine. A coordinator that fails its set-up ends the run before any
    // agent is started.
    let mut ended_early: Option<ExitStatus> = None;
    loop {
        tokio::select! {
            status = launched.coordinator.wait() => {
                ended_early = Some(status.context("waiting for the coordinator")?);
                break;
            }
            _ = tick.tick() => watchdog.check(&mut launched),
            line = lines.next_line(), if stdout_open => match line {
                Ok(Some(l)) => {
                    watchdog.heard();
                    if let Some(r) = l.strip_prefix("ready ") {
                        tracing::debug!(run = r, "coordinator ready");
                        break;
                    }
                }
                _ => stdout_open = false,
            },
            _ = sigint.recv() => forward(&mut launched, pgid, libc::SIGINT, &mut launcher_signal),
            _ = sigterm.recv() => forward(&mut launched, pgid, libc::SIGTERM, &mut launcher_signal),
        }
    }
    for i in 0..n {
        if ended_early.is_some() || launcher_signal.is_some() {
            break;
        }
        let mut cmd = Command::new(&agent_exe);
        cmd.arg("--run-id")
            .arg(run.to_string())
            .arg("--agent")
            .arg((i + 1).to_string())
            .arg("--agents")
            .arg(n.to_string())
            .arg("--coordinator-pid")
            .arg(pgid.to_string());
        common_args(&mut cmd, &net);
        // No parent-death signal here: should the launcher die, the coordinator (which gets
        // one) stops the agents in order; a signal of their own would make them abort first
        // and the run would read "failed" instead of "interrupted".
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

    let tty = std::io::stderr().is_terminal() && !quiet && !args.json;
    let mut bar = report::Progress::new(tty, clock.len());
    let mut last_log = Instant::now();
    let mut last_progress: Option<(usize, f64)> = None;
    let coordinator_status: ExitStatus = if let Some(s) = ended_early {
        s
    } else {
        loop {
            tokio::select! {
                status = launched.coordinator.wait() => break status.context("waiting for the coordinator")?,
                _ = tick.tick() => watchdog.check(&mut launched),
                line = lines.next_line(), if stdout_open => match line {
                    Ok(Some(l)) => {
                        watchdog.heard();
                        if let Some(rest) = l.strip_prefix("progress ") {
                            let f: Vec<&str> = rest.split_whitespace().collect();
                            if let (Some(done), Some(t)) = (f.first().and_then(|v| v.parse::<usize>().ok()), f.get(2).and_then(|v| v.parse::<f64>().ok())) {
                                bar.update(done, t);
                                last_progress = Some((done, t));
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
        }
    };
    bar.finish();

    let agents = wait_for_agents(&mut launched).await;
    terminate_all(&mut launched, pgid).await;
    if let Err(e) = cleanup(run) {
        tracing::warn!("cleaning up run {run}: {e}");
    }

    if !args.no_plots {
        crate::plot::after_run(&out);
    }
    let summary = read_summary(&out);
    if coordinator_status.success() {
        for f in &agents.failures {
            tracing::warn!("{f}");
        }
    } else {
        for f in &agents.failures {
            tracing::debug!("{f}");
        }
    }
    if let Some(s) = &summary {
        if args.json {
            println!("{}", serde_json::to_string_pretty(s).unwrap_or_default());
        } else {
            print!("{}", report::summary_text(s, &out, quiet));
        }
    }
    if let Some(sig) = launcher_signal {
        eprintln!(
            "ptbc run: interrupted by signal {sig}; results so far are in {}",
            out.display()
        );
        return Ok(ExitCode::from((128 + sig).clamp(0, 255) as u8));
    }
    if coordinator_status.success() {
        return Ok(ExitCode::SUCCESS);
    }
    let why = match (&summary, coordinator_status.code()) {
        (Some(s), Some(_)) => s.reason.clone().unwrap_or_else(|| "the run failed".into()),
        (_, None) if watchdog.verdict.is_some() => format!(
            "{}, so ptbc run killed it{}; {}. Results gathered up to then are in {} \
             (metrics.csv, trajectory.csv; no summary.json)",
            watchdog.verdict.as_deref().unwrap_or_default(),
            last_progress.map_or_else(String::new, |(done, t)| format!(
                " after {done} of {} grid points (t = {t})",
                clock.len()
            )),
            agents.describe(),
            out.display()
        ),
        (_, None) => format!(
            "the coordinator died ({}){}; {}. Results gathered up to then are in {} \
             (metrics.csv, trajectory.csv; no summary.json)",
            describe(coordinator_status),
            last_progress.map_or_else(String::new, |(done, t)| format!(
                " after {done} of {} grid points (t = {t})",
                clock.len()
            )),
            agents.describe(),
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

/// Ends a coordinator that cannot end the run itself: one stopped with SIGSTOP (alive to
/// iceoryx2, so nothing else notices) that has said nothing for the progress timeout, or one
/// still there [`ORPHANED_COORDINATOR_GRACE`] after every agent has ended (they give up on a
/// coordinator that makes no progress). A traced process (a debugger) is left alone.
struct Watchdog {
    progress_timeout: Duration,
    last_heard: Instant,
    agents_ended: Option<Instant>,
    verdict: Option<String>,
}

impl Watchdog {
    fn new(progress_timeout: Duration) -> Self {
        Self {
            progress_timeout,
            last_heard: Instant::now(),
            agents_ended: None,
            verdict: None,
        }
    }

    fn heard(&mut self) {
        self.last_heard = Instant::now();
    }

    fn check(&mut self, l: &mut Launched) {
        if self.verdict.is_some() {
            return;
        }
        let Some(pid) = l.coordinator.id() else {
            return;
        };
        let quiet = self.last_heard.elapsed();
        if process_state(pid) == Some('T') && quiet > self.progress_timeout {
            self.verdict = Some(format!(
                "the coordinator (pid {pid}) is stopped (SIGSTOP) and said nothing for {:.1} s",
                quiet.as_secs_f64()
            ));
        } else if !l.agents.is_empty()
            && l.agents
                .iter_mut()
                .all(|a| matches!(a.try_wait(), Ok(Some(_))))
        {
            let since = *self.agents_ended.get_or_insert_with(Instant::now);
            if since.elapsed() > ORPHANED_COORDINATOR_GRACE {
                let mut ends: Vec<String> = l
                    .agents
                    .iter_mut()
                    .filter_map(|a| a.try_wait().ok().flatten().map(describe))
                    .collect();
                ends.sort();
                ends.dedup();
                self.verdict = Some(format!(
                    "the coordinator (pid {pid}) was still there {:.1} s after every agent had \
                     ended ({})",
                    since.elapsed().as_secs_f64(),
                    ends.join(", ")
                ));
            }
        }
        if self.verdict.is_some() {
            // SAFETY: plain syscall on our own child; SIGKILL also ends a stopped process.
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
        }
    }
}

/// How the agents ended after the coordinator did.
struct AgentsEnded {
    n: usize,
    /// Agents that exited by themselves, and the latest time one of them was seen gone.
    on_their_own: usize,
    within: Duration,
    /// Agents the launcher had to kill (stopped, or still running after the grace period).
    killed: Vec<usize>,
    failures: Vec<String>,
}

impl AgentsEnded {
    fn describe(&self) -> String {
        if self.killed.is_empty() {
            format!(
                "all {} agents stopped on their own within {:.2} s",
                self.n,
                self.within.as_secs_f64()
            )
        } else {
            let ids: Vec<String> = self.killed.iter().map(usize::to_string).collect();
            format!(
                "{} of {} agents stopped on their own; agent(s) {} did not and were killed",
                self.on_their_own,
                self.n,
                ids.join(", ")
            )
        }
    }
}

/// Process state letter from /proc (R, S, D, T, t, Z, ...).
fn process_state(pid: u32) -> Option<char> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // The command name is in parentheses and may contain spaces: the state follows the last ')'.
    stat.rsplit_once(')')?.1.trim_start().chars().next()
}

/// Agents stop on the coordinator's final or abort entry, or notice its death themselves; a
/// stopped (SIGSTOP) agent never can, so it is killed at once instead of after the grace.
async fn wait_for_agents(l: &mut Launched) -> AgentsEnded {
    let start = Instant::now();
    let mut ended = AgentsEnded {
        n: l.agents.len(),
        on_their_own: 0,
        within: Duration::ZERO,
        killed: Vec::new(),
        failures: Vec::new(),
    };
    for (i, a) in l.agents.iter_mut().enumerate() {
        if let Some(pid) = a.id()
            && matches!(process_state(pid), Some('T' | 't'))
        {
            // SAFETY: plain syscall on our own child.
            unsafe { libc::kill(pid as i32, libc::SIGKILL) };
            ended.killed.push(i + 1);
            ended.failures.push(format!(
                "agent {} was stopped (SIGSTOP) and was killed",
                i + 1
            ));
        }
    }
    let deadline = tokio::time::Instant::now() + AGENT_GRACE;
    for (i, a) in l.agents.iter_mut().enumerate() {
        if ended.killed.contains(&(i + 1)) {
            let _ = a.wait().await;
            continue;
        }
        match tokio::time::timeout_at(deadline, a.wait()).await {
            Ok(Ok(s)) => {
                ended.on_their_own += 1;
                ended.within = start.elapsed();
                if !s.success() {
                    ended
                        .failures
                        .push(format!("agent {} exited with {}", i + 1, describe(s)));
                }
            }
            Ok(Err(e)) => ended.failures.push(format!("agent {}: {e}", i + 1)),
            Err(_) => {
                ended.killed.push(i + 1);
                ended.failures.push(format!(
                    "agent {} did not exit within {:?} and was killed",
                    i + 1,
                    AGENT_GRACE
                ));
            }
        }
    }
    ended
}

fn describe(s: ExitStatus) -> String {
    let name = |sig: i32| match sig {
        libc::SIGKILL => " (SIGKILL)",
        libc::SIGTERM => " (SIGTERM)",
        libc::SIGINT => " (SIGINT)",
        libc::SIGSEGV => " (SIGSEGV)",
        libc::SIGABRT => " (SIGABRT)",
        libc::SIGBUS => " (SIGBUS)",
        _ => "",
    };
    match (s.code(), s.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(sig)) => format!("killed by signal {sig}{}", name(sig)),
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

/// `ptbc clean`: what dead runs left in /dev/shm and the iceoryx2 root.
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
    let runs = ipc::list_runs().context("listing ptbc runs under /dev/shm and /tmp/iceoryx2")?;
    let stale = ipc::list_stale_runs(grace).context("inspecting ptbc runs")?;
    let mut removed = Vec::new();
    if args.dry_run {
        for &run in &stale {
            let files = ipc::list_run_files(run).map_err(|e| anyhow!(e))?;
            println!("run {run}: would remove {} files", files.len());
            if !quiet {
                for f in files {
                    println!("  {}", f.display());
                }
            }
        }
    } else {
        removed = ipc::clean_stale(grace).context("removing stale runs")?;
        for (run, report) in &removed {
            println!(
                "run {run}: removed {} files and {} folders ({} dead nodes cleaned up)",
                report.removed_files, report.removed_dirs, report.dead_nodes_cleaned
            );
        }
    }
    if !quiet {
        for run in &runs {
            let done = stale.contains(run) || removed.iter().any(|(r, _)| r == run);
            if !done {
                println!(
                    "run {run}: live or younger than {} s, left alone",
                    args.grace
                );
            }
        }
        if runs.is_empty() {
            println!("nothing to clean");
        }
    }
    Ok(ExitCode::SUCCESS)
}
