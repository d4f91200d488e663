//! `ptbc-coordinator`: loads and validates the scenario, creates the run's services, admits the
//! agent processes and hands each its configuration and its part of the signed graph, publishes
//! the clock (grid points, step sizes, c and g at every stage) a bounded window ahead of the
//! slowest agent, collects every agent's telemetry and writes the result files — the same files
//! `ptbc simulate` writes. It also publishes the live `metrics` stream.
//!
//! Stdout carries a line protocol for `ptbc run`: `ready <run-id>`, then
//! `progress <done> <total> <t>` lines, then `done <status>`.
//! Exit codes: 0 completed, 1 failed, 2 bad input, 128 + signal when interrupted.

mod run_info;

use anyhow::{Context, anyhow};
use clap::Parser;
use ptbc_numerics::clock::Clock;
use ptbc_numerics::results::{Execution, ResultWriter, Status};
use ptbc_numerics::scenario::DisturbanceOverride;
use ptbc_numerics::{AgentConfig, Scenario};
use ptbc_runtime::bootstrap::{self, AgentBootstrap};
use ptbc_runtime::ipc::{
    self, ClockPublisher, ConfigServer, ControlKind, ControlSubscriber, Counter, Doorbell,
    MetricsPublisher, MetricsSample, PeerState, PortCounts, RunId, SleepBoard, SpinAdapt,
    TelemetrySubscriber, Topology, WaitError, WaitStrategy, WakeListener, Waker,
};
use ptbc_runtime::wait_args::WaitArgs;
use ptbc_runtime::{procfs, signals};
use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

#[derive(Debug, Parser)]
#[command(
    name = "ptbc-coordinator",
    version,
    about = "Coordinator process of a ptbc network (started by `ptbc run`)",
    after_help = "Example:\n  ptbc-coordinator --run-id 0123456789abcdef --agents 10 --out results/run"
)]
struct Args {
    #[arg(long)]
    run_id: String,
    /// Number of agents the launcher starts; must match the scenario.
    #[arg(long)]
    agents: u32,
    /// Scenario file (TOML). Default: the paper's Example 1.
    #[arg(long)]
    scenario: Option<PathBuf>,
    #[arg(long = "disturb", value_name = "AGENT[@ONSET][=d1,d2,...]")]
    disturb: Vec<DisturbanceOverride>,
    #[arg(long)]
    no_disturbance: bool,
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    wait: WaitArgs,
    /// Grid points the clock runs ahead of the slowest agent.
    #[arg(long, default_value_t = bootstrap::DEFAULT_WINDOW)]
    window: u32,
    /// Seconds without progress before a live agent counts as hung.
    #[arg(long, default_value_t = bootstrap::DEFAULT_PROGRESS_TIMEOUT.as_secs_f64())]
    progress_timeout: f64,
    /// Seconds for all agents to connect and report ready.
    #[arg(long, default_value_t = 60.0)]
    startup_timeout: f64,
}

/// Why the run stopped before its end.
#[derive(Debug, thiserror::Error)]
enum Stop {
    #[error("interrupted by signal {0}")]
    Interrupted(i32),
    #[error("{0}")]
    Failed(String),
}

impl From<anyhow::Error> for Stop {
    fn from(e: anyhow::Error) -> Self {
        Stop::Failed(format!("{e:#}"))
    }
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
    let parent = std::os::unix::process::parent_id();
    let code = match run(&args) {
        Ok(code) => code,
        Err(e) => {
            bootstrap::eprint_line(&format!("ptbc-coordinator: error: {e:#}"));
            ExitCode::from(2)
        }
    };
    if std::os::unix::process::parent_id() != parent
        && let Ok(run) = args.run_id.parse::<RunId>()
    {
        clean_up_without_launcher(run);
    }
    code
}

