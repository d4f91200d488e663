//! The in-process reference: every agent's [`AgentStepper`] in one process, exchanging stage
//! estimates and link samples through memory in exactly the order the distributed runtime does,
//! so its result files equal those of `ptbc run` bit for bit.

use crate::agent::TelemetryLayout;
use crate::agent::{AgentConfig, AgentConfigError, AgentStepper, StepError};
use crate::clock::{Clock, ClockEntry};
use crate::results::{
    CoarsePass, CoarseResult, ErrorEstimate, Execution, FineProbe, MetricsRow, PointSink, Probe,
    ResultWriter, ResultsError, Status, Summary, metrics_row,
};
use crate::scenario::{Scenario, StepChoice};
use crate::step_control::{self, Verdict};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;
use thiserror::Error;

/// Why a simulation could not start or could not write its results (a failing step is not one:
/// it ends the run with status `failed`).
#[derive(Debug, Error)]
pub enum SimulateError {
    /// An agent's configuration is unusable.
    #[error(transparent)]
    Config(#[from] AgentConfigError),
    /// The result files could not be written.
    #[error(transparent)]
    Results(#[from] ResultsError),
}

/// Why the grid loop stopped early.
#[derive(Debug, Error)]
pub enum StopReason {
    /// An agent's configuration is unusable.
    #[error(transparent)]
    Config(#[from] AgentConfigError),
    /// An agent's step failed.
    #[error(transparent)]
    Step(#[from] StepError),
    /// The result files could not be written.
    #[error(transparent)]
    Results(#[from] ResultsError),
    /// A signal asked to stop.
    #[error("interrupted")]
    Interrupted,
}

/// All agents of a scenario, stepped together.
#[derive(Debug, Clone)]
pub struct Network {
    agents: Vec<AgentStepper>,
    /// For agent i, the agent indices of its neighbours in configuration order.
    neighbour_ids: Vec<Vec<usize>>,
    /// For sender j, its (receiver, slot at the receiver) pairs.
    readers: Vec<Vec<(usize, usize)>>,
    telemetry: Vec<f64>,
}

impl Network {
    /// Every agent of the scenario at its initial values.
    pub fn new(scenario: &Scenario) -> Result<Self, AgentConfigError> {
        let mut agents = Vec::with_capacity(scenario.n_agents());
        let mut neighbour_ids: Vec<Vec<usize>> = Vec::with_capacity(scenario.n_agents());
        for i in 0..scenario.n_agents() {
            let cfg = AgentConfig::from_scenario(scenario, i);
            neighbour_ids.push(cfg.neighbours.iter().map(|nb| nb.agent).collect());
            agents.push(AgentStepper::new(&cfg)?);
        }
        let len = agents.first().map_or(0, |a| a.layout().len());
        let mut readers = vec![Vec::new(); agents.len()];
        for (i, ids) in neighbour_ids.iter().enumerate() {
            for (slot, &j) in ids.iter().enumerate() {
                readers[j].push((i, slot));
            }
        }
        Ok(Self {
            telemetry: vec![0.0; len * agents.len()],
            agents,
            neighbour_ids,
            readers,
        })
    }

    /// The agents, in agent order.
    pub fn agents(&self) -> &[AgentStepper] {
        &self.agents
    }

    /// Advances every agent through grid point `entry`; afterwards `telemetry()` holds the
    /// point's records.
    pub fn advance(&mut self, entry: &ClockEntry) -> Result<(), StepError> {
        for a in &mut self.agents {
            a.begin(entry);
        }
        self.exchange_samples(entry)?;
        let stages = self.agents.first().map_or(0, |a| a.stages(entry));
        for stage in 0..stages {
            // All stage estimates are read before any agent moves on, as over the network.
            for i in 0..self.agents.len() {
                for (slot, &j) in self.neighbour_ids[i].iter().enumerate() {
                    if !self.agents[i].exchanges_stages(slot) {
                        continue;
                    }
                    let (src, dst) = if j < i {
                        let (lo, hi) = self.agents.split_at_mut(i);
                        (&lo[j], &mut hi[0])
                    } else {
                        let (lo, hi) = self.agents.split_at_mut(j);
                        (&hi[0], &mut lo[i])
                    };
                    dst.receive_stage_xhat(slot, src);
                }
            }
            for a in &mut self.agents {
                a.evaluate(entry, stage)?;
                if stage == 0 {
                    let len = a.telemetry().len();
                    let i = a.id();
                    self.telemetry[i * len..(i + 1) * len].copy_from_slice(a.telemetry());
                }
            }
        }
        Ok(())
    }

    /// The link part of grid point `entry` (docs/model.md §10.5): every sampled sender with a
    /// sampling instant here hands its sample to each reader, then every agent fixes its held
    /// values and activity for the step.
    fn exchange_samples(&mut self, entry: &ClockEntry) -> Result<(), StepError> {
        for j in 0..self.agents.len() {
            let Some(k) = self.agents[j].sample_index(entry.t) else {
                continue;
            };
            let value = self.agents[j].sample_value().to_vec();
            for &(i, slot) in &self.readers[j] {
                self.agents[i].push_sample(slot, k, &value)?;
            }
        }
        for a in &mut self.agents {
            a.apply_links(entry)?;
        }
        Ok(())
    }

    /// Every agent's telemetry of the last grid point, in agent order.
    pub fn telemetry(&self) -> &[f64] {
        &self.telemetry
    }
}

/// Runs the whole clock (walking it with a cursor), calling `on_point` with each grid point's telemetry.
pub fn run_grid(
    scenario: &Scenario,
    clock: &Clock,
    mut on_point: impl FnMut(&ClockEntry, bool, &[f64]) -> Result<(), StopReason>,
) -> Result<(), StopReason> {
    let mut net = Network::new(scenario)?;
    for point in clock.cursor() {
        net.advance(&point.entry)?;
        on_point(&point.entry, point.recorded, net.telemetry())?;
    }
    Ok(())
}

/// Progress of a simulation, for a progress bar.
#[derive(Debug, Clone, Copy)]
pub struct Progress {
    /// Grid points done.
    pub point: usize,
    /// Grid points in all.
    pub points: usize,
    /// Time reached.
    pub t: f64,
}

/// `ptbc simulate`: the reference run, written to `out`.
pub fn simulate(
    scenario: &Scenario,
    clock: &Clock,
    out: &Path,
    progress: impl FnMut(Progress),
    interrupted: impl Fn() -> bool,
) -> Result<Summary, SimulateError> {
    simulate_recorded(
        scenario,
        clock,
        out,
        progress,
        interrupted,
        (Vec::new(), None),
    )
}

/// [`simulate`], handing every grid point to `sinks` as well (the MCAP recording); with a
/// `verdict`, the run is a try of the tolerance's search and its summary says why the search
/// stops after it, when it stops above the tolerance.
pub fn simulate_recorded(
    scenario: &Scenario,
    clock: &Clock,
    out: &Path,
    progress: impl FnMut(Progress),
    interrupted: impl Fn() -> bool,
    (sinks, verdict): (Vec<Box<dyn PointSink>>, Option<Verdict>),
) -> Result<Summary, SimulateError> {
    let hooks = Hooks {
        sinks,
        on_row: |_: &MetricsRow| {},
        verdict,
    };
    simulate_hooked(scenario, clock, out, progress, interrupted, hooks)
}

/// [`simulate`], handing every metrics row to `on_row` as well; `verdict` as in
/// [`simulate_recorded`].
pub fn simulate_with(
    scenario: &Scenario,
    clock: &Clock,
    out: &Path,
    progress: impl FnMut(Progress),
    interrupted: impl Fn() -> bool,
    (on_row, verdict): (impl FnMut(&MetricsRow), Option<Verdict>),
) -> Result<Summary, SimulateError> {
    let hooks = Hooks {
        sinks: Vec::new(),
        on_row,
        verdict,
    };
    simulate_hooked(scenario, clock, out, progress, interrupted, hooks)
}

/// Who gets the grid points besides the result files.
struct Hooks<F> {
    sinks: Vec<Box<dyn PointSink>>,
    on_row: F,
    verdict: Option<Verdict>,
}

fn simulate_hooked(
    scenario: &Scenario,
    clock: &Clock,
    out: &Path,
    progress: impl FnMut(Progress),
    interrupted: impl Fn() -> bool,
    hooks: Hooks<impl FnMut(&MetricsRow)>,
) -> Result<Summary, SimulateError> {
    let start = Instant::now();
    let mut writer = ResultWriter::create(out, scenario, clock)?;
    writer.add_coarse_pass(coarse_pass(scenario));
    let Hooks {
        sinks,
        mut on_row,
        verdict,
    } = hooks;
    for sink in sinks {
        writer.add_sink(sink);
    }
    if let Some(v) = verdict {
        writer.set_verdict(v);
    }
    let net = Network::new(scenario)?;
    let outcome = walk(
        net,
        clock,
        progress,
        interrupted,
        |entry, recorded, telemetry| {
            on_row(&writer.push(entry, recorded, telemetry)?);
            Ok(())
        },
    );
    let (status, reason) = status_of(outcome);
    let summary = writer.finish(
        scenario,
        clock,
        status,
        reason,
        start.elapsed().as_secs_f64(),
        Execution {
            mode: "simulate".into(),
            ..Default::default()
        },
    )?;
    Ok(summary)
}

/// The coarse pass of the run's error estimate (results module `estimate`), started on a thread
/// of its own: the same scenario with the step scale of every segment doubled (a consistent
/// Richardson pair: every step of the run halves a step of the coarse grid), walked by the
/// in-process network, sampled at the checkpoints and T−. Unavailable when doubling the steps
/// would leave the scheme's stability region.
pub fn coarse_pass(scenario: &Scenario) -> CoarsePass {
    let mut coarse = scenario.clone();
    let s = &mut coarse.solver;
    s.step_scale *= 2.0;
    s.post_t_step_scale *= 2.0;
    let largest = s.step_scale.max(s.post_t_step_scale);
    if largest * s.stability_fraction > 1.0 {
        return CoarsePass::unavailable(format!(
            "twice the step (step_scale {largest} × stability_fraction {} > 1) would leave the \
             scheme's stability region",
            s.stability_fraction
        ));
    }
    let stop = Arc::new(AtomicBool::new(false));
    let stopped = Arc::clone(&stop);
    let thread = std::thread::Builder::new()
        .name("ptbc-coarse".into())
        .spawn(move || run_coarse(&coarse, &stopped));
    match thread {
        Ok(thread) => CoarsePass::new(stop, thread),
        Err(e) => CoarsePass::unavailable(format!("its thread could not start: {e}")),
    }
}

/// The run's error estimate without its result files (the estimating pass `ptbc run` makes to
/// choose the step scale, `crate::step_control`): [`estimated_walk`] with nothing else to do.
/// `None` when either pass did not complete.
pub fn estimate(
    scenario: &Scenario,
    clock: &Clock,
    interrupted: impl Fn() -> bool,
) -> Result<Option<ErrorEstimate>, AgentConfigError> {
    match estimated_walk(scenario, clock, interrupted, |_, _| {}) {
        (Err(StopReason::Config(e)), _) => Err(e),
        (_, estimate) => Ok(estimate),
    }
}

/// Walks the in-process network on `clock`, handing every grid point's metrics row to
/// `on_row`, beside the coarse pass, and samples it as the result writer samples: the walk and
/// the run's error estimate (the one its summary would report) together, so a caller that
/// keeps the walk's numbers (`ptbc sweep`) pays for no second fine pass. The estimate is
/// `None` when either pass did not complete.
pub fn estimated_walk(
    scenario: &Scenario,
    clock: &Clock,
    interrupted: impl Fn() -> bool,
    mut on_row: impl FnMut(&ClockEntry, &MetricsRow),
) -> (Result<(), StopReason>, Option<ErrorEstimate>) {
    let coarse = coarse_pass(scenario);
    let mut fine = FineProbe::new(&scenario.solver.checkpoints, clock);
    let shape = (TelemetryLayout::of(scenario), scenario.graph.signs());
    let outcome = walk_rows(scenario, clock, interrupted, |entry, row, telemetry| {
        let values = [row.e_yhat, row.e_y, row.observer_error];
        fine.push((entry.index as usize, entry.t), values, shape, telemetry);
        on_row(entry, row);
    });
    let complete = outcome.is_ok();
    let estimate = match coarse.join(complete) {
        Ok(c) if complete => Some(fine.estimate(&c, scenario.solver.scheme.order())),
        _ => None,
    };
    (outcome, estimate)
}

/// [`walk`] from the scenario's initial values, handing `on_row` every grid point's metrics
/// row with the telemetry it was made from.
pub fn walk_rows(
    scenario: &Scenario,
    clock: &Clock,
    interrupted: impl Fn() -> bool,
    mut on_row: impl FnMut(&ClockEntry, &MetricsRow, &[f64]),
) -> Result<(), StopReason> {
    let layout = TelemetryLayout::of(scenario);
    let signs = scenario.graph.signs();
    let net = Network::new(scenario)?;
    walk(
        net,
        clock,
        |_| {},
        interrupted,
        |entry, _, telemetry| {
            on_row(
                entry,
                &metrics_row(entry.t, layout, signs, telemetry),
                telemetry,
            );
            Ok(())
        },
    )
}

/// The scenario on the step scale `ptbc simulate` ends on (`crate::step_control::choose`, each
/// try an estimating pass, [`estimate`]), with its clock: what `ptbc run`, `ptbc bench` and a
/// coordinator started by hand run. A given `solver.step_scale` is kept as it is.
pub fn choose_steps(
    scenario: &Scenario,
    clock: Clock,
    interrupted: impl Fn() -> bool,
) -> Result<(Scenario, Clock), AgentConfigError> {
    if scenario.solver.step_choice == StepChoice::Given {
        return Ok((scenario.clone(), clock));
    }
    let chosen = step_control::choose(scenario, clock, |s, c, _| estimate(s, c, &interrupted))?;
    Ok((chosen.scenario, chosen.clock))
}

/// The coarse pass itself, given up once `stop` is set.
fn run_coarse(scenario: &Scenario, stop: &AtomicBool) -> Result<CoarseResult, String> {
    let clock = Clock::new(scenario).map_err(|e| format!("the coarse grid: {e}"))?;
    let probe = Probe::new(&scenario.solver.checkpoints, &clock);
    let (layout, signs) = (TelemetryLayout::of(scenario), scenario.graph.signs());
    let mut samples = Vec::new();
    let net = Network::new(scenario).map_err(|e| format!("the coarse pass: {e}"))?;
    // Not `walk_rows`: the coarse pass needs a metrics row only at its probe points, not at
    // every grid point.
    let outcome = walk(
        net,
        &clock,
        |_| {},
        || stop.load(Ordering::Relaxed),
        |entry, _, telemetry| {
            let k = entry.index as usize;
            if probe.wants(k, entry.t) {
                let row = metrics_row(entry.t, layout, signs, telemetry);
                let values = [row.e_yhat, row.e_y, row.observer_error];
                samples.push(probe.sample(k, entry.t, values));
            }
            Ok(())
        },
    );
    outcome.map_err(|e| format!("the coarse pass: {e}"))?;
    Ok(CoarseResult {
        steps: clock.steps(),
        samples,
    })
}

/// How a run that stopped with `outcome` ended, for its summary.
pub fn status_of(outcome: Result<(), StopReason>) -> (Status, Option<String>) {
    match outcome {
        Ok(()) => (Status::Completed, None),
        Err(StopReason::Interrupted) => (Status::Interrupted, Some("interrupted by signal".into())),
        Err(e) => (Status::Failed, Some(e.to_string())),
    }
}

/// Walks `net` through the whole clock, handing each grid point's telemetry to `on_point`;
/// `interrupted` and `progress` are consulted every 256 points.
pub fn walk(
    mut net: Network,
    clock: &Clock,
    mut progress: impl FnMut(Progress),
    interrupted: impl Fn() -> bool,
    mut on_point: impl FnMut(&ClockEntry, bool, &[f64]) -> Result<(), StopReason>,
) -> Result<(), StopReason> {
    let points = clock.len();
    for (k, point) in clock.cursor().enumerate() {
        let entry = &point.entry;
        if k % 256 == 0 {
            if interrupted() {
                return Err(StopReason::Interrupted);
            }
            progress(Progress {
                point: k,
                points,
                t: entry.t,
            });
        }
        net.advance(entry)?;
        on_point(entry, point.recorded, net.telemetry())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::PAPER_EXAMPLE;

    fn scenario(extra: &str) -> Scenario {
        let mut f: crate::scenario::ScenarioFile =
            toml::from_str(&format!("{PAPER_EXAMPLE}\n{extra}")).unwrap();
        f.solver.t_end = 1.0;
        f.solver.checkpoints.retain(|&t| t <= 1.0);
        Scenario::from_file(f).unwrap()
    }

    /// What each receiver saw equals the link model's counts from the settings alone, and the
    /// held values differ from the continuous run (the links do something).
    #[test]
    fn receivers_see_what_the_link_model_counts() {
        let s = scenario(
            "[links]\nsample_period = 1e-2\nloss = 0.3\n[[links.edges]]\nbetween = [1, 5]\n\
             delay = 2.5e-2\n",
        );
        assert_eq!(s.solver.t_end, 1.0);
        let clock = Clock::new(&s).unwrap();
        let mut net = Network::new(&s).unwrap();
        for p in clock.cursor() {
            net.advance(&p.entry).unwrap();
        }
        let counts = s.links.counts(s.solver.t_end);
        let mut checked = 0;
        for (i, agent) in net.agents().iter().enumerate() {
            for (slot, got) in agent.received_counts().into_iter().enumerate() {
                let j = s.graph.neighbours(i)[slot].agent;
                let k = s
                    .links
                    .links()
                    .iter()
                    .position(|l| l.sender == j && l.receiver == i)
                    .unwrap();
                let want = counts[k];
                assert_eq!(got.received, want.sent, "{j} → {i}");
                assert_eq!(got.dropped, want.dropped, "{j} → {i}");
                assert_eq!(got.delivered, want.delivered, "{j} → {i}");
                checked += 1;
            }
        }
        assert_eq!(checked, 2 * s.graph.edges().len());
        assert!(counts.iter().all(|c| c.sent == 101 && c.dropped > 10));
    }
}
