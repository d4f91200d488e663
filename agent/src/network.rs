//! The agent's side of the run's services: its ports (the clock, its neighbours' estimates,
//! its own estimate and telemetry, control, the wakers of its readers and of the coordinator),
//! publishing x̂ and telemetry with the wake-ups they need, and receiving the clock and the
//! neighbours' x̂.

use crate::error::AgentError;
use crate::wait::Waiting;
use anyhow::{Context, anyhow};
use ptbc_numerics::agent::AgentStepper;
use ptbc_numerics::clock::ClockEntry;
use ptbc_runtime::bootstrap::{self, AgentBootstrap};
use ptbc_runtime::ipc::{
    self, ClockSubscriber, ControlKind, ControlPublisher, Counter, Doorbell, RunId, SleepBoard,
    TelemetryPublisher, WakeListener, Waker, XhatPublisher, XhatSubscriber,
};
use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::AtomicU32;

/// The `stage` of an estimate that is a link sample (docs/model.md §10.5): its `step` is the
/// sample index k, not a grid point. A sampled sender publishes nothing else.
pub const SAMPLE_STAGE: u32 = u32::MAX;

/// Every port agent i holds while running.
#[derive(Debug)]
pub struct Network<'n> {
    _node: &'n ipc::Node,
    id: u32,
    /// Components of x̂ (one neighbour's estimate).
    n: usize,
    clock: ClockSubscriber,
    /// Clock entries received but not yet stepped; `None` marks an abort.
    pending: VecDeque<Option<ClockEntry>>,
    neighbours: Vec<XhatSubscriber>,
    xhat: XhatPublisher,
    /// Wakers of the agents that read this agent's estimate, with their sleep-board slots.
    readers: Vec<(Waker, usize)>,
    board: Option<Arc<SleepBoard>>,
    /// The coordinator's slot on the sleep board (N).
    coordinator_slot: usize,
    telemetry: TelemetryPublisher,
    coordinator: Waker,
    control: ControlPublisher,
    /// Which neighbours' estimates of the current stage are in (kept to spare an allocation
    /// per stage).
    have: Vec<bool>,
    /// One received sample (n values).
    sample: Vec<f64>,
}

/// What [`Network::connect`] hands the waits.
#[derive(Debug)]
pub struct Connected<'n> {
    pub network: Network<'n>,
    pub listener: WakeListener,
    pub board: Option<Arc<SleepBoard>>,
    /// Slots on the sleep board: N agents and the coordinator.
    pub slots: usize,
}