/// The launcher removes a run's iceoryx2 files once every process has ended. When it is gone
/// (killed; the coordinator then got SIGTERM through its parent-death signal), the coordinator
/// does it: it waits a little for the agents to leave, then removes the files, which iceoryx2
/// refuses while any node of the run is still alive.
fn clean_up_without_launcher(run: RunId) {
    let deadline = Instant::now() + Duration::from_secs(3);
    loop {
        let alive = ipc::list_nodes(run)
            .map(|nodes| nodes.iter().any(|n| n.state == PeerState::Alive))
            .unwrap_or(false);
        if !alive || Instant::now() >= deadline {
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    match ipc::remove_run_resources(run) {
        Ok(_) => tracing::info!(%run, "the launcher is gone; removed the run's files"),
        Err(e) => bootstrap::eprint_line(&format!(
            "ptbc-coordinator: the launcher is gone and the run's files could not be removed \
             ({e}); `ptbc clean` removes them later"
        )),
    }
}

fn say(line: &str) {
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}");
    let _ = out.flush();
}

/// Setup errors (bad input, limits) return Err and exit 2; everything after the result files
/// exist ends in a summary with a status.
fn run(args: &Args) -> anyhow::Result<ExitCode> {
    let launched = Instant::now();
    let run: RunId = args.run_id.parse().map_err(|e| anyhow!("--run-id: {e}"))?;
    let strategy = args.wait.strategy();
    let scenario =
        bootstrap::load_scenario(args.scenario.as_deref(), args.no_disturbance, &args.disturb)?;
    if scenario.n_agents() != args.agents as usize {
        anyhow::bail!(
            "--agents {} does not match the scenario's network.agents = {}",
            args.agents,
            scenario.n_agents()
        );
    }
    let clock = Clock::new(&scenario)?;
    let window = args.window.max(2);
    let topo = bootstrap::topology(&scenario, window)?;
    let need = ipc::estimate_fds(&PortCounts::coordinator(&topo));
    ipc::ensure_fd_limit(need)?;
    let node = ipc::create_node(run, ipc::COORDINATOR_NODE)?;
    let stall = stall_timeout_ms(args);
    let replies = (0..scenario.n_agents())
        .map(|i| ipc::encode_config(i as u32, &bootstrap(&scenario, &topo, i, stall)))
        .collect::<Result<Vec<_>, _>>()?;
    let max_reply = replies.iter().map(Vec::len).max().unwrap_or(0);
    let ports = Ports::create(&node, run, &topo, &scenario, max_reply)
        .context("creating the coordinator's services")?;
    let writer = ResultWriter::create(&args.out, &scenario, &clock)?;
    // Outside readers (examples/python/live_metrics.py) find the run id here while it runs.
    run_info::write(&args.out, run, &scenario, &clock)?;
    say(&format!("ready {run}"));
    tracing::info!(%run, agents = scenario.n_agents(), points = clock.len(), "coordinator ready");

    let mut session = Session {
        args,
        node: &node,
        run,
        strategy,
        scenario: &scenario,
        clock: &clock,
        topo: &topo,
        ports,
        writer: Some(writer),
        pids: vec![0; scenario.n_agents()],
        replies,
        done: 0,
        last_report: Instant::now(),
    };
    let start = Instant::now();
    let admitted = session.admit();
    let startup_s = admitted.is_ok().then(|| launched.elapsed().as_secs_f64());
    let phase = Instant::now();
    let outcome = admitted.and_then(|()| session.drive());
    let run_phase_s = startup_s.map(|_| phase.elapsed().as_secs_f64());
    let exchange_rounds: u64 = clock.entries()[..session.done]
        .iter()
        .map(|e| match e.kind {
            ptbc_numerics::StepKind::Step => scenario.solver.scheme.stages() as u64,
            _ => 1,
        })
        .sum();
    let (status, reason, code) = match &outcome {
        Ok(()) => (Status::Completed, None, ExitCode::SUCCESS),
        Err(Stop::Interrupted(sig)) => (
            Status::Interrupted,
            Some(format!("interrupted by signal {sig}")),
            ExitCode::from((128 + sig).clamp(0, 255) as u8),
        ),
        Err(Stop::Failed(why)) => (Status::Failed, Some(why.clone()), ExitCode::from(1)),
    };
    let stopped_at_unix_s = outcome.is_err().then(|| {
        SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64())
    });
    if outcome.is_err() {
        session.abort_agents();
    }
    let writer = session
        .writer
        .take()
        .ok_or_else(|| anyhow!("result writer missing"))?;
    let summary = writer.finish(
        &scenario,
        &clock,
        status,
        reason.clone(),
        start.elapsed().as_secs_f64(),
        Execution {
            mode: "run".into(),
            agent_pids: session.pids.clone(),
            coordinator_pid: Some(std::process::id()),
            run_id: Some(run.to_string()),
            wait_strategy: Some(format!("{strategy:?}")),
            startup_s,
            run_phase_s,
            exchange_rounds: Some(exchange_rounds),
            stopped_at_unix_s,
        },
    )?;
    if let Some(r) = &reason {
        bootstrap::eprint_line(&format!("ptbc-coordinator: {r}"));
    }
    say(&format!(
        "done {}",
        serde_json::to_string(&summary.status).unwrap_or_default()
    ));
    Ok(code)
}

