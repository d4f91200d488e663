//! Many runs of one scenario: the grid of settings a sweep walks (the cross product of the swept
//! keys' values, then the seeds of a Monte Carlo) and one run of it in process, without result
//! files unless asked. The numbers of a run are those `ptbc simulate` of the same combination
//! writes into summary.json, bit for bit: the same validation, clock, step function and
//! accumulation.

use crate::clock::Clock;
use crate::results::{ErrorEstimate, MetricsAccumulator, MetricsRow, RunMetrics, Status};
use crate::scenario::{KeyPath, Scenario, Setting};
use crate::simulate::{SimulateError, StopReason, estimated_walk, simulate_with, status_of};
use crate::step_control;
use std::path::Path;
use std::time::Instant;

/// The key a Monte Carlo sets per run.
pub const SEED_KEY: &str = "initial.seed";

/// One swept key and its values, in the order given.
#[derive(Debug, Clone)]
pub struct SweepAxis {
    /// The key.
    pub key: KeyPath,
    /// Its values, typed.
    pub values: Vec<Setting>,
}

/// The combinations of a sweep: every value of the first axis with every value of the second
/// and so on (the last axis varies fastest), each with every seed (fastest of all).
#[derive(Debug, Clone, Default)]
pub struct SweepPlan {
    /// The swept keys.
    pub axes: Vec<SweepAxis>,
    /// Seeds first..=last of `initial.seed`, one run each.
    pub seeds: Option<(u64, u64)>,
}

impl SweepPlan {
    /// How many runs.
    pub fn len(&self) -> usize {
        let seeds = self.seeds.map_or(1, |(a, b)| (b - a + 1) as usize);
        self.axes.iter().map(|a| a.values.len()).product::<usize>() * seeds
    }

    /// Whether there is no run at all.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The settings of run `row` (0-based, in combination order): one per axis, then the seed.
    pub fn combination(&self, row: usize) -> Vec<Setting> {
        let mut rest = row;
        let mut seed = None;
        if let Some((a, b)) = self.seeds {
            let count = (b - a + 1) as usize;
            seed = Some(a + (rest % count) as u64);
            rest /= count;
        }
        let mut picked: Vec<Setting> = self
            .axes
            .iter()
            .rev()
            .map(|axis| {
                let v = axis.values[rest % axis.values.len()].clone();
                rest /= axis.values.len();
                v
            })
            .collect();
        picked.reverse();
        if let (Some(s), Ok(key)) = (seed, KeyPath::parse(SEED_KEY)) {
            // Seeds above i64::MAX are refused when the plan is made.
            picked.push(Setting::typed(key, toml::Value::Integer(s as i64)));
        }
        picked
    }
}

/// How one run of a sweep ended.
#[derive(Debug, Clone)]
pub struct RunOutcome {
    /// Completed, failed or interrupted.
    pub status: Status,
    /// Why it stopped early.
    pub reason: Option<String>,
    /// Its summary numbers.
    pub metrics: RunMetrics,
    /// Its error estimate (summary.json `error_estimate`); `None` when there is none.
    pub error_estimate: Option<ErrorEstimate>,
    /// Steps of its grid.
    pub steps: usize,
    /// Seconds it took.
    pub wall_time_s: f64,
}

impl step_control::Estimated for RunOutcome {
    fn estimate(&self) -> Option<&ErrorEstimate> {
        self.error_estimate
            .as_ref()
            .filter(|_| self.status == Status::Completed)
    }
}

/// [`run_one`] on the step scale `ptbc simulate` ends on for the same combination
/// (`crate::step_control::choose`), made as `ptbc simulate` makes it: each try of the rule is a
/// whole run with its error estimate, and the row is the try the rule ends on, so a
/// combination that meets the tolerance at once costs one run (and its coarse pass). `on_row`
/// gets every metrics row with the number of its try (from 1): a later try's rows replace an
/// earlier one's. The outcome's wall time is that of every try together.
pub fn run_one_chosen(
    scenario: &Scenario,
    clock: &Clock,
    keep: Option<&Path>,
    interrupted: impl Fn() -> bool,
    mut on_row: impl FnMut(u32, &MetricsRow),
) -> Result<RunOutcome, SimulateError> {
    let start = Instant::now();
    let mut tries = 0;
    let chosen = step_control::choose(scenario, clock.clone(), |s, c, verdict| {
        tries += 1;
        let this = tries;
        let rows = |row: &MetricsRow| on_row(this, row);
        run_one(s, c, keep, &interrupted, (rows, verdict))
    })?;
    Ok(RunOutcome {
        wall_time_s: start.elapsed().as_secs_f64(),
        ..chosen.outcome
    })
}

