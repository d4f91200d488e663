//! Integration tests of the transport: threads stand in for processes (each has its own node),
//! plus one test that runs an agent in a child process.

use std::sync::{Mutex, MutexGuard, mpsc};
use std::thread;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::*;

/// The tests share two cores and must not see each other's start-up files while one of them
/// cleans stale runs, so they run one at a time.
static SERIAL: Mutex<()> = Mutex::new(());

fn serial() -> MutexGuard<'static, ()> {
    SERIAL
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

type TestResult = Result<(), Box<dyn std::error::Error>>;

const WAIT: Duration = Duration::from_secs(10);
const XHAT_LEN: usize = 4;
const TEL_LEN: usize = 3;
const STAGES: u32 = 2;

#[derive(Debug, thiserror::Error)]
enum RingError {
    #[error(transparent)]
    Stream(#[from] StreamError),
    #[error(transparent)]
    Wake(#[from] WakeError),
    #[error(transparent)]
    Handshake(#[from] HandshakeError),
    #[error(transparent)]
    Run(#[from] RunError),
    #[error("{0}")]
    Protocol(String),
}

impl<E: std::error::Error + Into<RingError>> From<WaitError<E>> for RingError {
    fn from(e: WaitError<E>) -> Self {
        match e {
            WaitError::Condition(e) => e.into(),
            WaitError::Wake(e) => e.into(),
            t @ WaitError::Timeout { .. } => RingError::Protocol(t.to_string()),
        }
    }
}

fn xhat_value(agent: u32, step: u64, stage: u32) -> [f64; XHAT_LEN] {
    [
        agent as f64,
        step as f64,
        stage as f64,
        (agent as u64 * 1_000_003 + step * 7 + stage as u64) as f64,
    ]
}

fn agent_thread(
    run: RunId,
    topo: Topology,
    me: u32,
    strategy: WaitStrategy,
) -> Result<u64, RingError> {
    let node = create_node(run, &agent_node_name(me))?;
    // Subscribers first, so they exist before anyone can publish to them.
    let mut clock = ClockSubscriber::create(&node, &topo)?;
    let mut neighbours: Vec<XhatSubscriber> = topo
        .neighbours(me)
        .iter()
        .map(|&j| XhatSubscriber::create(&node, &topo, j, XHAT_LEN))
        .collect::<Result<_, _>>()?;
    let listener = WakeListener::for_agent(&node, &topo, me)?;
    let mut xhat = XhatPublisher::create(&node, &topo, me, XHAT_LEN)?;
    let mut telemetry = TelemetryPublisher::create(&node, &topo, me, TEL_LEN)?;
    let reader_wakers: Vec<Waker> = topo
        .readers_of(me)
        .iter()
        .map(|&j| Waker::to_agent(&node, &topo, j))
        .collect::<Result<_, _>>()?;
    let coordinator = Waker::to_coordinator(&node, &topo)?;
    let mut control = ControlPublisher::create(&node, &topo, me)?;
    control.send(ControlKind::Ready, 0, 0)?;
    coordinator.wake()?;

    let mut expected_step = 0u64;
    let mut buf = [0.0; XHAT_LEN];
    loop {
        let entry = strategy.wait(&listener, WAIT, || clock.try_next())?;
        if entry.step != expected_step {
            return Err(RingError::Protocol(format!(
                "agent {me}: clock step {} but expected {expected_step}",
                entry.step
            )));
        }
        match entry.kind() {
            Ok(ClockKind::Step | ClockKind::Final) => {}
            Ok(ClockKind::Abort) => return Err(RingError::Protocol("aborted".into())),
            other => return Err(RingError::Protocol(format!("bad kind {other:?}"))),
        }
        let mut sum = 0.0;
        for stage in 0..STAGES {
            xhat.publish(entry.step, stage, &xhat_value(me, entry.step, stage))?;
            for w in &reader_wakers {
                w.wake()?;
            }
            let mut got = vec![false; neighbours.len()];
            strategy.wait(&listener, WAIT, || -> Result<Option<()>, RingError> {
                for (k, sub) in neighbours.iter_mut().enumerate() {
                    if got[k] {
                        continue;
                    }
                    if let Some(h) = sub.try_next_into(&mut buf)? {
                        let want = xhat_value(sub.agent(), entry.step, stage);
                        if h.step != entry.step || h.stage != stage || buf != want {
                            return Err(RingError::Protocol(format!(
                                "agent {me}: from {} got step {} stage {} {buf:?}, want step {} stage {stage}",
                                sub.agent(),
                                h.step,
                                h.stage,
                                entry.step
                            )));
                        }
                        sum += buf[3];
                        got[k] = true;
                    }
                }
                Ok(got.iter().all(|&g| g).then_some(()))
            })?;
        }
        telemetry.publish(entry.step, 0, &[me as f64, entry.step as f64, sum])?;
        coordinator.wake()?;
        expected_step += 1;
        if entry.kind() == Ok(ClockKind::Final) {
            return Ok(expected_step);
        }
    }
}

/// The coordinator's wait for every agent's `Ready` (agent, pid, from the admitted publisher),
/// in agent order.
fn wait_ready(
    control: &mut ControlSubscriber,
    listener: &WakeListener,
    strategy: WaitStrategy,
    n: u32,
) -> Result<Vec<(u32, u32, bool)>, RingError> {
    let mut ready: Vec<Option<(u32, bool)>> = vec![None; n as usize];
    strategy.wait(listener, WAIT, || {
        while let Some(msg) = control.try_next()? {
            let Ok(kind) = msg.kind else { continue };
            match (kind, ready.get_mut(msg.msg.agent as usize)) {
                (ControlKind::Ready, Some(slot)) => *slot = Some((msg.msg.pid, msg.verified)),
                (kind, _) => {
                    return Err(RingError::Protocol(format!(
                        "{kind:?} from agent {} during start-up",
                        msg.msg.agent
                    )));
                }
            }
        }
        Ok(ready.iter().all(Option::is_some).then_some(()))
    })?;
    Ok((0u32..)
        .zip(ready.into_iter().flatten())
        .map(|(agent, (pid, verified))| (agent, pid, verified))
        .collect())
}

struct RingStats {
    rounds_per_s: f64,
    fds_measured: Option<usize>,
    fds_estimated: u64,
}

fn coordinator_thread(
    run: RunId,
    topo: Topology,
    rounds: u64,
    strategy: WaitStrategy,
    up: mpsc::Sender<()>,
) -> Result<RingStats, RingError> {
    let fds_before = open_fd_count();
    let node = create_node(run, COORDINATOR_NODE)?;
    let n = topo.n_agents();
    let mut control = ControlSubscriber::create(run, &topo)?;
    let mut telemetry: Vec<TelemetrySubscriber> = (0..n)
        .map(|i| TelemetrySubscriber::create(&node, &topo, i, TEL_LEN))
        .collect::<Result<_, _>>()?;
    let listener = WakeListener::for_coordinator(&node, &topo)?;
    let mut clock = ClockPublisher::create(&node, &topo)?;
    let wakers: Vec<Waker> = (0..n)
        .map(|i| Waker::to_agent(&node, &topo, i))
        .collect::<Result<_, _>>()?;
    let _ = up.send(());
    wait_ready(&mut control, &listener, strategy, n)?;
    if clock.subscriber_count() < n as usize {
        return Err(RingError::Protocol(
            "clock readers missing after ready".into(),
        ));
    }
    let fds_measured = match (fds_before, open_fd_count()) {
        (Some(a), Some(b)) => Some(b.saturating_sub(a)),
        _ => None,
    };
    let fds_estimated = (0..n).fold(PortCounts::coordinator(&topo), |acc, i| {
        acc.plus(PortCounts::agent(&topo, i))
    });

    let start = Instant::now();
    let w = topo.clock_window() as u64;
    let (mut published, mut completed) = (0u64, 0u64);
    let mut next_tel = vec![0u64; n as usize];
    let mut buf = [0.0; TEL_LEN];
    while completed < rounds {
        let before = published;
        while published < rounds && published < completed + w {
            let kind = if published + 1 == rounds {
                ClockKind::Final
            } else {
                ClockKind::Step
            };
            let delivered = clock.publish(&ClockSample {
                step: published,
                kind: kind as u32,
                t: published as f64 * 0.01,
                h: 0.01,
                ..ClockSample::default()
            })?;
            if delivered != n as usize {
                return Err(RingError::Protocol(format!(
                    "clock delivered to {delivered} of {n}"
                )));
            }
            published += 1;
        }
        if published > before {
            for wk in &wakers {
                wk.wake()?;
            }
        }
        let target = completed + 1;
        completed = strategy.wait(&listener, WAIT, || -> Result<Option<u64>, RingError> {
            for sub in telemetry.iter_mut() {
                let i = sub.agent() as usize;
                while let Some(h) = sub.try_next_into(&mut buf)? {
                    if h.step != next_tel[i] || buf[0] != i as f64 || buf[1] != h.step as f64 {
                        return Err(RingError::Protocol(format!(
                            "telemetry of {i}: step {} (want {}) {buf:?}",
                            h.step, next_tel[i]
                        )));
                    }
                    next_tel[i] += 1;
                }
            }
            let done = next_tel.iter().copied().min().unwrap_or(0);
            Ok((done >= target).then_some(done))
        })?;
    }
    Ok(RingStats {
        rounds_per_s: rounds as f64 / start.elapsed().as_secs_f64(),
        fds_measured,
        fds_estimated: estimate_fds(&fds_estimated),
    })
}

fn run_ring(strategy: WaitStrategy, label: &str) -> TestResult {
    const N: u32 = 10;
    const ROUNDS: u64 = 1000;
    let run = RunId::random();
    let topo = Topology::ring(N, 16)?;
    let (up_tx, up_rx) = mpsc::channel();
    let coordinator = {
        let topo = topo.clone();
        thread::spawn(move || coordinator_thread(run, topo, ROUNDS, strategy, up_tx))
    };
    up_rx.recv_timeout(WAIT)?;
    let agents: Vec<_> = (0..N)
        .map(|i| {
            let topo = topo.clone();
            thread::spawn(move || agent_thread(run, topo, i, strategy))
        })
        .collect();
    for (i, a) in agents.into_iter().enumerate() {
        let steps = a.join().map_err(|_| format!("agent {i} panicked"))??;
        assert_eq!(steps, ROUNDS, "agent {i}");
    }
    let stats = coordinator.join().map_err(|_| "coordinator panicked")??;
    println!(
        "ring N={N} rounds={ROUNDS} stages={STAGES} {label}: {:.0} rounds/s; fds measured {:?} vs estimated {}",
        stats.rounds_per_s, stats.fds_measured, stats.fds_estimated
    );
    if let Some(m) = stats.fds_measured {
        assert!(
            (m as u64) <= stats.fds_estimated,
            "fd estimate too low: {m} > {}",
            stats.fds_estimated
        );
    }
    let report = remove_run_resources(run)?;
    assert!(list_run_files(run)?.is_empty(), "{report:?}");
    Ok(())
}

#[test]
fn ring_block() -> TestResult {
    let _g = serial();
    run_ring(WaitStrategy::Block, "block")
}

#[test]
fn ring_spin_then_block() -> TestResult {
    let _g = serial();
    run_ring(WaitStrategy::default(), "spin-then-block(200us)")
}

#[test]
fn ring_yield() -> TestResult {
    let _g = serial();
    run_ring(WaitStrategy::Yield, "yield")
}

#[test]
fn gap_is_reported() -> TestResult {
    let _g = serial();
    let run = RunId::random();
    let topo = Topology::ring(2, 2)?; // clock buffer W + 2 = 4
    {
        let node = create_node(run, COORDINATOR_NODE)?;
        let mut sub = ClockSubscriber::create(&node, &topo)?;
        let mut publ = ClockPublisher::create(&node, &topo)?;
        for step in 0..3 {
            publ.publish(&ClockSample {
                step,
                ..ClockSample::default()
            })?;
        }
        for step in 0..3 {
            assert_eq!(sub.try_next()?.map(|e| e.step), Some(step));
        }
        for step in 3..13 {
            publ.publish(&ClockSample {
                step,
                ..ClockSample::default()
            })?;
        }
        match sub.try_next() {
            Err(StreamError::Gap {
                service,
                expected,
                got,
            }) => {
                assert_eq!(service, "clock");
                assert_eq!((expected, got), (3, 9));
            }
            other => panic!("expected a gap, got {other:?}"),
        }
        // After reporting, the reader is re-synchronised.
        assert_eq!(sub.try_next()?.map(|e| e.step), Some(10));

        let mut xp = XhatPublisher::create(&node, &topo, 0, 2)?;
        let mut xs = XhatSubscriber::create(&node, &topo, 0, 2)?;
        for s in 0..6 {
            xp.publish(s, 0, &[1.0, 2.0])?;
        }
        let mut buf = [0.0; 2];
        let e = xs.try_next_into(&mut buf).err().map(|e| e.to_string());
        assert!(
            e.as_deref()
                .is_some_and(|m| m.contains("agent/0/xhat") && m.contains("expected sample 0")),
            "{e:?}"
        );
        assert!(matches!(
            xp.publish(0, 0, &[1.0]),
            Err(StreamError::LengthMismatch { .. })
        ));
    }
    remove_run_resources(run)?;
    Ok(())
}

/// Held for readers, `metrics` refuses a sample while a reader's buffer is full (instead of
/// dropping its oldest), and takes it again once the reader has read one.
#[test]
fn metrics_held_for_readers_never_overwrite() -> TestResult {
    let _g = serial();
    let run = RunId::random();
    let topo = Topology::ring(2, 2)?;
    {
        let node = create_node(run, COORDINATOR_NODE)?;
        let mut publ = MetricsPublisher::holding_for_readers(&node, &topo)?;
        let buffer = publ.held_buffer().ok_or("held buffer")?;
        let mut sub = MetricsSubscriber::create(&node, &topo)?;
        assert_eq!(publ.readers().len(), 1);
        assert_eq!(publ.readers()[0].buffer, buffer);
        let sample = |step| MetricsSample {
            step,
            ..MetricsSample::default()
        };
        for step in 0..buffer as u64 {
            assert!(publ.try_publish(&sample(step))?, "sample {step} refused");
        }
        // Full: refused, again and again, and nothing is lost.
        for _ in 0..3 {
            assert!(!publ.try_publish(&sample(buffer as u64))?);
        }
        assert_eq!(sub.try_next()?.map(|m| m.step), Some(0));
        assert!(publ.try_publish(&sample(buffer as u64))?);
        assert!(!publ.try_publish(&sample(buffer as u64 + 1))?);
        for step in 1..=buffer as u64 {
            assert_eq!(sub.try_next()?.map(|m| m.step), Some(step));
        }
        assert_eq!(sub.lost(), 0);
        assert!(sub.try_next()?.is_none());
        // A reader that leaves with a full buffer gives its samples back.
        for step in 0..buffer as u64 {
            assert!(publ.try_publish(&sample(step))?);
        }
        assert!(!publ.try_publish(&sample(0))?);
        drop(sub);
        assert!(
            publ.try_publish(&sample(0))?,
            "a departed reader still holds samples"
        );
        assert!(publ.readers().is_empty());

        // Not held: the same publisher kind never refuses, and the reader loses samples.
        let run2 = RunId::random();
        let node2 = create_node(run2, COORDINATOR_NODE)?;
        let mut lossy = MetricsPublisher::create(&node2, &topo)?;
        let mut sub2 = MetricsSubscriber::create(&node2, &topo)?;
        for step in 0..2 * buffer as u64 {
            assert!(lossy.try_publish(&sample(step))?);
        }
        // The oldest half was overwritten.
        assert_eq!(sub2.try_next()?.map(|m| m.step), Some(buffer as u64));
        assert_eq!(lossy.held_buffer(), None);
        drop((sub2, lossy, node2));
        remove_run_resources(run2)?;
    }
    remove_run_resources(run)?;
    Ok(())
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct AgentConfig {
    name: String,
    gains: Vec<f64>,
    topology: Topology,
}

#[test]
fn config_handshake() -> TestResult {
    let _g = serial();
    let run = RunId::random();
    let n = 3;
    let topo = Topology::ring(n, 4)?;
    let node = create_node(run, COORDINATOR_NODE)?;
    let mut server = ConfigServer::create(&node, run, n, topo.extra_readers(), 4096)?;
    let make = |agent: u32| AgentConfig {
        name: format!("agent {agent}"),
        gains: vec![0.5, agent as f64],
        topology: topo.clone(),
    };

    let client = |hello: Hello| {
        thread::spawn(move || -> Result<AgentConfig, RingError> {
            let node = create_node(run, &agent_node_name(hello.agent))?;
            Ok(request_config_with(
                &node,
                3,
                1,
                hello,
                Duration::from_secs(5),
            )?)
        })
    };
    let pid = std::process::id();
    let good = client(Hello {
        run_id: run.as_u64(),
        agent: 1,
        pid,
        control_publisher: [0; 2],
    });
    let replies = (0..n)
        .map(|a| encode_config(a, &make(a)))
        .collect::<Result<Vec<_>, _>>()?;
    let serve_until = |server: &mut ConfigServer, done: &dyn Fn() -> bool| -> TestResult {
        let end = Instant::now() + WAIT;
        while !done() && Instant::now() < end {
            server.poll(|h| {
                if h.agent == 2 && h.pid == 7 {
                    Err("agent 2 is switched off".to_owned())
                } else {
                    replies
                        .get(h.agent as usize)
                        .map(Vec::as_slice)
                        .ok_or_else(|| format!("no agent {}", h.agent))
                }
            })?;
            thread::sleep(Duration::from_micros(200));
        }
        Ok(())
    };
    serve_until(&mut server, &|| good.is_finished())?;
    let got = good.join().map_err(|_| "client panicked")??;
    assert_eq!(got, make(1));
    assert_eq!(
        server.admitted(),
        vec![Admitted {
            agent: 1,
            pid,
            control_publisher: 0
        }]
    );

    let cases = [
        (
            Hello {
                run_id: run.as_u64() ^ 1,
                agent: 0,
                pid,
                control_publisher: [0; 2],
            },
            RejectReason::WrongRunId,
            "belongs to run",
        ),
        (
            Hello {
                run_id: run.as_u64(),
                agent: 1,
                pid: pid + 1,
                control_publisher: [0; 2],
            },
            RejectReason::AgentIdTaken,
            "already taken",
        ),
        (
            // The same pid with another control publisher is not the admitted agent.
            Hello {
                run_id: run.as_u64(),
                agent: 1,
                pid,
                control_publisher: [1, 0],
            },
            RejectReason::AgentIdTaken,
            "already taken",
        ),
        (
            Hello {
                run_id: run.as_u64(),
                agent: 3,
                pid,
                control_publisher: [0; 2],
            },
            RejectReason::AgentIdOutOfRange,
            "out of range",
        ),
        (
            Hello {
                run_id: run.as_u64(),
                agent: 2,
                pid: 7,
                control_publisher: [0; 2],
            },
            RejectReason::Other,
            "switched off",
        ),
    ];
    for (hello, want_reason, want_text) in cases {
        let h = client(hello);
        serve_until(&mut server, &|| h.is_finished())?;
        match h.join().map_err(|_| "client panicked")? {
            Err(RingError::Handshake(HandshakeError::Rejected {
                reason, message, ..
            })) => {
                assert_eq!(reason, want_reason, "{message}");
                assert!(message.contains(want_text), "{message}");
            }
            other => panic!("expected rejection {want_reason:?}, got {other:?}"),
        }
    }
    // The same agent, pid and publisher again (a lost answer) is served again.
    let again = client(Hello {
        run_id: run.as_u64(),
        agent: 1,
        pid,
        control_publisher: [0; 2],
    });
    serve_until(&mut server, &|| again.is_finished())?;
    assert_eq!(again.join().map_err(|_| "client panicked")??, make(1));

    // Without a server the client times out and says so.
    drop(server);
    let lonely = client(Hello {
        run_id: run.as_u64(),
        agent: 0,
        pid,
        control_publisher: [0; 2],
    })
    .join()
    .map_err(|_| "client panicked")?;
    assert!(
        matches!(
            lonely,
            Err(RingError::Handshake(HandshakeError::Timeout { .. }))
        ),
        "{lonely:?}"
    );
    drop(node);
    remove_run_resources(run)?;
    Ok(())
}

/// Issue 12.5: a control message counts as an agent's only when it comes from the publisher
/// admitted for that agent; whatever else arrives (another publisher naming the agent, one
/// naming an agent never admitted) is delivered unverified and is never an error.
#[test]
fn control_messages_are_verified_by_their_publisher() -> TestResult {
    let _g = serial();
    let run = RunId::random();
    let topo = Topology::ring(2, 4)?;
    let node = create_node(run, COORDINATOR_NODE)?;
    let mut control = ControlSubscriber::create(run, &topo)?;
    let agent_node = create_node(run, &agent_node_name(0))?;
    let mut agent = ControlPublisher::for_run(&agent_node, 2, topo.extra_readers(), 0)?;
    let tool_node = create_node(run, "forger")?;
    let mut forger = ControlPublisher::create(&tool_node, &topo, 0)?;
    let mut other = ControlPublisher::create(&tool_node, &topo, 1)?;
    control.admit(0, agent.id());
    let mut next = || -> Result<(Result<ControlKind, u32>, u32, bool), StreamError> {
        let m = control
            .try_next()?
            .ok_or_else(|| StreamError::ServiceName {
                service: "nothing received".into(),
            })?;
        Ok((m.kind, m.msg.agent, m.verified))
    };
    agent.send(ControlKind::Ready, 0, 0)?;
    assert_eq!(next()?, (Ok(ControlKind::Ready), 0, true));
    forger.send(ControlKind::Abort, 5, 9)?;
    assert_eq!(next()?, (Ok(ControlKind::Abort), 0, false));
    // Agent 1 was never admitted: nobody is verified as agent 1.
    other.send(ControlKind::Ready, 0, 0)?;
    assert_eq!(next()?, (Ok(ControlKind::Ready), 1, false));
    forger.send(ControlKind::Stop, 5, 0)?;
    assert_eq!(next()?, (Ok(ControlKind::Stop), 0, false));
    agent.send(ControlKind::Abort, 7, 3)?;
    assert_eq!(next()?, (Ok(ControlKind::Abort), 0, true));
    assert_ne!(agent.id(), forger.id());
    drop((agent, forger, other, control));
    drop((agent_node, tool_node, node));
    remove_run_resources(run)?;
    Ok(())
}

/// Issue 17: every other subscriber keeps iceoryx2's floor of expired-connection slots, but the
/// control subscriber has one per publisher: when every agent of a failing run leaves with its
/// messages unread, none of them is discarded.
#[test]
fn control_keeps_the_messages_of_publishers_that_left_together() -> TestResult {
    let _g = serial();
    let run = RunId::random();
    let n = 40;
    let topo = Topology::ring(n, 4)?;
    let mut control = ControlSubscriber::create(run, &topo)?;
    let mut nodes = Vec::new();
    let mut agents = Vec::new();
    for i in 0..n {
        let node = create_node(run, &agent_node_name(i))?;
        let mut agent = ControlPublisher::create(&node, &topo, i)?;
        control.admit(i, agent.id());
        agent.send(ControlKind::Ready, 0, 0)?;
        agents.push(agent);
        nodes.push(node);
    }
    // As in a run: the coordinator has read every agent's Ready (and so mapped its data
    // segment) before the agents fail.
    for _ in 0..n {
        let m = control.try_next()?;
        assert!(m.is_some_and(|m| m.kind == Ok(ControlKind::Ready)), "{m:?}");
    }
    for (i, agent) in agents.iter_mut().enumerate() {
        agent.send(ControlKind::Abort, 3, i as u32)?;
    }
    drop(agents);
    drop(nodes);
    let mut codes = Vec::new();
    while let Some(m) = control.try_next()? {
        assert!(m.verified && m.kind == Ok(ControlKind::Abort), "{m:?}");
        codes.push(m.msg.code);
    }
    codes.sort_unstable();
    assert_eq!(codes, (0..n).collect::<Vec<_>>());
    drop(control);
    remove_run_resources(run)?;
    Ok(())
}

fn backdate(files: &[std::path::PathBuf]) -> TestResult {
    let old = std::time::SystemTime::now() - Duration::from_secs(3600);
    for f in files {
        std::fs::File::options()
            .write(true)
            .open(f)?
            .set_modified(old)?;
    }
    Ok(())
}

fn small_run(run: RunId) -> Result<Node, Box<dyn std::error::Error>> {
    let topo = Topology::ring(2, 2)?;
    let node = create_node(run, COORDINATOR_NODE)?;
    let mut p = ClockPublisher::create(&node, &topo)?;
    let mut s = ClockSubscriber::create(&node, &topo)?;
    p.publish(&ClockSample::default())?;
    assert!(s.try_next()?.is_some());
    let _l = WakeListener::for_coordinator(&node, &topo)?;
    Ok(node)
}

#[test]
fn cleanup_and_stale_runs() -> TestResult {
    let _g = serial();
    let dead = RunId::random();
    let live = RunId::random();
    drop(small_run(dead)?);
    let live_node = small_run(live)?;

    let dead_files = list_run_files(dead)?;
    let live_files = list_run_files(live)?;
    println!("after the run, files of {dead}:");
    for f in &dead_files {
        println!("  {}", f.display());
    }
    assert!(
        dead_files
            .iter()
            .any(|f| f.to_string_lossy().ends_with(".global_mgmt")),
        "the global_mgmt segment outlives a clean exit"
    );
    assert!(!live_files.is_empty());

    // A live run is never a candidate and cannot be removed.
    assert!(!list_stale_runs(Duration::ZERO)?.contains(&live));
    assert!(matches!(
        remove_run_resources(live),
        Err(CleanupError::RunAlive { .. })
    ));

    // Fresh files are protected by the grace period, old ones are not.
    assert!(!list_stale_runs(Duration::from_secs(60))?.contains(&dead));
    backdate(&dead_files)?;
    backdate(&live_files)?;
    let cleaned = clean_stale(Duration::from_secs(60))?;
    assert!(cleaned.iter().any(|(r, _)| *r == dead), "{cleaned:?}");
    assert!(cleaned.iter().all(|(r, _)| *r != live));
    assert!(list_run_files(dead)?.is_empty());
    assert_eq!(list_run_files(live)?, live_files);
    println!(
        "after clean_stale: {} files of {dead}, {} of live {live}",
        0,
        live_files.len()
    );

    drop(live_node);
    let report = remove_run_resources(live)?;
    let left = list_run_files(live)?;
    println!("remove_run_resources({live}): {report:?}, left: {left:?}");
    assert!(left.is_empty());
    assert!(!list_runs()?.contains(&live));
    Ok(())
}

/// Issue 12.6: every file of a run is its user's alone, the global management segment (made
/// 0666 by iceoryx2) included, and the run's folder files are in this user's own root.
#[test]
fn every_file_of_a_run_is_private_to_its_user() -> TestResult {
    use std::os::unix::fs::MetadataExt;
    let _g = serial();
    let run = RunId::random();
    let node = small_run(run)?;
    let _agent = create_node(run, &agent_node_name(0))?;
    let known = run::global_mgmt_files(run);
    assert_eq!(known.len(), 1, "{known:?}");
    assert!(
        known[0]
            .to_string_lossy()
            .contains("_node.0_10_0.global_mgmt"),
        "{known:?}"
    );
    let files = list_run_files(run)?;
    let root = iceoryx2_root()?;
    assert!(files.iter().any(|f| f.starts_with(root)), "{files:?}");
    for f in &files {
        let meta = std::fs::symlink_metadata(f)?;
        assert_eq!(
            meta.uid(),
            rustix::process::geteuid().as_raw(),
            "{}",
            f.display()
        );
        assert_eq!(
            meta.mode() & 0o077,
            0,
            "{} has mode {:o}",
            f.display(),
            meta.mode()
        );
    }
    let root_mode = std::fs::metadata(root)?.mode();
    assert_eq!(
        root_mode & 0o077,
        0,
        "{} has mode {root_mode:o}",
        root.display()
    );
    drop(node);
    drop(_agent);
    remove_run_resources(run)?;
    Ok(())
}

#[test]
fn runs_are_isolated() -> TestResult {
    let _g = serial();
    let (a, b) = (RunId::random(), RunId::random());
    let topo = Topology::ring(2, 2)?;
    {
        let na = create_node(a, COORDINATOR_NODE)?;
        let nb = create_node(b, &agent_node_name(0))?;
        let mut pa = ClockPublisher::create(&na, &topo)?;
        let mut sb = ClockSubscriber::create(&nb, &topo)?;
        assert_eq!(pa.publish(&ClockSample::default())?, 0);
        assert!(sb.try_next()?.is_none());
        let names = |r| -> Result<Vec<String>, LivenessError> {
            Ok(list_nodes(r)?.into_iter().map(|n| n.name).collect())
        };
        assert_eq!(names(a)?, vec![COORDINATOR_NODE.to_owned()]);
        assert_eq!(names(b)?, vec![agent_node_name(0)]);
        assert_eq!(peer_state(a, COORDINATOR_NODE)?, Some(PeerState::Alive));
        assert_eq!(peer_state(b, COORDINATOR_NODE)?, None);
    }
    remove_run_resources(a)?;
    remove_run_resources(b)?;
    Ok(())
}

#[test]
fn signal_dispositions_stay_with_the_process() -> TestResult {
    let _g = serial();
    let run = RunId::random();
    let handler = |sig| {
        // SAFETY: query only.
        let mut old: libc::sigaction = unsafe { std::mem::zeroed() };
        // SAFETY: a null new action only reads the disposition into `old`, which we own.
        unsafe { libc::sigaction(sig, std::ptr::null(), &mut old) };
        old.sa_sigaction
    };
    {
        let node = create_node(run, COORDINATOR_NODE)?;
        let topo = Topology::ring(2, 2)?;
        let _l = WakeListener::for_coordinator(&node, &topo)?;
        // A WaitSet wait is what makes iceoryx2 install its recording handlers.
        let ws =
            iceoryx2::prelude::WaitSetBuilder::new().create::<iceoryx2::prelude::ipc::Service>()?;
        let _ = ws.wait_and_process_once_with_timeout(
            |_| iceoryx2::prelude::CallbackProgression::Continue,
            Duration::ZERO,
        );
    }
    assert_eq!(handler(libc::SIGINT), libc::SIG_DFL);
    assert_eq!(handler(libc::SIGTERM), libc::SIG_DFL);
    remove_run_resources(run)?;
    Ok(())
}

#[test]
fn fd_limit() -> TestResult {
    let small = ensure_fd_limit(16)?;
    assert!(!small.raised);
    let topo = Topology::ring(100, 16)?;
    let need = estimate_fds(&PortCounts::coordinator(&topo));
    println!("coordinator of a 100-ring needs about {need} fds");
    assert!(need > 300);
    let lim = ensure_fd_limit(need)?;
    assert!(lim.soft >= need);
    if lim.hard != UNLIMITED {
        let e = ensure_fd_limit(lim.hard + 1).err().map(|e| e.to_string());
        assert!(e.is_some_and(|m| m.contains("ulimit -n") && m.contains("RLIMIT_NOFILE")));
    }
    Ok(())
}

const CHILD_ENV: &str = "PTBC_IPC_TEST_CHILD_RUN";

/// Body of the child process of `child_process_agent`; does nothing when run directly.
#[test]
#[ignore = "run as a child process by child_process_agent"]
fn child_agent_main() -> TestResult {
    let Ok(run) = std::env::var(CHILD_ENV) else {
        return Ok(());
    };
    let run: RunId = run.parse()?;
    let node = create_node(run, &agent_node_name(0))?;
    let request = ConfigRequest::open(&node, 1, 1, 0)?;
    let mut control = ControlPublisher::for_run(&node, 1, 1, 0)?;
    let hello = Hello::new(run.as_u64(), 0, control.id());
    let (cfg, _lease): (AgentConfig, _) = request.ask(hello, WAIT, || None)?;
    let topo = cfg.topology;
    let coordinator = Waker::to_coordinator(&node, &topo)?;
    control.send(ControlKind::Ready, 0, 0)?;
    coordinator.wake()?;
    // Wait to be killed.
    thread::sleep(Duration::from_secs(30));
    Ok(())
}

#[test]
fn child_process_agent() -> TestResult {
    let _g = serial();
    let run = RunId::random();
    let topo = Topology::ring(1, 4)?;
    let node = create_node(run, COORDINATOR_NODE)?;
    let mut server = ConfigServer::create(&node, run, 1, topo.extra_readers(), 4096)?;
    let mut control = ControlSubscriber::create(run, &topo)?;
    let listener = WakeListener::for_coordinator(&node, &topo)?;

    let mut child = std::process::Command::new(std::env::current_exe()?)
        .args([
            "--exact",
            "ipc::tests::child_agent_main",
            "--ignored",
            "--nocapture",
        ])
        .env(CHILD_ENV, run.to_string())
        .stdout(std::process::Stdio::null())
        .spawn()?;
    let child_pid = child.id();
    let reply = encode_config(
        0,
        &AgentConfig {
            name: "child".into(),
            gains: vec![1.0],
            topology: topo.clone(),
        },
    )?;
    let result = (|| -> TestResult {
        let end = Instant::now() + WAIT;
        while server.admitted().is_empty() && Instant::now() < end {
            server.poll(|_| Ok(&reply))?;
            thread::sleep(Duration::from_millis(1));
        }
        let admitted = server.admitted();
        assert_eq!(
            admitted
                .iter()
                .map(|a| (a.agent, a.pid))
                .collect::<Vec<_>>(),
            vec![(0, child_pid)]
        );
        control.admit(0, admitted[0].control_publisher);
        let ready = wait_ready(&mut control, &listener, WaitStrategy::Block, 1)?;
        assert_eq!(ready, vec![(0, child_pid, true)]);
        assert_eq!(
            peer_state(run, &agent_node_name(0))?,
            Some(PeerState::Alive)
        );
        Ok(())
    })();
    assert!(!listener.peer_loss_seen());
    // SIGKILL: the child gets no chance to clean up.
    let _ = child.kill();
    let _ = child.wait();
    result?;

    assert_eq!(peer_state(run, &agent_node_name(0))?, Some(PeerState::Dead));
    assert!(!listener.peer_loss_seen(), "dead event before any cleanup");
    thread::sleep(Duration::from_millis(100));
    listener.drain()?;
    assert!(!listener.peer_loss_seen(), "dead event before any cleanup");
    let report = cleanup_dead_nodes(run)?;
    assert_eq!(report.cleaned, 1, "{report:?}");
    assert_eq!(peer_state(run, &agent_node_name(0))?, None);
    // The cleanup made iceoryx2 send the notifier-dead event to our listener.
    let t0 = Instant::now();
    WaitStrategy::Block.wait(&listener, Duration::from_secs(2), || {
        Ok::<_, std::convert::Infallible>(listener.peer_loss_seen().then_some(()))
    })?;
    println!("notifier-dead event {:?} after the cleanup", t0.elapsed());

    drop((server, control, listener, node));
    remove_run_resources(run)?;
    Ok(())
}

#[test]
fn a_wait_shorter_than_a_microsecond_returns() -> TestResult {
    // iceoryx2 truncates timeouts to whole microseconds and a zero socket timeout blocks
    // forever: a paced coordinator whose next point was due in a few hundred nanoseconds
    // blocked until an agent gave up. Each of these must come back at once.
    let _g = serial();
    let run = RunId::random();
    let topo = Topology::ring(1, 4)?;
    let (tx, rx) = mpsc::channel();
    let waiter = thread::spawn(move || -> Result<(), String> {
        let node = create_node(run, COORDINATOR_NODE).map_err(|e| e.to_string())?;
        let listener = WakeListener::for_coordinator(&node, &topo).map_err(|e| e.to_string())?;
        for nanos in [0, 1, 500, 999, 1000, 1001] {
            let r = listener.block(Duration::from_nanos(nanos));
            let _ = tx.send((nanos, r.is_ok()));
        }
        Ok(())
    });
    for _ in 0..6 {
        // A wait that blocks forever never reports; the others report at once.
        let (nanos, ok) = rx.recv_timeout(Duration::from_secs(10)).map_err(|_| {
            "a wait of about a microsecond did not return within 10 s (it blocks until an event)"
        })?;
        assert!(ok, "block({nanos} ns) failed");
    }
    waiter.join().map_err(|_| "waiter panicked")??;
    remove_run_resources(run)?;
    Ok(())
}
