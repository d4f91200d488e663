//! One run of the coordinator from its arguments to its summary: the scenario (handed over by
//! `ptbc run`, or loaded for a coordinator started by hand), the run's services, admission,
//! the run phase (module `drive`) and the result files' summary.

use crate::admission::{self, Admission};
use crate::args::Args;
use crate::clock_feed::{ClockFeed, Pace};
use crate::clock_window::ClockWindow;
use crate::collection::Collector;
use crate::control::ControlReader;
use crate::peer_watch::PeerWatch;
use crate::readers::MetricsOut;
use crate::stop::Stop;
use crate::{run_info, say};
use anyhow::{Context, anyhow};
use ptbc_numerics::results::{Execution, RegimeStats, ResultWriter, Status, WaitStats, WaitTally};
use ptbc_numerics::{Clock, Scenario, TelemetryLayout};
use ptbc_runtime::bootstrap::{self, ResolvedScenario};
use ptbc_runtime::ipc::{
    self, ClockPublisher, ConfigServer, ControlSubscriber, Counter, Doorbell, PortCounts, Regime,
    RegimeCell, RegimeChooser, RunError, RunId, SleepBoard, SpinAdapt, TelemetrySubscriber,
    Topology, WaitStrategy, WakeListener,
};
use std::io::Read;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// What a run is: decided before any service exists.
#[derive(Debug)]
pub struct Plan {
    pub run: RunId,
    pub strategy: WaitStrategy,
    pub scenario: Scenario,
    pub clock: Clock,
    pub topo: Topology,
}

impl Plan {
    /// Setup errors (bad input, limits) exit 2.
    pub fn new(args: &Args) -> anyhow::Result<Self> {
        let run: RunId = args
            .process
            .run_id
            .parse()
            .map_err(|e| anyhow!("--run-id: {e}"))?;
        let strategy = args.process.wait.strategy();
        let (scenario, clock) = load_scenario(args)?;
        if scenario.n_agents() != args.process.agents as usize {
            anyhow::bail!(
                "--agents {} does not match the scenario's network.agents = {}",
                args.process.agents,
                scenario.n_agents()
            );
        }
        let topo = bootstrap::topology(&scenario, args.window.max(2))?;
        ipc::ensure_fd_limit(ipc::estimate_fds(&PortCounts::coordinator(&topo)))?;
        Ok(Self {
            run,
            strategy,
            scenario,
            clock,
            topo,
        })
    }
}

/// A failure of the run that is not bad input: exit 1, not 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct RunFailure(pub String);

/// Exit code of an error that ended the coordinator before a summary: 1 for a failure of the
/// run (the result files cannot be written, the start-up timed out, the machine has no iceoryx2
/// node or root for this user), 2 for bad input.
pub fn exit_code_for(e: &anyhow::Error) -> u8 {
    let failure = e.chain().any(|c| {
        c.downcast_ref::<RunFailure>().is_some()
            || c.downcast_ref::<ptbc_numerics::results::ResultsError>()
                .is_some()
            || c.downcast_ref::<RunError>().is_some()
    });
    if failure { 1 } else { 2 }
}

/// Who started this coordinator, and its state, for a start-up that timed out: ", and ptbc
/// run (pid P), which starts the agents, is stopped (SIGSTOP)" or nothing.
fn launcher_state(args: &Args) -> String {
    if !args.launched {
        return String::new();
    }
    let parent = std::os::unix::process::parent_id();
    match ptbc_runtime::procfs::state(parent) {
        Some('T') | Some('t') => format!(
            "; ptbc run (pid {parent}), which hands over the scenario and starts the agents, is \
             stopped (SIGSTOP)"
        ),
        _ => String::new(),
    }
}

/// Stdin to its end, within the start-up limit: a launcher that is stopped (or gone without
/// closing the pipe) must not hold the coordinator forever.
fn read_stdin_within(args: &Args) -> anyhow::Result<Vec<u8>> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name("stdin".into())
        .spawn(move || {
            let mut bytes = Vec::new();
            let read = std::io::stdin()
                .lock()
                .read_to_end(&mut bytes)
                .map(|_| bytes);
            let _ = tx.send(read);
        })
        .context("--resolved-stdin: starting the reader of stdin")?;
    let limit = Duration::from_secs_f64(args.startup_timeout.max(0.1));
    match rx.recv_timeout(limit) {
        Ok(read) => read.context("--resolved-stdin: reading the resolved scenario from stdin"),
        Err(_) => Err(RunFailure(format!(
            "the scenario did not arrive on stdin within {} s (--startup-timeout){}",
            args.startup_timeout,
            launcher_state(args)
        ))
        .into()),
    }
}

