//! The launcher's end of a run across hosts (`ptbc-host link`, started by `ptbc run --hosts`
//! beside the local agents): it stands in for every remote agent towards the coordinator —
//! one iceoryx2 node `ptbc-agent-<j>` per remote agent j, which asks the coordinator for j's
//! configuration, reports j ready, and publishes j's estimates and telemetry as they arrive
//! over Zenoh — and sends the clock and the local estimates remote agents read to the hosts.
//!
//! A host that does not answer its start request, falls silent for the link timeout, or
//! reports a failure ends the run: the stand-in of one of its agents tells the coordinator
//! the agent gave up (transport), which ends the run in order and flushes the results, and the
//! reason, naming the host, goes to stderr.

use crate::relay::{Fail, Pace, Relay, fail};
use crate::wire::{self, Body, StartReply, StartRequest, WireWait};
use crate::zlink::{self, Inbox, Listening, Outlet, Session};
use ptbc_numerics::agent::AgentStepper;
use ptbc_runtime::bootstrap::{self, AgentBootstrap, abort_code};
use ptbc_runtime::hosts::Placement;
use ptbc_runtime::ipc::{
    self, ClockKind, ClockSubscriber, ConfigLease, ControlKind, ControlPublisher, Counter,
    Doorbell, Hello, Node, RunId, SleepBoard, TelemetryPublisher,
};
use ptbc_runtime::signals;
use ptbc_runtime::wait_args::{WaitArgs, WaitKind};
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};
use zenoh::Wait;

/// How often each side tells the other it is there.
pub const HEARTBEAT: Duration = Duration::from_millis(200);

/// The launcher's end of run `run`.
#[derive(Debug)]
pub struct LinkArgs {
    pub run: RunId,
    pub hosts: PathBuf,
    pub n_agents: usize,
    pub wait: WaitArgs,
    pub startup_timeout: Duration,
    /// A host silent this long is lost.
    pub link_timeout: Duration,
    /// How long a host has to answer the start request.
    pub answer_timeout: Duration,
}

/// A failure of the run across hosts; `host` names the host it is about, if one.
#[derive(Debug)]
pub struct LinkFailure {
    pub host: Option<String>,
    pub reason: String,
}

impl std::fmt::Display for LinkFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.host {
            Some(h) => write!(f, "host {h}: {}", self.reason),
            None => f.write_str(&self.reason),
        }
    }
}

fn general(reason: Fail) -> LinkFailure {
    LinkFailure { host: None, reason }
}

struct Remote {
    name: String,
    endpoints: Vec<String>,
    agents: Vec<u32>,
    last_seen: Instant,
    done: Option<Option<String>>,
}

/// One remote agent's stand-in: its node, config lease and ports.
struct StandIn {
    node: Node,
    _lease: ConfigLease,
    control: ControlPublisher,
    boot: AgentBootstrap,
    telemetry: Option<TelemetryPublisher>,
}

