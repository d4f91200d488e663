//! `ptbc-agent`: one agent of the network as its own OS process. It asks the coordinator for
//! its configuration, simulates its own plant and exosystem, runs its own state observer,
//! disturbance observer and protocol with the shared step function, publishes its estimate x̂
//! at every stage, reads only its graph neighbours' estimates, and reports telemetry.
//!
//! Exit codes: 0 finished, 1 failed (also: the coordinator died), 2 bad arguments, rejected by
//! the coordinator, `--agents` not matching the run, or no such run (nobody answered within
//! `--connect-timeout`), 3 stopped by the coordinator (abort), 128 + signal when interrupted.

use anyhow::{Context, Result, anyhow};
use clap::Parser;
use ptbc_numerics::agent::{AgentStepper, StepError};
use ptbc_numerics::clock::{ClockEntry, StepKind};
use ptbc_runtime::bootstrap::{self, AgentBootstrap, abort_code};
use ptbc_runtime::ipc::{
    self, ClockSubscriber, ControlKind, ControlPublisher, Counter, Doorbell, HandshakeError,
    PeerState, RunId, SleepBoard, SpinAdapt, TelemetryPublisher, WaitError, WaitStrategy,
    WakeListener, Waker, XhatPublisher, XhatSubscriber,
};
use ptbc_runtime::wait_args::WaitArgs;
use ptbc_runtime::{procfs, signals};
use std::collections::VecDeque;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, Parser)]
#[command(
    name = "ptbc-agent",
    version,
    about = "One agent process of a ptbc network (started by `ptbc run`; can be started by hand to join a run)",
    after_help = "Example:\n  ptbc-agent --run-id 0123456789abcdef --agent 3 --agents 10"
)]
struct Args {
    /// The run to join (16 hex digits, printed by `ptbc run` and the coordinator).
    #[arg(long)]
    run_id: String,
    /// This agent's number, 1-based as in the scenario.
    #[arg(long)]
    agent: u32,
    /// Number of agents in the run.
    #[arg(long)]
    agents: u32,
    #[command(flatten)]
    wait: WaitArgs,
    /// How long to wait for the coordinator to answer the config request, in seconds.
    #[arg(long, default_value_t = 30.0)]
    connect_timeout: f64,
    /// The coordinator's pid, if known (`ptbc run` passes it): its liveness is then checked in
    /// /proc during the handshake instead of by listing the run's iceoryx2 nodes.
    #[arg(long)]
    coordinator_pid: Option<u32>,
}

/// How the agent ended.
enum Outcome {
    Finished,
    Aborted,
}

#[derive(Debug, thiserror::Error)]
enum AgentError {
    #[error("rejected by the coordinator: {0}")]
    Rejected(String),
    #[error("{0}")]
    BadArgs(String),
    /// Nobody serves the run's `config` service: wrong run id, or the run is over.
    #[error("{0}")]
    NoSuchRun(String),
    #[error(transparent)]
    Step(#[from] StepError),
    #[error("the coordinator is gone ({0}); stopping")]
    CoordinatorGone(String),
    #[error("interrupted by signal {0}")]
    Interrupted(i32),
    /// The whole chain of causes, not only the outermost context.
    #[error("{0:#}")]
    Other(#[from] anyhow::Error),
}

fn main() -> ExitCode {
    let args = match Args::try_parse() {
        Ok(a) => a,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { 2 } else { 0 });
        }
    };
    bootstrap::init_logging("warn");
    signals::install();
    match run(&args) {
        Ok(Outcome::Finished) => ExitCode::SUCCESS,
        Ok(Outcome::Aborted) => {
            tracing::info!(agent = args.agent, "stopped by the coordinator");
            ExitCode::from(3)
        }
        Err(e) => {
            bootstrap::eprint_line(&format!("ptbc-agent {}: error: {e:#}", args.agent));
            ExitCode::from(match e {
                AgentError::Rejected(_) | AgentError::BadArgs(_) | AgentError::NoSuchRun(_) => 2,
                AgentError::Interrupted(s) => (128 + s).clamp(0, 255) as u8,
                _ => 1,
            })
        }
    }
}