/// The scenario `ptbc run` resolved (on stdin) with the clock it walked, or the one the command
/// line names and its clock.
fn load_scenario(args: &Args) -> anyhow::Result<(Scenario, Clock)> {
    if !args.resolved_stdin {
        let scenario =
            bootstrap::load_scenario(args.scenario.as_deref(), args.no_disturbance, &args.disturb)?;
        // The step scale `ptbc run` would hand over (solver.tolerance).
        let clock = Clock::new(&scenario)?;
        return Ok(ptbc_numerics::simulate::choose_steps(
            &scenario,
            clock,
            || false,
        )?);
    }
    let bytes = read_stdin_within(args)?;
    let resolved = ResolvedScenario::decode(&bytes)
        .context("--resolved-stdin: stdin does not hold a scenario resolved by `ptbc run`")?;
    Ok(resolved.scenario_and_clock()?)
}

/// A [`Doorbell`] of the sleep board.
fn doorbell(board: &Arc<SleepBoard>, slot: usize, which: Counter) -> anyhow::Result<Doorbell> {
    Doorbell::new(board.clone(), slot, which)
        .ok_or_else(|| anyhow!("sleep board has no slot {slot}"))
}

/// The coordinator while the run goes on.
#[derive(Debug)]
pub struct Session<'a> {
    pub(crate) plan: &'a Plan,
    pub(crate) admission: Admission,
    pub(crate) control: ControlReader,
    pub(crate) listener: WakeListener,
    /// The publication counters that spare empty receives, and one flag per waiter (agents
    /// 0..N−1, this coordinator at N): wake only who is blocking.
    pub(crate) board: Arc<SleepBoard>,
    pub(crate) adapt: SpinAdapt,
    /// The run's wait regime on the sleep board, for `spin-block`; chosen from the start of
    /// the run phase on.
    pub(crate) regime: Option<(RegimeCell, Option<RegimeChooser>)>,
    pub(crate) feed: ClockFeed<'a>,
    /// The grid points published and not yet written, walked from the clock's cursor.
    pub(crate) points: ClockWindow,
    pub(crate) collector: Collector,
    pub(crate) watch: PeerWatch,
}

/// The run's services, created in this order before anything is written.
struct Ports {
    board: Arc<SleepBoard>,
    subs: Vec<TelemetrySubscriber>,
    clock: ClockPublisher,
    server: ConfigServer,
    control: ControlSubscriber,
    listener: WakeListener,
    metrics: MetricsOut,
}

impl Ports {
    fn create(
        node: &ipc::Node,
        plan: &Plan,
        telemetry_len: usize,
        max_reply: usize,
        readers: u32,
    ) -> anyhow::Result<Self> {
        let topo = &plan.topo;
        let n = topo.n_agents() as usize;
        let board = Arc::new(SleepBoard::create(plan.run, n + 1)?);
        let mut subs = Vec::with_capacity(n);
        for i in 0..n {
            let mut sub = TelemetrySubscriber::create(node, topo, i as u32, telemetry_len)?;
            sub.set_doorbell(doorbell(&board, i, Counter::Telemetry)?);
            subs.push(sub);
        }
        let mut clock = ClockPublisher::create(node, topo)?;
        clock.set_doorbell(doorbell(&board, n, Counter::Stream)?);
        Ok(Self {
            board,
            subs,
            clock,
            server: ConfigServer::create(
                node,
                plan.run,
                n as u32,
                bootstrap::EXTRA_READERS,
                max_reply,
            )?,
            control: ControlSubscriber::create(plan.run, topo)?,
            listener: WakeListener::for_coordinator(node, topo)?,
            metrics: MetricsOut::create(node, topo, plan.run, readers)?,
        })
    }
}