/// Runs `scenario` in process with its error estimate; with `keep`, writes its result files
/// there as `ptbc simulate` does (stating the `verdict` of the tolerance's search when the run
/// is one of its tries). Every metrics row goes to `on_row` as it is computed.
pub fn run_one(
    scenario: &Scenario,
    clock: &Clock,
    keep: Option<&Path>,
    interrupted: impl Fn() -> bool,
    (mut on_row, verdict): (impl FnMut(&MetricsRow), Option<step_control::Verdict>),
) -> Result<RunOutcome, SimulateError> {
    if let Some(dir) = keep {
        let s = simulate_with(scenario, clock, dir, |_| {}, interrupted, (on_row, verdict))?;
        return Ok(RunOutcome {
            status: s.status,
            reason: s.reason.clone(),
            metrics: RunMetrics::of_summary(&s),
            error_estimate: s.error_estimate.clone(),
            steps: s.steps,
            wall_time_s: s.wall_time_s,
        });
    }
    let start = Instant::now();
    let mut acc = MetricsAccumulator::new(clock);
    let (outcome, estimate) = estimated_walk(scenario, clock, interrupted, |entry, row| {
        acc.add(entry.index as usize, row);
        on_row(row);
    });
    let outcome = match outcome {
        Err(StopReason::Config(e)) => return Err(e.into()),
        other => other,
    };
    let (status, reason) = status_of(outcome);
    Ok(RunOutcome {
        status,
        reason,
        metrics: acc.metrics(),
        error_estimate: estimate,
        steps: clock.steps(),
        wall_time_s: start.elapsed().as_secs_f64(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::{ScenarioDoc, read_document};

    fn axis(doc: &ScenarioDoc, key: &str, values: &[&str]) -> SweepAxis {
        let key = KeyPath::parse(key).unwrap();
        SweepAxis {
            values: values
                .iter()
                .map(|v| doc.setting(&key, v).unwrap())
                .collect(),
            key,
        }
    }

    #[test]
    fn combinations_in_order_last_axis_fastest_then_seeds() {
        let doc = read_document(None).unwrap();
        let plan = SweepPlan {
            axes: vec![
                axis(&doc, "protocol.T", &["1", "2"]),
                axis(&doc, "protocol.h", &["3", "4", "5"]),
            ],
            seeds: Some((7, 8)),
        };
        assert_eq!(plan.len(), 12);
        let texts = |row| {
            plan.combination(row)
                .iter()
                .map(|s| s.text.clone())
                .collect::<Vec<_>>()
        };
        assert_eq!(texts(0), ["1", "3", "7"]);
        assert_eq!(texts(1), ["1", "3", "8"]);
        assert_eq!(texts(2), ["1", "4", "7"]);
        assert_eq!(texts(11), ["2", "5", "8"]);
    }

    #[test]
    fn a_run_without_files_has_the_numbers_of_simulate() {
        let doc = read_document(None).unwrap();
        let mut file = doc.file().unwrap();
        file.solver.t_end = 3.5;
        file.solver.checkpoints.retain(|&t| t <= 3.5);
        let s = Scenario::from_file(file).unwrap();
        let clock = Clock::new(&s).unwrap();
        let dir = std::env::temp_dir().join(format!("ptbc-sweep-run-{}", std::process::id()));
        let kept = run_one(
            &s,
            &clock,
            Some(&dir),
            || false,
            (|_: &MetricsRow| {}, None),
        )
        .unwrap();
        let mut rows = 0;
        let count = |_: &MetricsRow| rows += 1;
        let bare = run_one(&s, &clock, None, || false, (count, None)).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        assert_eq!(kept.status, Status::Completed);
        assert_eq!(bare.status, Status::Completed);
        assert_eq!(kept.metrics, bare.metrics);
        // The bare run's estimate is the one simulate's summary reports.
        let overall = |o: &RunOutcome| o.error_estimate.as_ref().and_then(|e| e.overall_relative);
        assert!(overall(&bare).is_some());
        assert_eq!(
            overall(&kept).map(f64::to_bits),
            overall(&bare).map(f64::to_bits)
        );
        assert_eq!(rows, clock.len());
        assert!(
            bare.metrics
                .consensus
                .e_yhat_t_minus
                .is_some_and(|e| e < 1e-9)
        );
    }
}
