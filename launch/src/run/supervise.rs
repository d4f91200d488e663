//! Supervision of a running network: one loop that reads the coordinator's line protocol,
//! shows progress, forwards signals, and ends a coordinator that cannot end the run itself
//! ([`Watchdog`]) — from the coordinator's start until it is ready, and again until it ends.

use super::ending::{describe, forward};
use super::spawn::Launched;
use crate::report;
use anyhow::{Context, Result};
use ptbc_runtime::procfs;
use std::process::ExitStatus;
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, BufReader, Lines};
use tokio::process::ChildStdout;
use tokio::signal::unix::{Signal, SignalKind, signal};
use tokio::time::Interval;

/// How long a coordinator may outlive all its agents before it counts as hung: longer than
/// its own start-up timeout (60 s) and progress deadline, so it normally ends the run itself
/// and writes its summary first.
const ORPHANED_COORDINATOR_GRACE: Duration = Duration::from_secs(70);

/// What is supervised: the start-up ends with the coordinator's `ready`, the run with its exit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    Startup,
    Running,
}

/// Progress shown while the run goes on.
struct ProgressView {
    bar: report::Progress,
    /// The bar is drawn (a terminal); otherwise a log line every 2 s unless quiet.
    tty: bool,
    quiet: bool,
    total: usize,
    /// The coordinator's start.
    started: Instant,
    last_log: Instant,
}

impl ProgressView {
    fn update(&mut self, done: usize, t: f64) {
        self.bar.update(done, t);
        if !self.tty && !self.quiet && self.last_log.elapsed() >= Duration::from_secs(2) {
            self.last_log = Instant::now();
            let rate = done as f64 / self.started.elapsed().as_secs_f64().max(1e-9);
            tracing::info!(
                "t = {t:.6}  ({done}/{} grid points, {rate:.0} steps/s)",
                self.total
            );
        }
    }
}

pub struct Supervisor {
    lines: Lines<BufReader<ChildStdout>>,
    stdout_open: bool,
    sigint: Signal,
    sigterm: Signal,
    tick: Interval,
    pgid: i32,
    /// A coordinator that can no longer end the run itself is ended here.
    pub watchdog: Watchdog,
    /// The first signal the launcher got.
    pub launcher_signal: Option<i32>,
    /// The coordinator's last progress line: (grid points done, t).
    pub last_progress: Option<(usize, f64)>,
    view: Option<ProgressView>,
}

impl Supervisor {
    pub fn new(
        stdout: ChildStdout,
        pgid: i32,
        sigint: Signal,
        sigterm: Signal,
        progress_timeout: f64,
    ) -> Self {
        Self {
            lines: BufReader::new(stdout).lines(),
            stdout_open: true,
            sigint,
            sigterm,
            tick: tokio::time::interval(Duration::from_millis(250)),
            pgid,
            watchdog: Watchdog::new(Duration::from_secs_f64(progress_timeout.max(0.1))),
            launcher_signal: None,
            last_progress: None,
            view: None,
        }
    }

    /// The launcher's SIGINT and SIGTERM handlers, installed before anything is spawned.
    pub fn signals() -> Result<(Signal, Signal)> {
        Ok((
            signal(SignalKind::interrupt()).context("installing the SIGINT handler")?,
            signal(SignalKind::terminate()).context("installing the SIGTERM handler")?,
        ))
    }

    /// From now on progress lines move a bar (on a terminal) or are logged.
    pub fn show_progress(&mut self, tty: bool, quiet: bool, total: usize, started: Instant) {
        self.view = Some(ProgressView {
            bar: report::Progress::new(tty, total),
            tty,
            quiet,
            total,
            started,
            last_log: Instant::now(),
        });
    }

    /// The end of the progress display.
    pub fn finish_progress(&mut self) {
        if let Some(v) = &mut self.view {
            v.bar.finish();
        }
    }

    /// Supervises until the coordinator ends (`Some(status)`) or, in the start-up, says it is
    /// ready (`None`).
    pub async fn supervise(
        &mut self,
        l: &mut Launched,
        phase: Phase,
    ) -> Result<Option<ExitStatus>> {
        loop {
            tokio::select! {
                status = l.coordinator.wait() => {
                    return Ok(Some(status.context("waiting for the coordinator")?));
                }
                _ = self.tick.tick() => self.watchdog.check(l),
                line = self.lines.next_line(), if self.stdout_open => match line {
                    Ok(Some(line)) => {
                        self.watchdog.heard();
                        if self.on_line(&line) && phase == Phase::Startup {
                            return Ok(None);
                        }
                    }
                    _ => self.stdout_open = false,
                },
                _ = self.sigint.recv() => {
                    forward(l, self.pgid, libc::SIGINT, &mut self.launcher_signal);
                }
                _ = self.sigterm.recv() => {
                    forward(l, self.pgid, libc::SIGTERM, &mut self.launcher_signal);
                }
            }
        }
    }

    /// One line of the coordinator's protocol; true for `ready`.
    fn on_line(&mut self, line: &str) -> bool {
        if let Some(rest) = line.strip_prefix("progress ") {
            let f: Vec<&str> = rest.split_whitespace().collect();
            let done = f.first().and_then(|v| v.parse::<usize>().ok());
            let t = f.get(2).and_then(|v| v.parse::<f64>().ok());
            if let (Some(done), Some(t), Some(view)) = (done, t, &mut self.view) {
                view.update(done, t);
                self.last_progress = Some((done, t));
            }
        } else if let Some(r) = line.strip_prefix("ready ") {
            tracing::debug!(run = r, "coordinator ready");
            return true;
        }
        false
    }
}

/// Ends a coordinator that cannot end the run itself: one stopped with SIGSTOP (alive to
/// iceoryx2, so nothing else notices) that has said nothing for the progress timeout, or one
/// still there [`ORPHANED_COORDINATOR_GRACE`] after every agent has ended (they give up on a
/// coordinator that makes no progress). A traced process (a debugger) is left alone.
pub struct Watchdog {
    progress_timeout: Duration,
    last_heard: Instant,
    agents_ended: Option<Instant>,
    pub verdict: Option<String>,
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
        if procfs::state(pid) == Some('T') && quiet > self.progress_timeout {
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