struct Ports {
    server: ConfigServer,
    control: ControlSubscriber,
    telemetry: Vec<TelemetrySubscriber>,
    clock: ClockPublisher,
    listener: WakeListener,
    /// Wakers of the agents' events, made when first needed: agents seldom wait for the clock
    /// (it runs a window ahead), and opening N event services up front was a third of the
    /// coordinator's start-up at N = 100.
    agents: Vec<Option<Waker>>,
    metrics: MetricsPublisher,
    telemetry_len: usize,
    /// One flag per waiter (agents 0..N−1, this coordinator at N): wake only who is blocking;
    /// and the publication counters that spare empty receives.
    board: Arc<SleepBoard>,
    adapt: SpinAdapt,
}

impl Ports {
    fn create(
        node: &ipc::Node,
        run: RunId,
        topo: &Topology,
        scenario: &Scenario,
        max_reply: usize,
    ) -> anyhow::Result<Self> {
        let n = scenario.n_agents() as u32;
        let telemetry_len = 2 * scenario.m() + 5 * scenario.n();
        let board = Arc::new(SleepBoard::create(run, n as usize + 1)?);
        let bell = |slot: usize, which| {
            Doorbell::new(board.clone(), slot, which)
                .ok_or_else(|| anyhow!("sleep board has no slot {slot}"))
        };
        let mut telemetry = Vec::with_capacity(n as usize);
        for i in 0..n {
            let mut sub = TelemetrySubscriber::create(node, topo, i, telemetry_len)?;
            sub.set_doorbell(bell(i as usize, Counter::Telemetry)?);
            telemetry.push(sub);
        }
        let mut clock = ClockPublisher::create(node, topo)?;
        clock.set_doorbell(bell(n as usize, Counter::Stream)?);
        Ok(Self {
            server: ConfigServer::create(node, run, n, bootstrap::EXTRA_READERS, max_reply)?,
            control: ControlSubscriber::create(node, topo)?,
            telemetry,
            clock,
            listener: WakeListener::for_coordinator(node, topo)?,
            agents: (0..n).map(|_| None).collect(),
            metrics: MetricsPublisher::create(node, topo)?,
            telemetry_len,
            board,
            adapt: SpinAdapt::for_processes(n as usize + 1),
        })
    }
}

struct Session<'a> {
    args: &'a Args,
    node: &'a ipc::Node,
    run: RunId,
    strategy: WaitStrategy,
    scenario: &'a Scenario,
    clock: &'a Clock,
    topo: &'a Topology,
    ports: Ports,
    writer: Option<ResultWriter>,
    pids: Vec<u32>,
    /// Each agent's encoded bootstrap, the answer to its hello.
    replies: Vec<Vec<u8>>,
    /// Grid points written.
    done: usize,
    /// Last progress line to the launcher (and flush of the result files).
    last_report: Instant,
}

/// What one wait of the drive loop brought.
enum Event {
    /// Every agent's telemetry of the current grid point is in.
    Complete,
    Abort {
        agent: u32,
        pid: u32,
        code: u32,
        step: u64,
    },
    StopRequested {
        pid: u32,
    },
}

/// State of the drive loop.
struct Drive {
    /// Telemetry of grid point `collected`, filling up.
    telemetry: Vec<f64>,
    /// A complete grid point (index `Session::done`) waiting until every agent has finished it.
    held: Vec<f64>,
    holding: bool,
    /// Which agents' telemetry of `collected` is in.
    have: Vec<bool>,
    collected: usize,
    /// Step at which each agent gave up, if it did.
    aborted_at: Vec<Option<u64>>,
    /// The first agent (by step) that gave up.
    failing: Option<Failing>,
}

/// After an agent gave up, how long the coordinator still waits for the other agents'
/// telemetry of the points before (it is normally there within microseconds).
const DRAIN_GRACE: Duration = Duration::from_secs(1);

/// The first agent (by step) that gave up.
struct Failing {
    agent: u32,
    pid: u32,
    code: u32,
    step: u64,
}

/// How often start-up checks that admitted agents are still alive (listing N nodes is not
/// free on a loaded machine).
const ADMIT_LIVENESS_CHECK: Duration = Duration::from_millis(500);

