//! Supervision of a running network: one loop that reads the coordinator's line protocol,
//! shows progress, forwards signals, and ends a coordinator that cannot end the run itself
//! ([`Watchdog`]) — from the coordinator's start until it is ready, and again until it ends.
//!
//! The run never waits for this loop: the coordinator drops a line it cannot write at once
//! (`ptbc_coordinator::launcher`), so a launcher that is stopped (SIGSTOP, Ctrl-Z) or starved
//! only misses progress lines; once it runs again it says how long it was away.

use super::ending::{describe, forward, signal_process};
use super::spawn::Launched;
use crate::report;
use anyhow::{Context, Result};
use ptbc_runtime::procfs;
use std::process::ExitStatus;
use std::time::{Duration, Instant};
use tokio::io::{AsyncBufReadExt, BufReader, Lines};
use tokio::process::ChildStdout;
use tokio::signal::unix::{Signal, SignalKind, signal};
use tokio::time::{Interval, MissedTickBehavior};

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

/// A gap between two ticks longer than this means the launcher itself was not running.
const AWAY: Duration = Duration::from_secs(1);

/// The launcher's signal handlers.
pub struct Signals {
    pub int: Signal,
    pub term: Signal,
    /// SIGCONT: the launcher was stopped and goes on.
    pub cont: Signal,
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
    signals: Signals,
    tick: Interval,
    last_tick: Instant,
    /// The gap before the latest tick.
    last_gap: Duration,
    pgid: i32,
    /// A coordinator that can no longer end the run itself is ended here.
    pub watchdog: Watchdog,
    /// The first signal the launcher got.
    pub launcher_signal: Option<i32>,
    /// The coordinator's last progress line: (grid points done, t).
    pub last_progress: Option<(usize, f64)>,
    /// The reason of its `failed` line.
    pub coordinator_reason: Option<String>,
    view: Option<ProgressView>,
}

impl Supervisor {
    pub fn new(
        stdout: ChildStdout,
        pgid: i32,
        signals: Signals,
        progress_timeout: f64,
        startup_timeout: f64,
    ) -> Self {
        let mut tick = tokio::time::interval(Duration::from_millis(250));
        // After a stop, one tick, not a burst of the missed ones.
        tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
        Self {
            lines: BufReader::new(stdout).lines(),
            stdout_open: true,
            signals,
            tick,
            last_tick: Instant::now(),
            last_gap: Duration::ZERO,
            pgid,
            watchdog: Watchdog::new(
                Duration::from_secs_f64(progress_timeout.max(0.1)),
                Duration::from_secs_f64(startup_timeout.max(0.1)),
            ),
            launcher_signal: None,
            last_progress: None,
            coordinator_reason: None,
            view: None,
        }
    }