impl<'n> Network<'n> {
    /// Creates every other port (subscribers first: every reader must exist before the first
    /// sample is sent, since nothing relies on history), then reports ready to the coordinator
    /// on `control`, the publisher whose id the hello carried.
    pub fn connect(
        node: &'n ipc::Node,
        run: RunId,
        boot: &AgentBootstrap,
        mut control: ControlPublisher,
        telemetry_len: usize,
    ) -> Result<Connected<'n>, AgentError> {
        let cfg = &boot.config;
        let topo = &boot.topology;
        let id = cfg.id as u32;
        let n = cfg.n;
        let mut clock = ClockSubscriber::create(node, topo).context("clock subscriber")?;
        let mut neighbours = cfg
            .neighbours
            .iter()
            .map(|nb| XhatSubscriber::create(node, topo, nb.agent as u32, n))
            .collect::<Result<Vec<_>, _>>()
            .context("neighbour estimate subscribers")?;
        let listener = WakeListener::for_agent(node, topo, id).context("wake listener")?;
        let mut xhat = XhatPublisher::create(node, topo, id, n).context("estimate publisher")?;
        let readers = topo
            .readers_of(id)
            .into_iter()
            .map(|j| Waker::to_agent(node, topo, j).map(|w| (w, j as usize)))
            .collect::<Result<Vec<_>, _>>()
            .context("neighbour wakers")?;
        let slots = topo.n_agents() as usize + 1;
        // Without the board every publish notifies its readers: slower, never wrong.
        let board = match SleepBoard::open(run, slots) {
            Ok(b) => Some(Arc::new(b)),
            Err(e) => {
                tracing::warn!("no sleep board, notifying on every publish: {e}");
                None
            }
        };
        let mut telemetry = TelemetryPublisher::create(node, topo, id, telemetry_len)
            .context("telemetry publisher")?;
        if let Some(board) = &board {
            let bell = |slot: usize, which| {
                Doorbell::new(board.clone(), slot, which)
                    .ok_or_else(|| anyhow!("sleep board has no slot {slot}"))
            };
            xhat.set_doorbell(bell(id as usize, Counter::Stream)?);
            telemetry.set_doorbell(bell(id as usize, Counter::Telemetry)?);
            clock.set_doorbell(bell(slots - 1, Counter::Stream)?);
            for sub in &mut neighbours {
                sub.set_doorbell(bell(sub.agent() as usize, Counter::Stream)?);
            }
        }
        let coordinator = Waker::to_coordinator(node, topo).context("coordinator waker")?;
        control
            .send(ControlKind::Ready, 0, 0)
            .context("reporting ready")?;
        coordinator.wake().context("waking the coordinator")?;
        tracing::debug!(agent = id + 1, neighbours = cfg.neighbours.len(), "ready");
        let network = Self {
            _node: node,
            id,
            n,
            clock,
            pending: VecDeque::new(),
            neighbours,
            xhat,
            readers,
            board: board.clone(),
            coordinator_slot: slots - 1,
            telemetry,
            coordinator,
            control,
            have: Vec::new(),
            sample: vec![0.0; n],
        };
        Ok(Connected {
            network,
            listener,
            board,
            slots,
        })
    }

    /// The sleep flag of `slot`: only a reader about to block needs a kernel wake-up (see
    /// ipc::SleepBoard).
    fn flag(&self, slot: usize) -> Option<&AtomicU32> {
        self.board.as_ref().and_then(|b| b.flag(slot))
    }

    /// Publishes this agent's estimate of (step, stage) and wakes the readers that block.
    pub fn publish_xhat(&mut self, step: u64, stage: u32, xhat: &[f64]) -> Result<(), AgentError> {
        self.xhat
            .publish(step, stage, xhat)
            .context("publishing the stage estimate")?;
        for (w, slot) in &self.readers {
            w.wake_if_blocking(self.flag(*slot))
                .context("waking a neighbour")?;
        }
        Ok(())
    }

    /// Publishes the telemetry of grid point `step` and wakes the coordinator if it blocks.
    pub fn publish_telemetry(&mut self, step: u64, telemetry: &[f64]) -> Result<(), AgentError> {
        self.telemetry
            .publish(step, 0, telemetry)
            .context("publishing telemetry")?;
        self.coordinator
            .wake_if_blocking(self.flag(self.coordinator_slot))
            .context("waking the coordinator")?;
        Ok(())
    }

    /// Best effort: tells the coordinator this agent gives up at `step`, and why (`code`);
    /// through both its sleep flag and its wake event, whichever it waits on.
    pub fn report_abort(&mut self, step: u64, code: u32) {
        let _ = self.control.send(ControlKind::Abort, step, code);
        if let Some(flag) = self.flag(self.coordinator_slot) {
            ipc::wake_sleeper(flag);
        }
        let _ = self.coordinator.wake();
    }

    /// After a failure this agent reported: waits until the coordinator stops the run (the abort
    /// on the clock), bounded by the stall timeout. Meanwhile this agent's ports, and so its
    /// shared memory, stay open: a publisher's data segment goes with its process, and a reader
    /// that had not yet mapped it (the coordinator's telemetry reader when the failure comes
    /// at the first grid point) would find the segment gone instead of the samples and the
    /// abort waiting in it.
    pub fn await_stop(&mut self, waiting: &mut Waiting) -> Result<(), AgentError> {
        let clock = &mut self.clock;
        let pending = &mut self.pending;
        waiting.wait(|| {
            Self::drain_clock(clock, pending)?;
            Ok(pending.drain(..).any(|e| e.is_none()).then_some(()))
        })
    }

    /// Moves newly published clock entries into `pending`; `None` marks an abort.
    fn drain_clock(
        clock: &mut ClockSubscriber,
        pending: &mut VecDeque<Option<ClockEntry>>,
    ) -> Result<(), AgentError> {
        while let Some(w) = clock.try_next().context("reading the clock")? {
            let entry = bootstrap::from_wire(&w)
                .map_err(|k| anyhow!("the clock sent an entry of unknown kind {k}"))?;
            pending.push_back(entry);
        }
        Ok(())
    }

    /// The next clock entry; `None` when the coordinator aborts the run.
    pub fn next_clock_entry(
        &mut self,
        waiting: &mut Waiting,
    ) -> Result<Option<ClockEntry>, AgentError> {
        let clock = &mut self.clock;
        let pending = &mut self.pending;
        waiting.wait(|| {
            Self::drain_clock(clock, pending)?;
            Ok(pending.pop_front())
        })
    }

    /// Publishes sample `k` of this (sampled) agent's x̂: once per sampling instant, not per
    /// stage.
    pub fn publish_sample(&mut self, k: u64, xhat: &[f64]) -> Result<(), AgentError> {
        self.publish_xhat(k, SAMPLE_STAGE, xhat)
    }

    /// Hands every sample the sampled neighbours have published to `stepper`, in order, until
    /// none that arrives by grid time `t` is missing (a receiver waits for nothing else, so it
    /// may run ahead of a sender by the link's delay); false on abort. A sample out of order or
    /// a gap in a stream is an error, never used.
    pub fn receive_samples(
        &mut self,
        waiting: &mut Waiting,
        stepper: &mut AgentStepper,
        t: f64,
    ) -> Result<bool, AgentError> {
        let subs = &mut self.neighbours;
        let clock = &mut self.clock;
        let pending = &mut self.pending;
        let buf = &mut self.sample;
        let id = self.id;
        waiting.wait(|| {
            let mut missing = false;
            for (slot, sub) in subs.iter_mut().enumerate() {
                if stepper.exchanges_stages(slot) {
                    continue;
                }
                while let Some(h) = sub
                    .try_next_into(buf)
                    .context("reading a neighbour's sample")?
                {
                    let want = stepper.next_sample(slot);
                    if h.stage != SAMPLE_STAGE || h.step != want {
                        return Err(unexpected(id, sub, &format!("sample {want}"), &h));
                    }
                    stepper.push_sample(slot, h.step, buf)?;
                }
                missing |= stepper.required_sample(slot, t).is_some();
            }
            if !missing {
                return Ok(Some(true));
            }
            Self::drain_clock(clock, pending)?;
            if pending.iter().any(Option::is_none) {
                return Ok(Some(false));
            }
            Ok(None)
        })
    }

    /// Reads the estimate of (step, stage) of every neighbour `wanted(slot)` names into `buf`
    /// (neighbour order, n values at each multiple of `stride`); false on abort.
    pub fn gather(
        &mut self,
        waiting: &mut Waiting,
        step: u64,
        stage: u32,
        (buf, stride): (&mut [f64], usize),
        wanted: impl Fn(usize) -> bool,
    ) -> Result<bool, AgentError> {
        let n = self.n;
        let have = &mut self.have;
        have.clear();
        have.extend((0..self.neighbours.len()).map(|slot| !wanted(slot)));
        let subs = &mut self.neighbours;
        let clock = &mut self.clock;
        let pending = &mut self.pending;
        let id = self.id;
        waiting.wait(|| {
            for (slot, sub) in subs.iter_mut().enumerate() {
                if have[slot] {
                    continue;
                }
                if let Some(h) = sub
                    .try_next_into(&mut buf[slot * stride..slot * stride + n])
                    .context("reading a neighbour's estimate")?
                {
                    if h.step != step || h.stage != stage {
                        return Err(unexpected(
                            id,
                            sub,
                            &format!("step {step} stage {stage}"),
                            &h,
                        ));
                    }
                    have[slot] = true;
                }
            }
            if have.iter().all(|&h| h) {
                return Ok(Some(true));
            }
            Self::drain_clock(clock, pending)?;
            if pending.iter().any(Option::is_none) {
                return Ok(Some(false));
            }
            Ok(None)
        })
    }
}

/// A neighbour's estimate that is not the one due next: a gap, a reordering, or a sample where a
/// stage estimate was due (or the reverse). Never used.
fn unexpected(id: u32, sub: &XhatSubscriber, want: &str, h: &ipc::XhatHeader) -> AgentError {
    anyhow!(
        "agent {}: expected {want} from agent {}, got step {} stage {}",
        id + 1,
        sub.agent() + 1,
        h.step,
        h.stage
    )
    .into()
}
