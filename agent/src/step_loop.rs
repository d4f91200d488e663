//! The step loop: for every clock entry, each Runge–Kutta stage publishes this agent's x̂,
//! gathers its neighbours' x̂ and evaluates the stage with the shared step function; stage 0
//! also reports telemetry. An agent that fails tells the coordinator why (an abort code).

use crate::error::{AgentError, Outcome};
use crate::network::{Connected, Network};
use crate::wait::{CoordinatorWatch, Waiting};
use anyhow::Context;
use ptbc_numerics::agent::AgentStepper;
use ptbc_numerics::clock::StepKind;
use ptbc_runtime::bootstrap::{self, AgentBootstrap, abort_code};
use ptbc_runtime::ipc::{self, ControlPublisher, RunId, SpinAdapt, WaitStrategy};
use std::time::Duration;

/// Everything agent i holds while running.
pub struct StepLoop<'n> {
    id: u32,
    network: Network<'n>,
    waiting: Waiting,
    stepper: AgentStepper,
    /// Grid point being worked on, for the abort report.
    step: u64,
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
        let Connected {
            network,
            listener,
            board,
            slots,
        } = Network::connect(node, run, &boot, control, stepper.layout().len())?;
        let waiting = Waiting {
            listener,
            strategy,
            stall: Duration::from_millis(boot.stall_timeout_ms),
            board,
            slot: id as usize,
            adapt: SpinAdapt::for_processes(slots),
            coordinator: watch,
        };
        Ok(Self {
            id,
            network,
            waiting,
            stepper,
            step: 0,
        })
    }

    /// Runs the grid to its end, to the coordinator's abort, or to a failure (reported to the
    /// coordinator unless it is gone).
    pub fn run(mut self) -> Result<Outcome, AgentError> {
        let result = self.run_grid();
        self.waiting.log_stats(self.id + 1);
        if let Err(e) = &result {
            let code = match e {
                AgentError::Step(s) => bootstrap::step_error_code(s),
                AgentError::Interrupted(_) => abort_code::INTERRUPTED,
                AgentError::CoordinatorGone(_) => return result,
                _ => abort_code::UNSPECIFIED,
            };
            // Best effort: the coordinator names this agent and the reason.
            self.network.report_abort(self.step, code);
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
            for stage in 0..self.stepper.stages(&entry) {
                self.network
                    .publish_xhat(entry.index, stage as u32, self.stepper.stage_xhat())?;
                let buf = self.stepper.neighbour_xhat_mut();
                if !self
                    .network
                    .gather(&mut self.waiting, entry.index, stage as u32, buf)?
                {
                    return Ok(Outcome::Aborted);
                }
                self.stepper.evaluate(&entry, stage)?;
                if stage == 0 {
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