impl<'a> Session<'a> {
    /// Creates the run's services and the result files, then tells the launcher `ready`.
    pub fn open(plan: &'a Plan, node: &'a ipc::Node, args: &Args) -> anyhow::Result<Self> {
        let (scenario, topo) = (&plan.scenario, &plan.topo);
        let n = scenario.n_agents();
        let replies = admission::encode_bootstraps(scenario, topo, args.stall_timeout_ms())?;
        let max_reply = replies.iter().map(Vec::len).max().unwrap_or(0);
        let telemetry_len = TelemetryLayout::of(scenario).len();
        let ports = Ports::create(node, plan, telemetry_len, max_reply, args.wait_for_readers)
            .context("creating the coordinator's services")?;
        let mut writer = ResultWriter::create(&args.out, scenario, &plan.clock)?;
        ptbc_record::mcap_file::remove_stale(&args.out);
        if args.mcap {
            writer.add_sink(Box::new(
                ptbc_record::McapRecorder::create(&args.out, scenario)
                    .context("creating the MCAP recording")?,
            ));
        }
        if let Some(addr) = args.foxglove {
            let server = ptbc_record::LiveServer::start(addr, scenario)?;
            tracing::info!(addr = %server.addr(), "Foxglove WebSocket server listening");
            writer.add_sink(Box::new(server));
        }
        // Outside readers (examples/python/live_metrics.py) find the run id here while it runs.
        run_info::write(&args.out, plan.run, scenario, &plan.clock)?;
        say(&format!("ready {}", plan.run));
        tracing::info!(run = %plan.run, agents = n, points = plan.clock.len(), "coordinator ready");
        let progress_timeout = Duration::from_secs_f64(args.progress_timeout.max(0.1));
        let regime = matches!(plan.strategy, WaitStrategy::SpinThenBlock { .. })
            .then(|| RegimeCell::new(ports.board.clone(), n))
            .flatten();
        Ok(Self {
            plan,
            admission: Admission::new(ports.server, replies),
            control: ControlReader::new(ports.control, n),
            listener: ports.listener,
            board: ports.board.clone(),
            adapt: SpinAdapt::for_processes(n + 1).with_regime(regime.clone()),
            regime: regime.map(|cell| (cell, None)),
            feed: ClockFeed::new(
                node,
                topo,
                ports.clock,
                ports.board,
                args.pace.map(Pace::new),
            ),
            points: ClockWindow::new(
                &plan.clock,
                topo.clock_window() as usize,
                scenario.solver.scheme.stages(),
            ),
            collector: Collector::new(ports.subs, telemetry_len, writer, ports.metrics),
            watch: PeerWatch::new(plan.run, n, progress_timeout),
        })
    }
}

impl Session<'_> {
    /// The agents' wait counts (as they last published them on the sleep board) and this
    /// coordinator's own.
    /// Lets the regime chooser see the rounds done so far, and publishes its new choice.
    pub(crate) fn update_regime(&mut self) {
        let Some((cell, chooser)) = &mut self.regime else {
            return;
        };
        let now = Instant::now();
        let chooser = chooser.get_or_insert_with(|| RegimeChooser::new(now));
        if let Some(r) = chooser.update(now, self.points.rounds()) {
            cell.set(r);
            tracing::debug!(
                regime = r.name(),
                rounds = self.points.rounds(),
                "wait regime"
            );
        }
    }

    fn wait_stats(&self) -> WaitStats {
        let mut agents = WaitTally::default();
        for i in 0..self.plan.topo.n_agents() as usize {
            agents += self.board.tally(i);
        }
        let regime = self.regime.as_ref().and_then(|(_, c)| c.as_ref());
        WaitStats {
            agents,
            coordinator: self.adapt.tally(),
            regime: regime.map(|c| RegimeStats {
                poll_s: c.time_in[Regime::Poll as usize].as_secs_f64(),
                block_s: c.time_in[Regime::Block as usize].as_secs_f64(),
                switches: c.switches,
                last: c.current().name().into(),
            }),
        }
    }
}