fn run(args: &Args) -> Result<Outcome, AgentError> {
    let run: RunId = args
        .run_id
        .parse()
        .map_err(|e| AgentError::BadArgs(format!("--run-id: {e}")))?;
    if args.agent == 0 {
        return Err(AgentError::BadArgs(
            "--agent: agents are numbered from 1".into(),
        ));
    }
    if args.agent > args.agents {
        return Err(AgentError::BadArgs(format!(
            "--agent {} is beyond --agents {}: agents are numbered 1..={}",
            args.agent, args.agents, args.agents
        )));
    }
    let strategy = args.wait.strategy();
    if !(args.connect_timeout.is_finite() && args.connect_timeout > 0.0) {
        return Err(AgentError::BadArgs(
            "--connect-timeout must be a positive number of seconds".into(),
        ));
    }
    let result = join(args, run, strategy);
    if matches!(result, Err(AgentError::NoSuchRun(_))) {
        // This process created the run's namespace itself; leave nothing behind. Refused (and
        // harmless) should a process of that run be alive after all.
        if let Err(e) = ipc::remove_run_resources(run) {
            tracing::debug!("not removing the files of run {run}: {e}");
        }
    }
    result
}

/// Runs with a live coordinator on this machine, for the "no such run" message.
fn live_runs(except: RunId) -> Vec<String> {
    ipc::list_runs()
        .unwrap_or_default()
        .into_iter()
        .filter(|&r| r != except)
        .filter(|&r| {
            matches!(
                ipc::peer_state(r, ipc::COORDINATOR_NODE),
                Ok(Some(PeerState::Alive))
            )
        })
        .map(|r| r.to_string())
        .collect()
}

fn join(args: &Args, run: RunId, strategy: WaitStrategy) -> Result<Outcome, AgentError> {
    let id = args.agent - 1;
    let node = ipc::create_node(run, &ipc::agent_node_name(id))
        .with_context(|| format!("creating the iceoryx2 node of agent {}", args.agent))?;
    let timeout = Duration::from_secs_f64(args.connect_timeout);
    let mut watch = CoordinatorWatch::new(run, args.coordinator_pid);
    // The coordinator may start after us (a hand-started agent); once seen, its death ends
    // the wait at once.
    let give_up = || watch.check().err();
    let (boot, lease): (AgentBootstrap, ipc::ConfigLease) = match ipc::request_config_checked(
        &node,
        run,
        args.agents,
        bootstrap::EXTRA_READERS,
        id,
        timeout,
        give_up,
    ) {
        Ok(b) => b,
        Err(HandshakeError::Rejected { message, .. }) => return Err(AgentError::Rejected(message)),
        Err(e @ HandshakeError::AgentCountMismatch { .. }) => {
            return Err(AgentError::BadArgs(format!("cannot join run {run}: {e}")));
        }
        Err(HandshakeError::GaveUp { reason, .. }) => {
            return Err(AgentError::CoordinatorGone(format!(
                "{reason} (during the config handshake)"
            )));
        }
        Err(HandshakeError::Timeout {
            server_seen: false,
            waited,
            ..
        }) => {
            let others = live_runs(run);
            return Err(AgentError::NoSuchRun(format!(
                "no coordinator of run {run} answered within {:.1} s: no such run is going on \
                 here; check --run-id (`ptbc run` logs it at start-up, summary.json has it){}",
                waited.as_secs_f64(),
                if others.is_empty() {
                    " — no ptbc run is going on right now".to_owned()
                } else {
                    format!(" — runs going on now: {}", others.join(", "))
                }
            )));
        }
        Err(e) => {
            return Err(anyhow!(e)
                .context(format!(
                    "asking the coordinator of run {run} for the configuration of agent {}",
                    args.agent
                ))
                .into());
        }
    };
    let actual = boot.topology.n_agents();
    if actual != args.agents {
        return Err(AgentError::BadArgs(format!(
            "--agents {} does not match run {run}, which has {actual} agents",
            args.agents
        )));
    }
    if watch.pid.is_none() {
        watch.pid =
            procfs::stat(boot.coordinator_pid).map(|s| (boot.coordinator_pid, s.start_time));
    }
    let outcome = Network::connect(&node, run, boot, strategy, watch)?.run();
    drop(lease);
    outcome
}

/// Whether the coordinator is still there. Once its process is known (pid and start time, so a
/// reused pid is not mistaken for it), checking is one small read of /proc; before that the
/// run's nodes are listed, which reads every node's files (N agents do this at once).
struct CoordinatorWatch {
    run: RunId,
    pid: Option<(u32, u64)>,
    seen: bool,
}

impl CoordinatorWatch {
    fn new(run: RunId, pid: Option<u32>) -> Self {
        let pid = pid.and_then(|p| procfs::stat(p).map(|s| (p, s.start_time)));
        Self {
            run,
            seen: pid.is_some(),
            pid,
        }
    }

