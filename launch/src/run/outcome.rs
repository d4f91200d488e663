//! What `ptbc run` tells when the run is over: the figures, the summary (human or JSON), the
//! agents' failures, and — when the coordinator could not write a summary — why, with what
//! was gathered; and the exit code.

use super::ending::{AgentsEnded, describe};
use crate::report;
use ptbc_numerics::Summary;
use std::path::Path;
use std::process::{ExitCode, ExitStatus};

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
    /// The coordinator's last progress line: (grid points done, t).
    pub last_progress: Option<(usize, f64)>,
    pub grid_points: usize,
}

impl Ending<'_> {
    pub fn report(self) -> ExitCode {
        if !self.no_plots {
            crate::plot::after_run(self.out);
        }
        let summary = read_summary(self.out);
        for f in &self.agents.failures {
            if self.coordinator.success() {
                tracing::warn!("{f}");
            } else {
                tracing::debug!("{f}");
            }
        }
        if let Some(s) = &summary {
            if self.json {
                println!("{}", serde_json::to_string_pretty(s).unwrap_or_default());
            } else {
                print!("{}", report::summary_text(s, self.out, self.quiet));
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
        eprintln!("ptbc run: error: {}", self.why(summary.as_ref()));
        ExitCode::from(match self.coordinator.code() {
            Some(2) => 2,
            _ => 1,
        })
    }

    /// Why a run failed: the summary's reason, or how the coordinator died.
    fn why(&self, summary: Option<&Summary>) -> String {
        let gathered = |what: String| {
            format!(
                "{what}{}; {}. Results gathered up to then are in {} \
                 (metrics.csv, trajectory.csv; no summary.json)",
                self.last_progress
                    .map_or_else(String::new, |(done, t)| format!(
                        " after {done} of {} grid points (t = {t})",
                        self.grid_points
                    )),
                self.agents.describe(),
                self.out.display()
            )
        };
        match (summary, self.coordinator.code()) {
            (Some(s), Some(_)) => s.reason.clone().unwrap_or_else(|| "the run failed".into()),
            (_, None) if self.verdict.is_some() => gathered(format!(
                "{}, so ptbc run killed it",
                self.verdict.as_deref().unwrap_or_default()
            )),
            (_, None) => gathered(format!(
                "the coordinator died ({})",
                describe(self.coordinator)
            )),
            (None, Some(c)) => {
                format!("the coordinator exited with code {c} before writing a summary")
            }
        }
    }
}

fn read_summary(out: &Path) -> Option<Summary> {
    let text = std::fs::read_to_string(out.join("summary.json")).ok()?;
    serde_json::from_str(&text).ok()
}
