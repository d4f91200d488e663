//! A host's end of one run (inside `ptbc host`): it stands in for the coordinator towards the
//! host's agents — the node `ptbc-coordinator`, the sleep board, the `config` server answering
//! with the bootstraps the launcher sent, the clock as it arrives over Zenoh — starts the
//! host's `ptbc-agent` processes, and sends their readiness, aborts, telemetry and the
//! estimates other hosts read to the launcher. When the run is over, or the launcher falls
//! silent or says stop, it ends the agents, removes every file of the run and reports `Done`.

use crate::launcher_side::HEARTBEAT;
use crate::relay::{Fail, Pace, Relay, fail};
use crate::wire::{self, Body, StartRequest, WireWait};
use crate::zlink::{Inbox, Listening, Outlet, Session};
use ptbc_numerics::agent::AgentStepper;
use ptbc_runtime::bootstrap::{self, AgentBootstrap, abort_code};
use ptbc_runtime::ipc::{
    self, ClockKind, ClockPublisher, ConfigServer, ControlKind, ControlSubscriber, Counter,
    Doorbell, Node, RunId, SleepBoard, TelemetrySubscriber,
};
use ptbc_runtime::signals;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// How long agents get to exit after the run's last clock entry before they are killed.
const EXIT_GRACE: Duration = Duration::from_secs(3);

/// How long a host waits to see the other hosts' subscriptions (their liveliness tokens)
/// before it gives up: with more than two hosts they connect to each other by gossip, and the
/// hosts file may name endpoints one host cannot reach from another. Below the agents' stall
/// timeout (20 s), so that this reason, not theirs, ends the run.
const PEERS_TIMEOUT: Duration = Duration::from_secs(10);

/// One run on this host, set up and with its agents started.
#[derive(Debug)]
pub struct HostRun {
    run: RunId,
    me: String,
    topo: ipc::Topology,
    link_timeout: Duration,
    agents: Vec<(u32, Child)>,
    exited: Vec<bool>,
    replies: Vec<Vec<u8>>,
    ports: Ports,
    /// The run's other hosts, the launcher's included.
    peers: Vec<String>,
    /// Readiness of agents here, held until every peer's subscriptions are seen: what this
    /// host publishes from step 0 on then reaches every host that reads it.
    held: Vec<Body>,
    started: Instant,
}

/// The iceoryx2 and Zenoh ports of the run; dropped before the run's files are removed.
#[derive(Debug)]
struct Ports {
    server: ConfigServer,
    control: ControlSubscriber,
    clock: ClockPublisher,
    telemetry: Vec<(TelemetrySubscriber, Outlet, Vec<f64>)>,
    relay: Relay,
    out: Outlet,
    inbox: Inbox,
    listening: Listening,
    // Last: the node outlives its ports.
    node: Node,
    _board: Option<Arc<SleepBoard>>,
}

impl HostRun {
    /// Sets up run `req` on this host (named `me`) and starts its agents.
    pub fn start(
        session: &Session,
        req: &StartRequest,
        me: &str,
        agent_exe: &Path,
    ) -> Result<Self, Fail> {
        let run = RunId::from_u64(req.run);
        let my_index = req
            .host_names
            .iter()
            .position(|h| h == me)
            .ok_or_else(|| format!("this host ({me}) is not in the run's hosts file"))?
            as u32;
        let here = |i: u32| req.host_of.get(i as usize) == Some(&my_index);
        let mut boots = Vec::new();
        for (agent, bytes) in &req.boots {
            let mut boot: AgentBootstrap = wire::decode(bytes)?;
            if boot.config.id as u32 != *agent || !here(*agent) {
                return Err(format!("agent {} is not placed on this host", agent + 1));
            }
            boot.coordinator_pid = std::process::id();
            boots.push((*agent, boot));
        }
        let topo = boots
            .first()
            .map(|(_, b)| b.topology.clone())
            .ok_or("the request has no agent for this host")?;
        let n = topo.n_agents();
        if n != req.n_agents || req.host_of.len() != n as usize {
            return Err("the request's agent count does not match its topology".into());
        }
        let mut replies = vec![Vec::new(); n as usize];
        for (agent, boot) in &boots {
            replies[*agent as usize] = ipc::encode_config(*agent, boot).map_err(fail("config"))?;
        }
        let ports = Ports::create(session, run, me, &topo, &boots, &here, &replies)?;
        let mut agents = Vec::new();
        for (agent, _) in &boots {
            match spawn_agent(agent_exe, run, *agent, n, req.wait) {
                Ok(child) => agents.push((*agent, child)),
                Err(e) => {
                    kill_all(&mut agents);
                    return Err(format!("starting agent {}: {e}", agent + 1));
                }
            }
        }
        Ok(Self {
            run,
            me: me.to_owned(),
            topo,
            link_timeout: Duration::from_millis(req.link_timeout_ms.max(500)),
            exited: vec![false; agents.len()],
            agents,
            replies,
            ports,
            peers: req
                .host_names
                .iter()
                .filter(|h| *h != me)
                .cloned()
                .collect(),
            held: Vec::new(),
            started: Instant::now(),
        })
    }