/// Runs the coordinator: setup errors return `Err` (exit 2); everything after the result files
/// exist ends in a summary with a status.
pub fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let launched = Instant::now();
    let plan = Plan::new(args)?;
    let node = ipc::create_node(plan.run, ipc::COORDINATOR_NODE)?;
    let mut session = Session::open(&plan, &node, args)?;
    let start = Instant::now();
    let admitted = session
        .admission
        .admit(
            &mut session.control,
            &mut session.watch,
            args.startup_timeout,
        )
        .map_err(|stop| match stop {
            // Agents that never came: say whether the launcher, which starts them, is stopped.
            Stop::Failed(why) if session.watch.pids.iter().all(|&p| p == 0) => {
                Stop::Failed(format!("{why}{}", launcher_state(args)))
            }
            other => other,
        });
    let admitted = admitted.and_then(|()| {
        let deadline = start + Duration::from_secs_f64(args.startup_timeout.max(0.1));
        session
            .collector
            .metrics
            .wait_for_readers(&session.watch, deadline, args.startup_timeout)
    });
    let startup_s = admitted.is_ok().then(|| launched.elapsed().as_secs_f64());
    let phase = Instant::now();
    let outcome = admitted.and_then(|()| session.drive());
    let timing = Timing {
        wall_s: start.elapsed().as_secs_f64(),
        startup_s,
        run_phase_s: startup_s.map(|_| phase.elapsed().as_secs_f64()),
    };
    finish(&mut session, outcome, timing, args.launched)
}

struct Timing {
    wall_s: f64,
    startup_s: Option<f64>,
    run_phase_s: Option<f64>,
}

/// Why the run failed: to `ptbc run` on the line protocol (it reports it), or to stderr.
pub fn tell_failure(launched: bool, reason: &str) {
    if launched {
        say(&format!("failed {}", reason.replace('\n', " ")));
    } else {
        bootstrap::eprint_line(&format!("ptbc-coordinator: {reason}"));
    }
}

/// Stops the agents after a failure, writes summary.json, and says `done` to the launcher.
fn finish(
    session: &mut Session<'_>,
    outcome: Result<(), Stop>,
    timing: Timing,
    launched: bool,
) -> anyhow::Result<ExitCode> {
    let plan = session.plan;
    let (scenario, clock) = (&plan.scenario, &plan.clock);
    let (status, reason, code) = match &outcome {
        Ok(()) => (Status::Completed, None, ExitCode::SUCCESS),
        Err(Stop::Interrupted(sig)) => (
            Status::Interrupted,
            Some(format!("interrupted by signal {sig}")),
            ExitCode::from((128 + sig).clamp(0, 255) as u8),
        ),
        Err(Stop::Failed(why)) => (Status::Failed, Some(why.clone()), ExitCode::from(1)),
        // Not a signal: the run did not complete, so `ptbc run` exits 1 as for a failure.
        Err(Stop::Requested(why)) => (Status::Interrupted, Some(why.clone()), ExitCode::from(1)),
    };
    let stopped_at_unix_s = outcome.is_err().then(|| {
        SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64())
    });
    if outcome.is_err() {
        session.feed.abort_agents();
    }
    let mut writer = session
        .collector
        .take_writer()
        .ok_or_else(|| anyhow!("result writer missing"))?;
    // The error estimate's coarse pass, as `ptbc simulate` makes it (so the same numbers), but
    // after the agents are done: beside them it would take their cores and stall the lock-step
    // (measured: 50 agents on 2 loaded cores, no progress for 4 s).
    writer.add_coarse_pass(ptbc_numerics::simulate::coarse_pass(scenario));
    let written = writer.finish(
        scenario,
        clock,
        status,
        reason.clone(),
        timing.wall_s,
        Execution {
            mode: "run".into(),
            agent_pids: session.watch.pids.clone(),
            coordinator_pid: Some(std::process::id()),
            run_id: Some(plan.run.to_string()),
            wait_strategy: Some(format!("{:?}", plan.strategy)),
            startup_s: timing.startup_s,
            run_phase_s: timing.run_phase_s,
            exchange_rounds: Some(session.points.rounds()),
            stopped_at_unix_s,
            waits: Some(session.wait_stats()),
        },
    );
    let summary = match written {
        Ok(s) => s,
        Err(e) => {
            // The launcher tries the summary again and says whether it could write it.
            let why = match reason {
                Some(r) if launched => r,
                Some(r) => format!("{r}; summary.json not written: {e}"),
                None => e.to_string(),
            };
            return Err(RunFailure(why).into());
        }
    };
    // A write that failed at the end fails a run that was otherwise complete.
    let code = match (summary.status, code) {
        (Status::Failed, c) if c == ExitCode::SUCCESS => ExitCode::from(1),
        (_, c) => c,
    };
    if let Some(r) = &summary.reason {
        tell_failure(launched, r);
    }
    say(&format!(
        "done {}",
        serde_json::to_string(&summary.status).unwrap_or_default()
    ));
    Ok(code)
}