/// Runs the launcher's end until every host has finished (`Ok`) or the run failed.
pub fn run(args: &LinkArgs) -> Result<(), LinkFailure> {
    let placement =
        Placement::read(&args.hosts, args.n_agents).map_err(|e| general(e.to_string()))?;
    let secret = placement.secret().map_err(general)?;
    let mut remotes: Vec<Remote> = placement
        .remotes()
        .map(|(_, h)| Remote {
            name: h.name.clone(),
            endpoints: h.endpoints.clone(),
            agents: h.agents.clone(),
            last_seen: Instant::now(),
            done: None,
        })
        .collect();
    let connect: Vec<String> = remotes.iter().flat_map(|r| r.endpoints.clone()).collect();
    let session = zlink::open(&[], &connect).map_err(|e| general(e.to_string()))?;
    let mut stand_ins = admit_stand_ins(args, &remotes)?;
    let mut link = Link::create(args, &placement, &session, &mut stand_ins)?;
    // Only what the launcher reads (wire.rs), declared before any host is asked to start.
    let mut keys = vec![wire::host_keys(args.run), wire::telemetry_keys(args.run)];
    keys.extend(
        link.relay
            .remote_sources()
            .map(|j| wire::xhat_key(args.run, j)),
    );
    let inbox = Inbox::declare(&session, &keys).map_err(|e| general(e.to_string()))?;
    // The hosts hold their agents' readiness until they see it (and each other's).
    let _listening = Listening::declare(
        &session,
        args.run,
        &placement.hosts[placement.launcher].name,
    )
    .map_err(|e| general(e.to_string()))?;
    let mut result = Ok(());
    for r in &mut remotes {
        result = start_host(&session, args, &placement, &secret, r, &stand_ins);
        if result.is_err() {
            break;
        }
        r.last_seen = Instant::now();
    }
    if result.is_ok() {
        result = link.pump(args, &inbox, &mut remotes, &mut stand_ins);
    }
    if let Err(f) = &result {
        // Said first: telling the hosts may block on a dead link.
        eprintln!("ptbc run: {f}");
        link.abort(f, &remotes, &mut stand_ins);
        // The process exits next; closing the session over a dead link would wait for Zenoh's
        // own timeouts.
        std::mem::forget(session);
    }
    result
}

/// The config handshake for every remote agent, on a node of its own (the coordinator checks
/// each agent's node by name).
fn admit_stand_ins(
    args: &LinkArgs,
    remotes: &[Remote],
) -> Result<HashMap<u32, StandIn>, LinkFailure> {
    let n = args.n_agents as u32;
    let mut out = HashMap::new();
    for r in remotes {
        for &j in &r.agents {
            let node = ipc::create_node(args.run, &ipc::agent_node_name(j))
                .map_err(fail("stand-in node"))
                .map_err(general)?;
            let request = ipc::ConfigRequest::open(&node, n, bootstrap::EXTRA_READERS, j)
                .map_err(fail("config client"))
                .map_err(general)?;
            let control = ControlPublisher::for_run(&node, n, bootstrap::EXTRA_READERS, j)
                .map_err(fail("control publisher"))
                .map_err(general)?;
            let hello = Hello::new(args.run.as_u64(), j, control.id());
            let (boot, lease): (AgentBootstrap, _) = request
                .ask(hello, args.startup_timeout, || {
                    signals::received().map(|s| format!("signal {s}"))
                })
                .map_err(|e| general(format!("config of agent {}: {e}", j + 1)))?;
            out.insert(
                j,
                StandIn {
                    node,
                    _lease: lease,
                    control,
                    boot,
                    telemetry: None,
                },
            );
        }
    }
    Ok(out)
}