    pub fn run_id(&self) -> RunId {
        self.run
    }

    /// Relays until the run is over here; then ends the agents and removes the run's files.
    /// Returns why the run failed on this host, if it did.
    pub fn serve(mut self) -> Option<String> {
        let failed = match self.pump() {
            Ok(()) => None,
            Err(why) => {
                self.abort_locally();
                Some(why)
            }
        };
        let failed = self.finish(failed);
        let _ = self.ports.out.send(Body::Done {
            failed: failed.clone(),
        });
        let run = self.run;
        drop(self.ports);
        if let Err(e) = ipc::remove_run_resources(run) {
            tracing::warn!("removing the files of run {run}: {e}");
        }
        failed
    }

    fn pump(&mut self) -> Result<(), Fail> {
        let mut pace = Pace::default();
        let mut last_beat = Instant::now() - HEARTBEAT;
        let mut launcher_seen = Instant::now();
        let mut ended = false;
        loop {
            if let Some(sig) = signals::received() {
                return Err(format!("the host daemon got signal {sig}"));
            }
            let mut moved = self.admit()?;
            moved |= self.release_readiness()?;
            moved |= self.ports.relay.pump_out()?;
            moved |= self.pump_telemetry()?;
            let timeout = if moved {
                Duration::ZERO
            } else {
                pace.timeout()
            };
            while let Some((key, body)) = self.ports.inbox.next(timeout)? {
                moved = true;
                if key.ends_with("/launcher") {
                    launcher_seen = Instant::now();
                }
                ended |= self.handle(&key, body)?;
                if !timeout.is_zero() {
                    break;
                }
            }
            if moved {
                pace.moved();
            }
            if last_beat.elapsed() >= HEARTBEAT {
                last_beat = Instant::now();
                self.ports
                    .out
                    .send(Body::Heartbeat)
                    .map_err(|e| e.to_string())?;
                if launcher_seen.elapsed() > self.link_timeout {
                    return Err(format!(
                        "lost the launcher: no message for {:.1} s",
                        launcher_seen.elapsed().as_secs_f64()
                    ));
                }
                if self.reap(ended)? {
                    return Ok(());
                }
            }
        }
    }

    /// Answers config requests and forwards what the agents say on `control`.
    fn admit(&mut self) -> Result<bool, Fail> {
        let replies = &self.replies;
        let admitted = self
            .ports
            .server
            .poll(|hello| {
                replies
                    .get(hello.agent as usize)
                    .filter(|r| !r.is_empty())
                    .map(Vec::as_slice)
                    .ok_or_else(|| format!("agent {} does not run on this host", hello.agent + 1))
            })
            .map_err(fail("config handshake"))?;
        let mut moved = !admitted.is_empty();
        for a in admitted {
            self.ports.control.admit(a.agent, a.control_publisher);
        }
        while let Some(msg) = self.ports.control.try_next().map_err(fail("control"))? {
            moved = true;
            if !msg.verified {
                continue;
            }
            let body = match msg.kind {
                Ok(ControlKind::Ready) => {
                    self.held.push(Body::Ready {
                        agent: msg.msg.agent,
                    });
                    continue;
                }
                Ok(ControlKind::Abort) => Body::Abort {
                    agent: msg.msg.agent,
                    step: msg.msg.step,
                    code: msg.msg.code,
                },
                _ => continue,
            };
            self.ports.out.send(body).map_err(|e| e.to_string())?;
        }
        Ok(moved)
    }

    /// Sends the held readiness once every peer's subscriptions are seen; true if it did.
    fn release_readiness(&mut self) -> Result<bool, Fail> {
        if self.held.is_empty() {
            return Ok(false);
        }
        let missing = self.ports.listening.missing(&self.peers);
        if !missing.is_empty() {
            if self.started.elapsed() > PEERS_TIMEOUT {
                return Err(format!(
                    "the subscriptions of host{} {} were not seen within {:.0} s: every host of \
                     a run must reach every other directly (Zenoh peer to peer), so each one's \
                     endpoints must be reachable from the others too",
                    if missing.len() == 1 { "" } else { "s" },
                    missing.join(", "),
                    PEERS_TIMEOUT.as_secs_f64()
                ));
            }
            return Ok(false);
        }
        for body in std::mem::take(&mut self.held) {
            self.ports.out.send(body).map_err(|e| e.to_string())?;
        }
        Ok(true)
    }

