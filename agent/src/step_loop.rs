//! The step loop: for every clock entry, a sampled agent publishes its sample when the entry is
//! one of its sampling instants and every agent takes in its sampled neighbours' samples
//! (docs/model.md §10.5); then each Runge–Kutta stage publishes this agent's x̂ (continuous
//! senders only), gathers its continuous neighbours' x̂ and evaluates the stage with the shared
//! step function; stage 0 also reports telemetry. An agent that fails tells the coordinator why
//! (an abort code).

use crate::error::{AgentError, Outcome};
use crate::network::{Connected, Network};
use crate::wait::{CoordinatorWatch, Waiting};
use anyhow::Context;
use ptbc_numerics::agent::AgentStepper;
use ptbc_numerics::clock::StepKind;
use ptbc_runtime::bootstrap::{self, AgentBootstrap, abort_code};
use ptbc_runtime::ipc::{self, ControlPublisher, RegimeCell, RunId, SpinAdapt, WaitStrategy};
use std::time::Duration;

/// Everything agent i holds while running.
#[derive(Debug)]
pub struct StepLoop<'n> {
    id: u32,
    network: Network<'n>,
    waiting: Waiting,
    stepper: AgentStepper,
    /// Grid point being worked on, for the abort report.
    step: u64,
    /// Link samples this agent published (one per sampling instant).
    samples_published: u64,
    /// Per neighbour: it sends stage estimates (continuous) rather than samples.
    exchanges: Vec<bool>,
}

impl<'n> StepLoop<'n> {
    /// Builds the agent from its bootstrap and connects it to the run.
    pub fn start(
        node: &'n ipc::Node,
        run: RunId,
        boot: AgentBootstrap,
        control: ControlPublisher,
        strategy: WaitStrategy,
        watch: CoordinatorWatch,
    ) -> Result<Self, AgentError> {
        let stepper =
            AgentStepper::new(&boot.config).context("building the agent from its configuration")?;
        let id = boot.config.id as u32;
        let exchanges = (0..boot.config.neighbours.len())
            .map(|slot| stepper.exchanges_stages(slot))
            .collect();
        let Connected {
            network,
            listener,
            board,
            slots,
        } = Network::connect(node, run, &boot, control, stepper.layout().len())?;
        // The coordinator's slot (the last) holds the run's wait regime.
        let regime = board
            .as_ref()
            .and_then(|b| RegimeCell::new(b.clone(), slots - 1));
        let waiting = Waiting {
            listener,
            strategy,
            stall: Duration::from_millis(boot.stall_timeout_ms),
            board,
            slot: id as usize,
            adapt: SpinAdapt::for_processes(slots).with_regime(regime),
            coordinator: watch,
        };
        Ok(Self {
            id,
            network,
            waiting,
            stepper,
            step: 0,
            samples_published: 0,
            exchanges,
        })
    }

    /// Runs the grid to its end, to the coordinator's abort, or to a failure (reported to the
    /// coordinator unless it is gone).
    pub fn run(mut self) -> Result<Outcome, AgentError> {
        let result = self.run_grid();
        self.waiting.log_stats(self.id + 1);
        let received = self.stepper.received_counts();
        tracing::debug!(
            agent = self.id + 1,
            samples_published = self.samples_published,
            samples_received = received.iter().map(|c| c.received).sum::<u64>(),
            samples_delivered = received.iter().map(|c| c.delivered).sum::<u64>(),
            samples_dropped = received.iter().map(|c| c.dropped).sum::<u64>(),
            "link samples"
        );
        if let Err(e) = &result {
            let code = match e {
                AgentError::Step(s) => bootstrap::step_error_code(s),
                AgentError::Interrupted(_) => abort_code::INTERRUPTED,
                AgentError::CoordinatorGone(_) => return result,
                _ => abort_code::UNSPECIFIED,
            };
            // Best effort: the coordinator names this agent and the reason.
            self.network.report_abort(self.step, code);
            if code != abort_code::INTERRUPTED
                && let Err(e) = self.network.await_stop(&mut self.waiting)
            {
                tracing::debug!(
                    agent = self.id + 1,
                    "waiting for the stop after the failure: {e}"
                );
            }
        }
        result
    }

    fn run_grid(&mut self) -> Result<Outcome, AgentError> {
        loop {
            let Some(entry) = self.network.next_clock_entry(&mut self.waiting)? else {
                return Ok(Outcome::Aborted);
            };
            self.step = entry.index;
            self.stepper.begin(&entry);
            if let Some(k) = self.stepper.sample_index(entry.t) {
                self.network
                    .publish_sample(k, self.stepper.sample_value())?;
                self.samples_published += 1;
            }
            if self.exchanges.contains(&false)
                && !self
                    .network
                    .receive_samples(&mut self.waiting, &mut self.stepper, entry.t)?
            {
                return Ok(Outcome::Aborted);
            }
            self.stepper.apply_links(&entry)?;
            let continuous = !self.stepper.is_sampled_sender();
            let exchanges = &self.exchanges;
            for stage in 0..self.stepper.stages(&entry) {
                if continuous {
                    self.network.publish_xhat(
                        entry.index,
                        stage as u32,
                        self.stepper.stage_xhat(),
                    )?;
                }
                let slots = self.stepper.neighbour_xhat_mut();
                if !self.network.gather(
                    &mut self.waiting,
                    entry.index,
                    stage as u32,
                    slots,
                    |slot| exchanges[slot],
                )? {
                    return Ok(Outcome::Aborted);
                }
                self.stepper.evaluate(&entry, stage)?;
                if stage == 0 {
                    // Before the telemetry, so the counts are there once the last point is.
                    self.waiting.publish_tally();
                    self.network
                        .publish_telemetry(entry.index, self.stepper.telemetry())?;
                }
            }
            if entry.kind == StepKind::Final {
                return Ok(Outcome::Finished);
            }
        }
    }
}