/// How often late config requests (hand-started agents) are answered during the run.
const CONFIG_POLL: Duration = Duration::from_millis(20);

/// How often the results on disk are brought up to date, so a coordinator killed mid-run
/// leaves what it gathered (the progress line to the launcher goes out at the same rate).
const FLUSH_EVERY: Duration = Duration::from_millis(100);

/// A person's name for an agent id someone else sent: agent ids on the wire are 0-based and
/// may be anything.
fn agent_label(agent: u32, n: usize, pid: u32) -> String {
    if (agent as usize) < n {
        format!("agent {}", agent as u64 + 1)
    } else {
        format!("process {pid} (claiming agent id {agent}, not of this run)")
    }
}

fn stall_timeout_ms(args: &Args) -> u64 {
    (args.progress_timeout * 5000.0).max(20_000.0) as u64
}

/// What agent `agent` (0-based, checked by the config server) gets in the handshake.
fn bootstrap(
    scenario: &Scenario,
    topo: &Topology,
    agent: usize,
    stall_timeout_ms: u64,
) -> AgentBootstrap {
    AgentBootstrap {
        config: AgentConfig::from_scenario(scenario, agent),
        topology: topo.clone(),
        stall_timeout_ms,
        coordinator_pid: std::process::id(),
    }
}