    fn pump_telemetry(&mut self) -> Result<bool, Fail> {
        let mut moved = false;
        for (sub, out, buf) in &mut self.ports.telemetry {
            while let Some(h) = sub.try_next_into(buf).map_err(fail("telemetry"))? {
                out.send(Body::Telemetry {
                    step: h.step,
                    status: h.status,
                    values: buf.clone(),
                })
                .map_err(|e| e.to_string())?;
                moved = true;
            }
        }
        Ok(moved)
    }

    /// One message from the launcher or another host; true once the run's last clock entry
    /// (or a stop) has come.
    fn handle(&mut self, key: &str, body: Body) -> Result<bool, Fail> {
        let prefix = format!("ptbc/run/{}/", self.run);
        let Some(tail) = key.strip_prefix(&prefix) else {
            return Ok(false);
        };
        match body {
            Body::Clock {
                step,
                kind,
                t,
                h,
                c,
                g,
            } if tail == "clock" => {
                let sample = wire::clock_sample(step, kind, t, h, c, g);
                self.publish_clock(&sample)?;
                Ok(matches!(
                    sample.kind(),
                    Ok(ClockKind::Final | ClockKind::Abort)
                ))
            }
            Body::Xhat {
                step,
                stage,
                values,
            } => {
                let Some(j) = tail
                    .strip_prefix("xhat/")
                    .and_then(|s| s.parse::<u32>().ok())
                else {
                    return Ok(false);
                };
                if self.agents.iter().any(|(a, _)| *a == j) {
                    return Ok(false);
                }
                self.ports.relay.deliver_xhat(
                    &self.ports.node,
                    &self.topo,
                    j,
                    step,
                    stage,
                    &values,
                )?;
                Ok(false)
            }
            Body::Stop { reason } if tail == "launcher" => {
                tracing::info!(run = %self.run, "the launcher stops the run: {reason}");
                self.abort_locally();
                Ok(true)
            }
            _ => Ok(false),
        }
    }

    fn publish_clock(&mut self, sample: &ipc::ClockSample) -> Result<(), Fail> {
        self.ports.clock.publish(sample).map_err(fail("clock"))?;
        for (a, _) in &self.agents {
            self.ports
                .relay
                .wake(&self.ports.node, &self.topo, *a as usize)?;
        }
        Ok(())
    }

    /// Publishes an `Abort` clock entry, so the local agents stop at once.
    fn abort_locally(&mut self) {
        let abort = ipc::ClockSample {
            kind: ClockKind::Abort as u32,
            ..Default::default()
        };
        let _ = self.publish_clock(&abort);
    }

    /// Notes exited agents; an agent that ends before the run's end (killed, crashed) is
    /// reported as giving up. True when all have exited.
    fn reap(&mut self, ended: bool) -> Result<bool, Fail> {
        for (k, (agent, child)) in self.agents.iter_mut().enumerate() {
            if self.exited[k] {
                continue;
            }
            if let Ok(Some(status)) = child.try_wait() {
                self.exited[k] = true;
                if !ended && !status.success() {
                    self.ports
                        .out
                        .send(Body::Abort {
                            agent: *agent,
                            step: 0,
                            code: abort_code::UNSPECIFIED,
                        })
                        .map_err(|e| e.to_string())?;
                    return Err(format!("agent {} exited early ({status})", *agent + 1));
                }
            }
        }
        Ok(self.exited.iter().all(|&e| e))
    }