    /// `Err(why)` when the coordinator has died or left.
    fn check(&mut self) -> Result<(), String> {
        if let Some((pid, started)) = self.pid {
            return match procfs::stat(pid) {
                Some(s) if s.start_time == started && !s.has_ended() => Ok(()),
                _ => Err(format!("its process (pid {pid}) has ended")),
            };
        }
        let nodes = match ipc::list_nodes(self.run) {
            Ok(n) => n,
            Err(e) => {
                tracing::warn!("cannot check the coordinator's liveness: {e}");
                return Ok(());
            }
        };
        let mine: Vec<_> = nodes
            .iter()
            .filter(|n| n.name == ipc::COORDINATOR_NODE)
            .collect();
        if let Some(alive) = mine.iter().find(|n| n.state == PeerState::Alive) {
            self.seen = true;
            self.pid = alive
                .pid
                .and_then(|p| u32::try_from(p).ok())
                .and_then(|p| procfs::stat(p).map(|s| (p, s.start_time)));
            return Ok(());
        }
        match mine.first().map(|n| n.state) {
            // Transient (node being torn down) or not ours to judge: the timeouts still bound
            // the wait.
            Some(PeerState::Inaccessible | PeerState::Undefined) => Ok(()),
            Some(state) => Err(format!("its node is {state:?}")),
            None if self.seen => Err("its node has left".into()),
            None => Ok(()),
        }
    }
}

/// Everything agent i holds while running.
struct Network<'n> {
    _node: &'n ipc::Node,
    id: u32,
    waiting: Waiting,
    stepper: AgentStepper,
    clock: ClockSubscriber,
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
    /// Grid point being worked on, for the abort report.
    step: u64,
    /// Which neighbours' estimates of the current stage are in (kept to spare an allocation
    /// per stage).
    have: Vec<bool>,
}

impl<'n> Network<'n> {
    fn connect(
        node: &'n ipc::Node,
        run: RunId,
        boot: AgentBootstrap,
        strategy: WaitStrategy,
        watch: CoordinatorWatch,
    ) -> Result<Self, AgentError> {
        let cfg = &boot.config;
        let topo = &boot.topology;
        let id = cfg.id as u32;
        let stepper =
            AgentStepper::new(cfg).context("building the agent from its configuration")?;
        let n = cfg.n;
        // Subscribers first: every reader must exist before the first sample is sent, since
        // nothing relies on history.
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
        let mut telemetry = TelemetryPublisher::create(node, topo, id, stepper.layout().len())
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
        let mut control = ControlPublisher::create(node, topo, id).context("control publisher")?;
        control
            .send(ControlKind::Ready, 0, 0)
            .context("reporting ready")?;
        coordinator.wake().context("waking the coordinator")?;
        tracing::debug!(agent = id + 1, neighbours = cfg.neighbours.len(), "ready");
        Ok(Self {
            _node: node,
            id,
            waiting: Waiting {
                listener,
                strategy,
                stall: Duration::from_millis(boot.stall_timeout_ms),
                board: board.clone(),
                slot: id as usize,
                adapt: SpinAdapt::for_processes(slots),
                coordinator: watch,
            },
            stepper,
            clock,
            pending: VecDeque::new(),
            neighbours,
            xhat,
            readers,
            board,
            coordinator_slot: slots - 1,
            telemetry,
            coordinator,
            control,
            step: 0,
            have: Vec::new(),
        })
    }

    fn run(mut self) -> Result<Outcome, AgentError> {
        let result = self.run_grid();
        let a = &self.waiting.adapt;
        tracing::debug!(
            agent = self.id + 1,
            spin_hits = a.spin_hits,
            blocked = a.blocked,
            fallbacks = a.fallbacks,
            disturbed = a.disturbed_waits,
            typical_wait_us = a.typical_wait().as_micros() as u64,
            "waits"
        );
        if let Err(e) = &result {
            let code = match e {
                AgentError::Step(s) => bootstrap::step_error_code(s),
                AgentError::Interrupted(_) => abort_code::INTERRUPTED,
                AgentError::CoordinatorGone(_) => return result,
                _ => abort_code::UNSPECIFIED,
            };
            // Best effort: the coordinator names this agent and the reason.
            let _ = self.control.send(ControlKind::Abort, self.step, code);
            let _ = self.coordinator.wake();
        }
        result
    }