impl Session<'_> {
    fn check_signal(&self) -> Result<(), Stop> {
        match signals::received() {
            Some(sig) => Err(Stop::Interrupted(sig)),
            None => Ok(()),
        }
    }

    /// Answers pending config requests: admits agents during start-up, and rejects every
    /// later hello (the id is taken, out of range, or of another run) with a reason the
    /// hand-started agent prints.
    fn answer_hellos(&mut self) -> Result<Vec<ipc::Admitted>, ipc::HandshakeError> {
        let replies = &self.replies;
        self.ports.server.poll(|hello| {
            replies
                .get(hello.agent as usize)
                .map(Vec::as_slice)
                .ok_or_else(|| format!("agent id {} is not of this run", hello.agent))
        })
    }

    /// Answers config requests and waits until every agent reported ready.
    fn admit(&mut self) -> Result<(), Stop> {
        let n = self.scenario.n_agents();
        let deadline = Instant::now() + Duration::from_secs_f64(self.args.startup_timeout.max(0.1));
        let mut ready = vec![false; n];
        let mut last_liveness = Instant::now();
        loop {
            self.check_signal()?;
            let admitted = self
                .answer_hellos()
                .map_err(|e| Stop::Failed(format!("config handshake: {e}")))?;
            for a in admitted {
                tracing::debug!(agent = a.agent + 1, pid = a.pid, "admitted");
                self.pids[a.agent as usize] = a.pid;
            }
            while let Some(msg) = self
                .ports
                .control
                .try_next()
                .map_err(|e| Stop::Failed(format!("control stream: {e}")))?
            {
                let Ok(msg) = msg else { continue };
                let agent = msg.msg.agent as usize;
                match msg.kind {
                    ControlKind::Ready if agent < n => ready[agent] = true,
                    ControlKind::Ready => {}
                    ControlKind::Abort => {
                        return Err(Stop::Failed(format!(
                            "{} {} during start-up",
                            agent_label(msg.msg.agent, n, msg.msg.pid),
                            bootstrap::describe_abort_code(msg.msg.code)
                        )));
                    }
                    ControlKind::Stop => {
                        return Err(Stop::Failed(format!(
                            "stop requested by process {} during start-up",
                            msg.msg.pid
                        )));
                    }
                }
            }
            if ready.iter().all(|&r| r) {
                tracing::info!("all {n} agents connected and ready");
                return Ok(());
            }
            if last_liveness.elapsed() >= ADMIT_LIVENESS_CHECK {
                last_liveness = Instant::now();
                self.check_admitted_alive()?;
            }
            if Instant::now() > deadline {
                let missing: Vec<String> = (0..n)
                    .filter(|&i| !ready[i])
                    .map(|i| (i + 1).to_string())
                    .collect();
                return Err(Stop::Failed(format!(
                    "agents {} did not connect and report ready within {} s",
                    missing.join(", "),
                    self.args.startup_timeout
                )));
            }
            // Config requests do not wake the listener; poll them with a bounded sleep.
            std::thread::sleep(Duration::from_micros(300));
        }
    }

    /// During start-up: an admitted agent whose process died fails the run at once instead of
    /// after the start-up timeout.
    fn check_admitted_alive(&self) -> Result<(), Stop> {
        let nodes = ipc::list_nodes(self.run).map_err(|e| Stop::Failed(format!("{e}")))?;
        for (i, &pid) in self.pids.iter().enumerate() {
            if pid == 0 {
                continue;
            }
            let name = ipc::agent_node_name(i as u32);
            let dead = nodes.iter().any(|nd| {
                nd.name == name && nd.pid == Some(pid as i32) && nd.state == PeerState::Dead
            });
            if dead {
                return Err(Stop::Failed(format!(
                    "agent {} (pid {pid}) died during start-up (its iceoryx2 node is dead: killed or crashed)",
                    i + 1
                )));
            }
        }
        Ok(())
    }

    fn publish_ahead(&mut self, next: &mut usize) -> Result<(), Stop> {
        let entries = self.clock.entries();
        let window = self.topo.clock_window() as usize;
        let before = *next;
        while *next < entries.len() && *next < self.done + window {
            self.ports
                .clock
                .publish(&bootstrap::to_wire(&entries[*next]))
                .map_err(|e| Stop::Failed(format!("publishing the clock: {e}")))?;
            *next += 1;
        }
        if *next > before {
            self.wake_sleeping_agents()
                .map_err(|e| Stop::Failed(format!("waking agents: {e}")))?;
        }
        Ok(())
    }

    /// Wakes the agents that are blocking (agents still polling see new entries by
    /// themselves, without a kernel wake-up).
    fn wake_sleeping_agents(&mut self) -> Result<(), ipc::WakeError> {
        let ports = &mut self.ports;
        for (i, slot) in ports.agents.iter_mut().enumerate() {
            if ports.board.flag(i).is_none_or(ipc::is_sleeping) {
                let waker = match slot {
                    Some(w) => w,
                    None => slot.insert(Waker::to_agent(self.node, self.topo, i as u32)?),
                };
                waker.wake()?;
            }
        }
        Ok(())
    }

    /// The clock and the collection of telemetry, point by point.
    ///
    /// A grid point's row is written once every agent has shown that it *finished* that step:
    /// by its telemetry of the next point, or by giving up at a later step. So the rows on disk
    /// are exactly those `ptbc simulate` writes, also when an agent fails in the middle of a
    /// step (its telemetry of that point is already out then). The last point has no next one
    /// and is written as soon as it is complete.
    fn drive(&mut self) -> Result<(), Stop> {
        let n = self.scenario.n_agents();
        let len = self.ports.telemetry_len;
        let mut d = Drive {
            telemetry: vec![0.0; n * len],
            held: vec![0.0; n * len],
            holding: false,
            have: vec![false; n],
            collected: 0,
            aborted_at: vec![None; n],
            failing: None,
        };
        let result = self.drive_points(&mut d);
        // A stop for any other reason than an agent giving up keeps the complete point too.
        if result.is_err() && d.holding && d.failing.is_none() {
            self.write_row(&d.held)?;
        }
        result
    }

    fn write_row(&mut self, telemetry: &[f64]) -> Result<(), Stop> {
        let total = self.clock.len();
        let entry = &self.clock.entries()[self.done];
        let recorded = self.clock.is_recorded(self.done);
        let writer = self.writer.as_mut().ok_or_else(|| anyhow!("no writer"))?;
        let row = writer
            .push(entry, recorded, telemetry)
            .map_err(anyhow::Error::from)?;
        let _ = self.ports.metrics.publish(&MetricsSample {
            step: entry.index,
            t: row.t,
            e_yhat: row.e_yhat,
            e_y: row.e_y,
            observer_error: row.observer_error,
            disturbance_error: row.disturbance_error,
            control_max: row.control_max,
        });
        self.done += 1;
        if self.last_report.elapsed() >= FLUSH_EVERY || self.done == total {
            self.last_report = Instant::now();
            writer.flush().map_err(anyhow::Error::from)?;
            say(&format!("progress {} {total} {}", self.done, row.t));
        }
        Ok(())
    }

    fn drive_points(&mut self, d: &mut Drive) -> Result<(), Stop> {
        let n = self.scenario.n_agents();
        let len = self.ports.telemetry_len;
        let total = self.clock.len();
        let window = self.topo.clock_window() as usize;
        let progress_timeout = Duration::from_secs_f64(self.args.progress_timeout.max(0.1));
        let mut next = 0usize;
        let mut last_progress = Instant::now();
        let mut last_config_poll = Instant::now();
        let mut config_warned = false;
        self.publish_ahead(&mut next)?;
        while self.done < total {
            self.check_signal()?;
            let done = self.done as u64;
            if d.holding && (0..n).all(|i| d.have[i] || d.aborted_at[i].is_some_and(|s| s > done)) {
                let held = std::mem::take(&mut d.held);
                let written = self.write_row(&held);
                d.held = held;
                written?;
                d.holding = false;
                continue;
            }
            if let Some(f) = &d.failing
                && done >= f.step
            {
                return Err(self.agent_gave_up(f));
            }
            if last_config_poll.elapsed() >= CONFIG_POLL {
                last_config_poll = Instant::now();
                // A broken config service must not stop a run that no longer needs it.
                if let Err(e) = self.answer_hellos()
                    && !config_warned
                {
                    config_warned = true;
                    tracing::warn!("answering late config requests: {e}");
                }
            }
            let collecting = d.collected as u64;
            let ports = &mut self.ports;
            let (telemetry, have) = (&mut d.telemetry, &mut d.have);
            let own_flag = ports.board.flag(ports.agents.len());
            let result = self.strategy.wait_with(
                &ports.listener,
                bootstrap::WAIT_SLICE,
                own_flag,
                &mut ports.adapt,
                || {
                    while let Some(msg) = ports.control.try_next()? {
                        let Ok(msg) = msg else { continue };
                        match msg.kind {
                            ControlKind::Abort => {
                                return Ok(Some(Event::Abort {
                                    agent: msg.msg.agent,
                                    pid: msg.msg.pid,
                                    code: msg.msg.code,
                                    step: msg.msg.step,
                                }));
                            }
                            ControlKind::Stop => {
                                return Ok(Some(Event::StopRequested { pid: msg.msg.pid }));
                            }
                            ControlKind::Ready => {}
                        }
                    }
                    for (i, sub) in ports.telemetry.iter_mut().enumerate() {
                        if have[i] {
                            continue;
                        }
                        if let Some(h) =
                            sub.try_next_into(&mut telemetry[i * len..(i + 1) * len])?
                        {
                            if h.step != collecting {
                                return Err(ipc::StreamError::Gap {
                                    service: ipc::service_names::agent_telemetry(i as u32),
                                    expected: collecting,
                                    got: h.step,
                                });
                            }
                            have[i] = true;
                        }
                    }
                    Ok(have.iter().all(|&h| h).then_some(Event::Complete))
                },
            );
            match result {
                Ok(Event::Complete) => {
                    last_progress = Instant::now();
                    if d.holding {
                        // This complete point shows every agent finished the held one.
                        let held = std::mem::take(&mut d.held);
                        let written = self.write_row(&held);
                        d.held = held;
                        written?;
                    }
                    if d.collected + 1 == total {
                        let telemetry = std::mem::take(&mut d.telemetry);
                        let written = self.write_row(&telemetry);
                        d.telemetry = telemetry;
                        written?;
                        d.holding = false;
                    } else {
                        std::mem::swap(&mut d.held, &mut d.telemetry);
                        d.holding = true;
                    }
                    d.collected += 1;
                    d.have.fill(false);
                    if d.failing.is_none() && next - d.collected <= window / 2 {
                        self.publish_ahead(&mut next)?;
                    }
                }
                Ok(Event::Abort {
                    agent,
                    pid,
                    code,
                    step,
                }) => {
                    last_progress = Instant::now();
                    if let Some(slot) = d.aborted_at.get_mut(agent as usize) {
                        *slot = Some(slot.map_or(step, |s| s.min(step)));
                    }
                    if d.failing.as_ref().is_none_or(|f| step < f.step) {
                        d.failing = Some(Failing {
                            agent,
                            pid,
                            code,
                            step,
                        });
                    }
                }
                Ok(Event::StopRequested { pid }) => {
                    let entry = &self.clock.entries()[self.done];
                    return Err(Stop::Failed(format!(
                        "stop requested by process {pid} at step {} (t = {}); the run stopped there",
                        entry.index, entry.t
                    )));
                }
                Err(WaitError::Condition(e)) => {
                    return Err(Stop::Failed(format!("telemetry: {e}")));
                }
                Err(WaitError::Wake(e)) => return Err(Stop::Failed(format!("wake-up: {e}"))),
                Err(WaitError::Timeout { .. }) => {
                    if let Some(f) = &d.failing {
                        // The run is going down: what is still on its way gets a moment (the
                        // agents that gave up have left, so their nodes are no sign of death).
                        if last_progress.elapsed() > DRAIN_GRACE {
                            return Err(self.agent_gave_up(f));
                        }
                        continue;
                    }
                    self.check_peers(
                        &d.have,
                        d.collected,
                        last_progress.elapsed(),
                        progress_timeout,
                    )?;
                }
            }
        }
        Ok(())
    }

    fn agent_gave_up(&self, f: &Failing) -> Stop {
        let t = self
            .clock
            .entries()
            .get(f.step as usize)
            .map_or(f64::NAN, |e| e.t);
        Stop::Failed(format!(
            "{} {} at step {} (t = {t}); the run stopped there",
            agent_label(f.agent, self.scenario.n_agents(), f.pid),
            bootstrap::describe_abort_code(f.code),
            f.step
        ))
    }

    /// After a quiet slice: a dead agent fails the run at once, a live one that has not
    /// reported for `progress_timeout` counts as hung. Every agent is checked, not only those
    /// missing from the current grid point: a peer that died after its report stalls the
    /// others.
    fn check_peers(
        &self,
        have: &[bool],
        collecting: usize,
        quiet: Duration,
        progress_timeout: Duration,
    ) -> Result<(), Stop> {
        let entries = self.clock.entries();
        let entry = &entries[collecting.min(entries.len() - 1)];
        let nodes = ipc::list_nodes(self.run).map_err(|e| Stop::Failed(format!("{e}")))?;
        let at = format!("at step {} (t = {})", entry.index, entry.t);
        let noticed = format!(
            "noticed {:.2} s after the last grid point was collected",
            quiet.as_secs_f64()
        );
        for (i, &pid) in self.pids.iter().enumerate() {
            let name = ipc::agent_node_name(i as u32);
            // Match on the pid too: a hand-started process may carry the same node name.
            let state = nodes
                .iter()
                .filter(|nd| nd.name == name && (pid == 0 || nd.pid == Some(pid as i32)))
                .map(|nd| nd.state)
                .max_by_key(|&s| s == PeerState::Alive);
            let gone = match state {
                Some(PeerState::Dead) => {
                    Some("died: its iceoryx2 node is dead (the process was killed or crashed)")
                }
                None if quiet > Duration::from_secs(1) => {
                    Some("left the run: its iceoryx2 node is gone")
                }
                _ => None,
            };
            if let Some(how) = gone {
                return Err(Stop::Failed(format!(
                    "agent {} (pid {pid}) {how} {at}; {noticed}; the run stopped there",
                    i + 1
                )));
            }
        }
        if quiet > progress_timeout {
            let stopped: Vec<String> = (0..self.pids.len())
                .filter(|&i| procfs::stat(self.pids[i]).is_some_and(|s| s.is_stopped()))
                .map(|i| format!("agent {} (pid {})", i + 1, self.pids[i]))
                .collect();
            if !stopped.is_empty() {
                return Err(Stop::Failed(format!(
                    "no progress for {:.1} s {at}: {} stopped (SIGSTOP or a debugger; alive to iceoryx2 but not running); the run stopped there",
                    quiet.as_secs_f64(),
                    if stopped.len() == 1 {
                        format!("{} is", stopped[0])
                    } else {
                        format!("{} are", stopped.join(", "))
                    }
                )));
            }
            let ids: Vec<String> = (0..have.len())
                .filter(|&i| !have[i])
                .map(|i| (i + 1).to_string())
                .collect();
            return Err(Stop::Failed(format!(
                "no progress for {:.1} s {at}: agent(s) {} are alive but have not reported (hung?); the run stopped there",
                quiet.as_secs_f64(),
                ids.join(", ")
            )));
        }
        Ok(())
    }

    /// Tells every agent to stop: an abort entry on the clock, and a wake-up.
    fn abort_agents(&mut self) {
        let abort = ipc::ClockEntry {
            kind: ipc::ClockKind::Abort as u32,
            ..Default::default()
        };
        let _ = self.ports.clock.publish(&abort);
        if let Err(e) = self.wake_sleeping_agents() {
            tracing::warn!("waking the agents for the abort: {e}");
        }
    }
}