    /// Waits for the agents to exit (killing those still there after the grace).
    fn finish(&mut self, failed: Option<String>) -> Option<String> {
        let deadline = Instant::now() + EXIT_GRACE;
        while Instant::now() < deadline && !self.exited.iter().all(|&e| e) {
            for (k, (_, child)) in self.agents.iter_mut().enumerate() {
                if !self.exited[k] && matches!(child.try_wait(), Ok(Some(_))) {
                    self.exited[k] = true;
                }
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let stuck: Vec<String> = self
            .agents
            .iter()
            .zip(&self.exited)
            .filter(|(_, e)| !**e)
            .map(|((a, _), _)| (a + 1).to_string())
            .collect();
        kill_all(&mut self.agents);
        match (failed, stuck.is_empty()) {
            (Some(f), _) => Some(f),
            (None, true) => None,
            (None, false) => Some(format!(
                "agents {} did not exit and were killed",
                stuck.join(", ")
            )),
        }
    }

    pub fn host(&self) -> &str {
        &self.me
    }
}

impl Ports {
    fn create(
        session: &Session,
        run: RunId,
        me: &str,
        topo: &ipc::Topology,
        boots: &[(u32, AgentBootstrap)],
        here: &dyn Fn(u32) -> bool,
        replies: &[Vec<u8>],
    ) -> Result<Self, Fail> {
        let n = topo.n_agents();
        let board = SleepBoard::create(run, n as usize + 1).map_err(fail("sleep board"))?;
        let board = Some(Arc::new(board));
        let node = ipc::create_node(run, ipc::COORDINATOR_NODE).map_err(fail("node"))?;
        let max_reply = replies.iter().map(Vec::len).max().unwrap_or(0);
        let server = ConfigServer::create(&node, run, n, bootstrap::EXTRA_READERS, max_reply)
            .map_err(fail("config server"))?;
        let control = ControlSubscriber::create(run, topo).map_err(fail("control"))?;
        let mut telemetry = Vec::new();
        for (agent, boot) in boots {
            let len = AgentStepper::new(&boot.config)
                .map_err(fail("agent config"))?
                .layout()
                .len();
            let sub =
                TelemetrySubscriber::create(&node, topo, *agent, len).map_err(fail("telemetry"))?;
            let out = Outlet::declare(session, wire::telemetry_key(run, *agent))
                .map_err(|e| e.to_string())?;
            telemetry.push((sub, out, vec![0.0; len]));
        }
        let x_len = boots.first().map_or(0, |(_, b)| b.config.n);
        let relay = Relay::create(
            &node,
            |_| &node,
            topo,
            here,
            board.clone(),
            (session, run),
            x_len,
        )?;
        let mut clock = ClockPublisher::create(&node, topo).map_err(fail("clock"))?;
        if let Some(bell) = board
            .as_ref()
            .and_then(|b| Doorbell::new(b.clone(), n as usize, Counter::Stream))
        {
            clock.set_doorbell(bell);
        }
        let out = Outlet::declare(session, wire::host_key(run, me)).map_err(|e| e.to_string())?;
        // Only what this host reads (wire.rs): a stream it joined late would look like a gap.
        let mut keys = vec![wire::clock_key(run), wire::launcher_key(run)];
        keys.extend(relay.remote_sources().map(|j| wire::xhat_key(run, j)));
        let inbox = Inbox::declare(session, &keys).map_err(|e| e.to_string())?;
        let listening = Listening::declare(session, run, me).map_err(|e| e.to_string())?;
        Ok(Self {
            server,
            control,
            clock,
            telemetry,
            relay,
            out,
            inbox,
            listening,
            node,
            _board: board,
        })
    }
}

/// Starts `ptbc-agent` (the one next to this executable) for agent `agent` of run `run`; the
/// command line is built here from typed values only.
fn spawn_agent(
    exe: &Path,
    run: RunId,
    agent: u32,
    n: u32,
    wait: WireWait,
) -> std::io::Result<Child> {
    let (kind, spin) = match wait {
        WireWait::Block => ("block", ipc::DEFAULT_SPIN.as_micros() as u64),
        WireWait::SpinBlock { spin_us } => ("spin-block", spin_us),
        WireWait::Yield => ("yield", ipc::DEFAULT_SPIN.as_micros() as u64),
    };
    let mut cmd = Command::new(exe);
    cmd.arg("--run-id")
        .arg(run.to_string())
        .arg("--agent")
        .arg((agent + 1).to_string())
        .arg("--agents")
        .arg(n.to_string())
        .arg("--coordinator-pid")
        .arg(std::process::id().to_string())
        .arg("--launched")
        .arg("--wait")
        .arg(kind)
        .arg("--spin-us")
        .arg(spin.to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::inherit());
    die_with_daemon(&mut cmd);
    cmd.spawn()
}

/// An agent gets SIGTERM when the daemon (the thread that started it) dies, so a killed daemon
/// leaves no agent behind.
fn die_with_daemon(cmd: &mut Command) {
    use rustix::process::{Signal, set_parent_process_death_signal};
    use std::os::unix::process::CommandExt;
    // SAFETY: between fork and exec only prctl, which is async-signal-safe.
    unsafe {
        cmd.pre_exec(|| {
            set_parent_process_death_signal(Some(Signal::TERM)).map_err(std::io::Error::from)
        });
    }
}

fn kill_all(agents: &mut [(u32, Child)]) {
    for (_, child) in agents.iter_mut() {
        if matches!(child.try_wait(), Ok(None)) {
            let _ = child.kill();
        }
        let _ = child.wait();
    }
}