/// Asks host `r` to start its agents; retried until it answers or `answer_timeout` passes (the
/// Zenoh link may still be coming up).
fn start_host(
    session: &Session,
    args: &LinkArgs,
    placement: &Placement,
    secret: &str,
    r: &Remote,
    stand_ins: &HashMap<u32, StandIn>,
) -> Result<(), LinkFailure> {
    let host_fail = |reason: String| LinkFailure {
        host: Some(r.name.clone()),
        reason,
    };
    let mut boots = Vec::new();
    for j in &r.agents {
        let s = stand_ins
            .get(j)
            .ok_or_else(|| host_fail(format!("agent {} has no configuration", j + 1)))?;
        let bytes = ipc::encode_config(*j, &s.boot).map_err(|e| host_fail(e.to_string()))?;
        boots.push((*j, bytes));
    }
    let request = StartRequest {
        secret: secret.to_owned(),
        run: args.run.as_u64(),
        host: r.name.clone(),
        n_agents: args.n_agents as u32,
        host_of: placement.host_of.iter().map(|&h| h as u32).collect(),
        host_names: placement.hosts.iter().map(|h| h.name.clone()).collect(),
        boots,
        wait: match args.wait.wait {
            WaitKind::Block => WireWait::Block,
            WaitKind::SpinBlock => WireWait::SpinBlock {
                spin_us: args.wait.spin_us,
            },
            WaitKind::Yield => WireWait::Yield,
        },
        link_timeout_ms: args.link_timeout.as_millis() as u64,
    };
    let payload = wire::encode(&request);
    let deadline = Instant::now() + args.answer_timeout;
    while Instant::now() < deadline {
        if let Some(sig) = signals::received() {
            return Err(host_fail(format!(
                "interrupted by signal {sig} while starting"
            )));
        }
        let replies = session
            .get(wire::start_key(&r.name))
            .payload(payload.clone())
            .timeout(
                deadline
                    .saturating_duration_since(Instant::now())
                    .max(Duration::from_millis(100)),
            )
            .wait()
            .map_err(|e| host_fail(format!("start request: {e}")))?;
        if let Ok(reply) = replies.recv() {
            let answer: StartReply = match reply.result() {
                Ok(sample) => wire::decode(&sample.payload().to_bytes()).map_err(host_fail)?,
                Err(e) => Err(String::from_utf8_lossy(&e.payload().to_bytes()).into_owned()),
            };
            return answer.map_err(|why| host_fail(format!("refused the run: {why}")));
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    Err(host_fail(format!(
        "did not answer the start request within {:.1} s ({}; is `ptbc host --name {}` running there?)",
        args.answer_timeout.as_secs_f64(),
        r.endpoints.join(", "),
        r.name
    )))
}

/// The ports of the launcher's end.
struct Link {
    run: RunId,
    n: u32,
    topo: ipc::Topology,
    /// The agent whose node holds the shared ports.
    main: u32,
    relay: Relay,
    clock: ClockSubscriber,
    clock_out: Outlet,
    /// The launcher's own stream (heartbeats, stop); taken by [`Link::abort`].
    me: Option<Outlet>,
    local: Vec<bool>,
    ending: Option<Instant>,
    /// The step of the last clock entry sent to the hosts.
    last_step: u64,
}

impl Link {
    fn create(
        args: &LinkArgs,
        placement: &Placement,
        session: &Session,
        stand_ins: &mut HashMap<u32, StandIn>,
    ) -> Result<Self, LinkFailure> {
        let main = *stand_ins
            .keys()
            .min()
            .ok_or_else(|| general("no remote agent".into()))?;
        let topo = stand_ins[&main].boot.topology.clone();
        let n = topo.n_agents();
        let local: Vec<bool> = placement
            .host_of
            .iter()
            .map(|&h| h == placement.launcher)
            .collect();
        let board = SleepBoard::open(args.run, n as usize + 1)
            .ok()
            .map(Arc::new);
        let x_len = stand_ins[&main].boot.config.n;
        for (&j, s) in stand_ins.iter_mut() {
            let len = AgentStepper::new(&s.boot.config)
                .map_err(|e| general(format!("agent {}: {e}", j + 1)))?
                .layout()
                .len();
            let mut t = TelemetryPublisher::create(&s.node, &topo, j, len)
                .map_err(fail("stand-in telemetry publisher"))
                .map_err(general)?;
            if let Some(bell) = board
                .as_ref()
                .and_then(|b| Doorbell::new(b.clone(), j as usize, Counter::Telemetry))
            {
                t.set_doorbell(bell);
            }
            s.telemetry = Some(t);
        }
        let main_node = &stand_ins[&main].node;
        let relay = Relay::create(
            main_node,
            |j| &stand_ins[&j].node,
            &topo,
            |i| local[i as usize],
            board,
            (session, args.run),
            x_len,
        )
        .map_err(general)?;
        let clock = ClockSubscriber::create(main_node, &topo)
            .map_err(fail("bridge clock subscriber"))
            .map_err(general)?;
        let clock_out = Outlet::declare(session, wire::clock_key(args.run))
            .map_err(|e| general(e.to_string()))?;
        let me = Outlet::declare(session, wire::launcher_key(args.run))
            .map_err(|e| general(e.to_string()))?;
        Ok(Self {
            run: args.run,
            n,
            topo,
            main,
            relay,
            clock,
            clock_out,
            me: Some(me),
            local,
            ending: None,
            last_step: 0,
        })
    }

    fn pump(
        &mut self,
        args: &LinkArgs,
        inbox: &Inbox,
        remotes: &mut [Remote],
        stand_ins: &mut HashMap<u32, StandIn>,
    ) -> Result<(), LinkFailure> {
        let mut pace = Pace::default();
        let mut last_beat = Instant::now() - HEARTBEAT;
        loop {
            if let Some(sig) = signals::received() {
                return Err(general(format!("interrupted by signal {sig}")));
            }
            let mut moved = self.relay.pump_out().map_err(general)?;
            while let Some(entry) = self
                .clock
                .try_next()
                .map_err(fail("bridge clock subscriber"))
                .map_err(general)?
            {
                self.clock_out
                    .send(Body::clock(&entry))
                    .map_err(|e| general(e.to_string()))?;
                self.last_step = entry.step;
                if matches!(entry.kind(), Ok(ClockKind::Final | ClockKind::Abort)) {
                    self.ending.get_or_insert_with(Instant::now);
                }
                moved = true;
            }
            let timeout = if moved {
                Duration::ZERO
            } else {
                pace.timeout()
            };
            while let Some((key, body)) = inbox.next(timeout).map_err(general)? {
                self.handle(&key, body, remotes, stand_ins)?;
                moved = true;
                if inbox_is_drained(timeout) {
                    break;
                }
            }
            if moved {
                pace.moved();
            }
            if last_beat.elapsed() >= HEARTBEAT {
                last_beat = Instant::now();
                if let Some(me) = self.me.as_mut() {
                    me.send(Body::Heartbeat)
                        .map_err(|e| general(e.to_string()))?;
                }
                check_hosts(remotes, args.link_timeout)?;
            }
            if self.ending.is_some() && remotes.iter().all(|r| r.done.is_some()) {
                return Ok(());
            }
            if let Some(since) = self.ending
                && since.elapsed() > args.link_timeout * 3
            {
                let late: Vec<&str> = remotes
                    .iter()
                    .filter(|r| r.done.is_none())
                    .map(|r| r.name.as_str())
                    .collect();
                return Err(LinkFailure {
                    host: late.first().map(|s| s.to_string()),
                    reason: "did not report its agents finished after the run ended".into(),
                });
            }
        }
    }

    fn handle(
        &mut self,
        key: &str,
        body: Body,
        remotes: &mut [Remote],
        stand_ins: &mut HashMap<u32, StandIn>,
    ) -> Result<(), LinkFailure> {
        let prefix = format!("ptbc/run/{}/", self.run);
        let Some(tail) = key.strip_prefix(&prefix) else {
            return Ok(());
        };
        let coordinator_slot = self.n as usize;
        let main_node = &stand_ins[&self.main].node;
        if let Some(host) = tail.strip_prefix("host/") {
            let Some(r) = remotes.iter_mut().find(|r| r.name == host) else {
                return Ok(());
            };
            r.last_seen = Instant::now();
            let host_fail = |reason: String| LinkFailure {
                host: Some(host.to_owned()),
                reason,
            };
            let mine = |a: u32| r.agents.contains(&a);
            match body {
                Body::Ready { agent } | Body::Abort { agent, .. } if !mine(agent) => {
                    return Err(host_fail(format!(
                        "spoke for agent {}, which is not its",
                        agent + 1
                    )));
                }
                Body::Ready { agent } => {
                    let s = stand_ins
                        .get_mut(&agent)
                        .ok_or_else(|| host_fail("unknown agent".into()))?;
                    s.control
                        .send(ControlKind::Ready, 0, 0)
                        .map_err(|e| host_fail(e.to_string()))?;
                }
                Body::Abort { agent, step, code } => {
                    let s = stand_ins
                        .get_mut(&agent)
                        .ok_or_else(|| host_fail("unknown agent".into()))?;
                    s.control
                        .send(ControlKind::Abort, step, code)
                        .map_err(|e| host_fail(e.to_string()))?;
                }
                Body::Done { failed } => {
                    if let Some(why) = &failed
                        && self.ending.is_none()
                    {
                        return Err(host_fail(why.clone()));
                    }
                    r.done = Some(failed);
                    return Ok(());
                }
                _ => return Ok(()),
            }
            let main_node = &stand_ins[&self.main].node;
            return self
                .relay
                .wake(main_node, &self.topo, coordinator_slot)
                .map_err(general);
        }
        if let Some(j) = tail
            .strip_prefix("telemetry/")
            .and_then(|s| s.parse::<u32>().ok())
        {
            if let Body::Telemetry {
                step,
                status,
                values,
            } = body
                && let Some(t) = stand_ins.get_mut(&j).and_then(|s| s.telemetry.as_mut())
            {
                t.publish(step, status, &values)
                    .map_err(fail("stand-in telemetry publisher"))
                    .map_err(general)?;
                let main_node = &stand_ins[&self.main].node;
                self.relay
                    .wake(main_node, &self.topo, coordinator_slot)
                    .map_err(general)?;
            }
            return Ok(());
        }
        if let Some(j) = tail
            .strip_prefix("xhat/")
            .and_then(|s| s.parse::<u32>().ok())
            && !self.local.get(j as usize).copied().unwrap_or(true)
            && let Body::Xhat {
                step,
                stage,
                values,
            } = body
        {
            return self
                .relay
                .deliver_xhat(main_node, &self.topo, j, step, stage, &values)
                .map_err(general);
        }
        Ok(())
    }

    /// The run failed here: the coordinator hears it from a stand-in (so it stops in order and
    /// flushes what it has), and the hosts are told to stop.
    fn abort(
        &mut self,
        f: &LinkFailure,
        remotes: &[Remote],
        stand_ins: &mut HashMap<u32, StandIn>,
    ) {
        let agent = f
            .host
            .as_ref()
            .and_then(|h| remotes.iter().find(|r| &r.name == h))
            .and_then(|r| r.agents.first().copied())
            .unwrap_or(self.main);
        if let Some(s) = stand_ins.get_mut(&agent) {
            let _ = s
                .control
                .send(ControlKind::Abort, self.last_step, abort_code::TRANSPORT);
        }
        let main_node = &stand_ins[&self.main].node;
        let _ = self.relay.wake(main_node, &self.topo, self.n as usize);
        // Best effort and bounded: a put blocks while the link it needs is down (congestion
        // control "block"); the hosts also notice the silence themselves.
        let Some(mut me) = self.me.take() else {
            return;
        };
        let reason = f.to_string();
        let sent = std::thread::spawn(move || {
            let _ = me.send(Body::Stop { reason });
        });
        let deadline = Instant::now() + Duration::from_millis(500);
        while !sent.is_finished() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// A non-blocking drain takes everything queued; a blocking one returns after one message so
/// the iceoryx2 side is looked at again.
fn inbox_is_drained(timeout: Duration) -> bool {
    !timeout.is_zero()
}

fn check_hosts(remotes: &[Remote], link_timeout: Duration) -> Result<(), LinkFailure> {
    for r in remotes {
        let silent = r.last_seen.elapsed();
        if r.done.is_none() && silent > link_timeout {
            return Err(LinkFailure {
                host: Some(r.name.clone()),
                reason: format!(
                    "lost: no message for {:.1} s ({}): its daemon died or the network is down",
                    silent.as_secs_f64(),
                    r.endpoints.join(", ")
                ),
            });
        }
    }
    Ok(())
}