    /// The launcher's signal handlers, installed before anything is spawned.
    pub fn signals() -> Result<Signals> {
        Ok(Signals {
            int: signal(SignalKind::interrupt()).context("installing the SIGINT handler")?,
            term: signal(SignalKind::terminate()).context("installing the SIGTERM handler")?,
            cont: signal(SignalKind::from_raw(rustix::process::Signal::CONT.as_raw()))
                .context("installing the SIGCONT handler")?,
        })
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
                    self.resumed_meanwhile().await;
                    return Ok(Some(status.context("waiting for the coordinator")?));
                }
                _ = self.tick.tick() => self.on_tick(l),
                line = self.lines.next_line(), if self.stdout_open => match line {
                    Ok(Some(line)) => {
                        self.watchdog.heard();
                        if self.on_line(&line) && phase == Phase::Startup {
                            self.watchdog.ready();
                            return Ok(None);
                        }
                    }
                    _ => self.stdout_open = false,
                },
                _ = self.signals.int.recv() => {
                    forward(l, self.pgid, rustix::process::Signal::INT, &mut self.launcher_signal);
                }
                _ = self.signals.term.recv() => {
                    forward(l, self.pgid, rustix::process::Signal::TERM, &mut self.launcher_signal);
                }
                _ = self.signals.cont.recv() => self.on_resumed(),
            }
        }
    }

    /// The lines the coordinator wrote before it ended (its `failed` reason among them).
    pub async fn drain_lines(&mut self) {
        let deadline = tokio::time::Instant::now() + Duration::from_millis(500);
        while self.stdout_open {
            match tokio::time::timeout_at(deadline, self.lines.next_line()).await {
                Ok(Ok(Some(line))) => {
                    self.on_line(&line);
                }
                _ => self.stdout_open = false,
            }
        }
    }

    fn on_tick(&mut self, l: &mut Launched) {
        self.last_gap = self.last_tick.elapsed();
        self.last_tick = Instant::now();
        if self.last_gap > AWAY {
            // This process was not running (stopped, or starved): what the coordinator said
            // meanwhile is still to be read, so judge it only from the next tick on.
            self.watchdog.heard();
            return;
        }
        self.watchdog.check(l);
    }

    /// A coordinator that ended while this process was stopped is seen in the same wake-up as
    /// the SIGCONT, and `select!` may take either first: when the ticks show a gap, the SIGCONT
    /// (if that is what it was) is taken here, so the stop is reported either way.
    async fn resumed_meanwhile(&mut self) {
        // A tick may have come first after the stop: its gap counts too.
        if self.last_tick.elapsed().max(self.last_gap) <= AWAY {
            return;
        }
        let cont = tokio::time::timeout(Duration::from_millis(200), self.signals.cont.recv());
        if let Ok(Some(())) = cont.await {
            self.on_resumed();
        }
    }

    /// SIGCONT: the launcher was stopped; the run went on without it.
    fn on_resumed(&mut self) {
        let away = self.last_tick.elapsed().max(self.last_gap);
        self.watchdog.heard();
        tracing::warn!(
            "ptbc run was stopped for {:.1} s and goes on (SIGCONT); the run did not wait for it{}",
            away.as_secs_f64(),
            self.last_progress
                .map_or_else(String::new, |(done, t)| format!(
                    " (last progress seen: {done} grid points, t = {t})"
                ))
        );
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
        } else if let Some(r) = line.strip_prefix("failed ") {
            self.coordinator_reason = Some(r.to_owned());
        }
        false
    }
}

/// Ends a coordinator that cannot end the run itself: one that is not ready within the
/// start-up timeout, one stopped with SIGSTOP (alive to iceoryx2, so nothing else notices)
/// that has said nothing for the progress timeout, or one still there
/// [`ORPHANED_COORDINATOR_GRACE`] after every agent has ended (they give up on a coordinator
/// that makes no progress). A traced process (a debugger) is left alone.
pub struct Watchdog {
    progress_timeout: Duration,
    /// Until the coordinator is ready: when it started, and how long it may take.
    startup: Option<(Instant, Duration)>,
    last_heard: Instant,
    agents_ended: Option<Instant>,
    pub verdict: Option<String>,
}

impl Watchdog {
    fn new(progress_timeout: Duration, startup_timeout: Duration) -> Self {
        Self {
            progress_timeout,
            startup: Some((Instant::now(), startup_timeout)),
            last_heard: Instant::now(),
            agents_ended: None,
            verdict: None,
        }
    }

    fn heard(&mut self) {
        self.last_heard = Instant::now();
    }

    fn ready(&mut self) {
        self.startup = None;
    }

    fn check(&mut self, l: &mut Launched) {
        if self.verdict.is_some() {
            return;
        }
        let Some(pid) = l.coordinator.id() else {
            return;
        };
        let quiet = self.last_heard.elapsed();
        if let Some((since, limit)) = self.startup
            && since.elapsed() > limit
        {
            self.verdict = Some(format!(
                "the coordinator (pid {pid}) was not ready within {} s (--startup-timeout)",
                limit.as_secs_f64()
            ));
        } else if procfs::state(pid) == Some('T') && quiet > self.progress_timeout {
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
            // SIGKILL also ends a stopped process.
            signal_process(pid, rustix::process::Signal::KILL);
        }
    }
}