    /// Only a reader about to block needs a kernel wake-up (see ipc::SleepBoard).
    fn needs_wake(&self, slot: usize) -> bool {
        match self.board.as_ref().and_then(|b| b.flag(slot)) {
            Some(flag) => ipc::is_sleeping(flag),
            None => true,
        }
    }

    fn run_grid(&mut self) -> Result<Outcome, AgentError> {
        loop {
            let Some(entry) = self.next_clock_entry()? else {
                return Ok(Outcome::Aborted);
            };
            self.step = entry.index;
            self.stepper.begin(&entry);
            for stage in 0..self.stepper.stages(&entry) {
                self.xhat
                    .publish(entry.index, stage as u32, self.stepper.stage_xhat())
                    .context("publishing the stage estimate")?;
                for (w, slot) in &self.readers {
                    if self.needs_wake(*slot) {
                        w.wake().context("waking a neighbour")?;
                    }
                }
                if !self.gather(entry.index, stage as u32)? {
                    return Ok(Outcome::Aborted);
                }
                self.stepper.evaluate(&entry, stage)?;
                if stage == 0 {
                    self.telemetry
                        .publish(entry.index, 0, self.stepper.telemetry())
                        .context("publishing telemetry")?;
                    if self.needs_wake(self.coordinator_slot) {
                        self.coordinator.wake().context("waking the coordinator")?;
                    }
                }
            }
            if entry.kind == StepKind::Final {
                return Ok(Outcome::Finished);
            }
        }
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

    fn next_clock_entry(&mut self) -> Result<Option<ClockEntry>, AgentError> {
        let clock = &mut self.clock;
        let pending = &mut self.pending;
        let got = self.waiting.wait(|| {
            Self::drain_clock(clock, pending)?;
            Ok(pending.pop_front())
        })?;
        Ok(got)
    }

    /// Reads every neighbour's estimate of (step, stage) into the stepper; false on abort.
    fn gather(&mut self, step: u64, stage: u32) -> Result<bool, AgentError> {
        let n = self.stepper.layout().n;
        let have = &mut self.have;
        have.clear();
        have.resize(self.neighbours.len(), false);
        let subs = &mut self.neighbours;
        let buf = self.stepper.neighbour_xhat_mut();
        let clock = &mut self.clock;
        let pending = &mut self.pending;
        let id = self.id;
        let result = self.waiting.wait(|| {
                for (slot, sub) in subs.iter_mut().enumerate() {
                    if have[slot] {
                        continue;
                    }
                    if let Some(h) = sub
                        .try_next_into(&mut buf[slot * n..(slot + 1) * n])
                        .context("reading a neighbour's estimate")?
                    {
                        if h.step != step || h.stage != stage {
                            return Err(anyhow!(
                                "agent {}: expected step {step} stage {stage} from agent {}, got step {} stage {}",
                                id + 1,
                                sub.agent() + 1,
                                h.step,
                                h.stage
                            )
                            .into());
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
        })?;
        Ok(result)
    }
}

/// Waits cut in slices, checking between slices for signals and for the coordinator's death,
/// and giving up after `stall` without progress.
struct Waiting {
    listener: WakeListener,
    strategy: WaitStrategy,
    stall: Duration,
    board: Option<Arc<SleepBoard>>,
    slot: usize,
    adapt: SpinAdapt,
    coordinator: CoordinatorWatch,
}

impl Waiting {
    fn wait<T>(
        &mut self,
        mut ready: impl FnMut() -> Result<Option<T>, AgentError>,
    ) -> Result<T, AgentError> {
        let start = Instant::now();
        loop {
            if let Some(sig) = signals::received() {
                return Err(AgentError::Interrupted(sig));
            }
            let flag = self.board.as_ref().and_then(|b| b.flag(self.slot));
            match self.strategy.wait_with(
                &self.listener,
                bootstrap::WAIT_SLICE,
                flag,
                &mut self.adapt,
                &mut ready,
            ) {
                Ok(v) => return Ok(v),
                Err(WaitError::Condition(e)) => return Err(e),
                Err(WaitError::Wake(e)) => {
                    return Err(anyhow!(e).context("waiting for a wake-up").into());
                }
                Err(WaitError::Timeout { .. }) => {
                    self.coordinator
                        .check()
                        .map_err(AgentError::CoordinatorGone)?;
                    if start.elapsed() > self.stall {
                        return Err(AgentError::Other(anyhow!(
                            "no progress for {:?} although the coordinator is alive",
                            self.stall
                        )));
                    }
                }
            }
        }
    }
}
