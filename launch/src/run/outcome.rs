//! What `ptbc run` tells when the run is over: the figures, the summary (human or JSON), the
//! agents' failures, and the exit code. When the coordinator could not write summary.json (it
//! died, hung and was killed, or could not write it), the launcher writes it from the rows on
//! disk ([`results::salvage_summary`]): every run that got as far as starting its coordinator
//! ends with a summary, unless the disk itself refuses it.

use super::ending::{AgentsEnded, describe};
use crate::report;
use crate::stdout::{out, outln};
use ptbc_numerics::results::{self, Execution, RunEnd, Status};
use ptbc_numerics::{Clock, Scenario, Summary};
use std::path::Path;
use std::process::{ExitCode, ExitStatus};
use std::time::{SystemTime, UNIX_EPOCH};

/// The run as the launcher knows it, for a summary it writes itself.
pub struct RunRecord<'a> {
    pub scenario: &'a Scenario,
    pub clock: &'a Clock,
    pub run_id: String,
    pub coordinator_pid: u32,
    pub agent_pids: Vec<u32>,
    pub wait_strategy: String,
    pub wall_time_s: f64,
    /// When the launcher saw the coordinator end (Unix time, seconds).
    pub ended_at_unix_s: f64,
}

/// How the run ended, as the launcher saw it.
pub struct Ending<'a> {
    pub out: &'a Path,
    pub json: bool,
    pub quiet: bool,
    pub no_plots: bool,
    pub coordinator: ExitStatus,
    pub agents: AgentsEnded,
    /// Why the launcher killed the coordinator, if it did.
    pub verdict: Option<String>,
    pub launcher_signal: Option<i32>,
    /// The reason the coordinator sent (`failed …`) before it ended.
    pub coordinator_reason: Option<String>,
    pub record: RunRecord<'a>,
}

/// Unix time now, in seconds.
pub fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

impl Ending<'_> {
    pub fn report(self) -> ExitCode {
        let mut summary = read_summary(self.out);
        // Set when the launcher wrote the summary, or could not: the line it prints says so.
        let mut written_here = None;
        if summary.is_none() && !self.coordinator.success() {
            let (s, note) = self.write_summary();
            summary = s;
            written_here = Some(note);
        }
        if !self.no_plots {
            crate::plot::after_run(self.out, !self.coordinator.success());
        }
        for f in &self.agents.failures {
            if self.coordinator.success() {
                tracing::warn!("{f}");
            } else {
                tracing::debug!("{f}");
            }
        }
        if let Some(s) = &summary {
            if self.json {
                outln!("{}", serde_json::to_string_pretty(s).unwrap_or_default());
            } else {
                out!("{}", report::summary_text(s, self.out, self.quiet));
            }
        }
        if let Some(sig) = self.launcher_signal {
            eprintln!(
                "ptbc run: interrupted by signal {sig}; results so far are in {}",
                self.out.display()
            );
            return ExitCode::from((128 + sig).clamp(0, 255) as u8);
        }
        if self.coordinator.success() {
            return ExitCode::SUCCESS;
        }
        let line = match (&summary, written_here) {
            (Some(s), None) => s.reason.clone().unwrap_or_else(|| "the run failed".into()),
            (s, Some(note)) => self.gathered(s.as_ref(), &note),
            (None, None) => self.reason(),
        };
        eprintln!("ptbc run: error: {line}");
        ExitCode::from(match self.coordinator.code() {
            Some(2) => 2,
            _ => 1,
        })
    }

    /// Why the coordinator ended without a summary: the reason it sent, how the launcher
    /// ended it, or how it died.
    fn reason(&self) -> String {
        if let Some(v) = &self.verdict {
            return format!("{v}, so ptbc run killed it");
        }
        if let Some(r) = &self.coordinator_reason {
            return r.clone();
        }
        match self.coordinator.code() {
            Some(c) => format!("the coordinator exited with code {c} before writing a summary"),
            None => format!("the coordinator died ({})", describe(self.coordinator)),
        }
    }

    /// The one line for a run whose summary the launcher wrote (or could not): the reason,
    /// how far the rows on disk go, how the agents ended, and where the results are.
    fn gathered(&self, summary: Option<&Summary>, note: &str) -> String {
        let reached = summary
            .filter(|s| s.grid_points_done > 0)
            .map_or_else(String::new, |s| {
                format!(
                    " after {} of {} grid points (t = {})",
                    s.grid_points_done,
                    s.grid_points,
                    s.t_reached.unwrap_or(f64::NAN)
                )
            });
        format!(
            "{}{reached}; {}. Results gathered up to then are in {} ({note})",
            self.reason(),
            self.agents.describe(),
            self.out.display()
        )
    }

    /// summary.json from the rows on disk, when the coordinator could not write it; and what
    /// to say about it.
    fn write_summary(&self) -> (Option<Summary>, String) {
        let r = &self.record;
        let (status, reason) = match self.launcher_signal {
            Some(sig) => (Status::Interrupted, format!("interrupted by signal {sig}")),
            None => (Status::Failed, self.reason()),
        };
        let execution = Execution {
            mode: "run".into(),
            agent_pids: r.agent_pids.clone(),
            coordinator_pid: Some(r.coordinator_pid),
            run_id: Some(r.run_id.clone()),
            wait_strategy: Some(r.wait_strategy.clone()),
            stopped_at_unix_s: Some(r.ended_at_unix_s),
            ..Default::default()
        };
        let end = RunEnd {
            status,
            reason: Some(reason),
            wall_time_s: r.wall_time_s,
            execution,
        };
        let salvaged =
            results::salvage_summary(self.out, r.scenario, r.clock, end).and_then(|mut s| {
                s.notes.push(
                    "written by ptbc run: the coordinator could not write this summary".into(),
                );
                results::write_summary(self.out, &s).map(|()| s)
            });
        match salvaged {
            Ok(s) => (Some(s), "summary.json written by ptbc run".into()),
            Err(e) => (None, format!("no summary.json: {e}")),
        }
    }
}

fn read_summary(out: &Path) -> Option<Summary> {
    let text = std::fs::read_to_string(out.join("summary.json")).ok()?;
    serde_json::from_str(&text).ok()
}
