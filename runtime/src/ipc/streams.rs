//! Typed pub/sub ports of the run: clock, estimates (xhat), telemetry, metrics and control.
//!
//! Every publisher stamps a sequence number (0, 1, 2, ...) into the user header; every
//! subscriber checks it and reports a missing or repeated number as [`StreamError::Gap`]. The
//! services run with safe overflow, so a publisher never blocks on a slow reader; an overflow
//! shows up at the reader as a gap instead of going unnoticed. Only `metrics` is lossy by
//! contract: its reader counts lost samples ([`MetricsSubscriber::lost`]) instead of failing,
//! unless the coordinator holds it back for its readers ([`MetricsPublisher::holding_for_readers`]).
//!
//! Connection failures are not tolerated either: iceoryx2 0.10's default degradation handler
//! only *warns* when a publisher cannot connect to a subscriber (e.g. out of file descriptors)
//! and then delivers to fewer readers; here every port uses `DegradeAndFail`, so the send or
//! receive returns an error.

use std::collections::HashMap;
use std::fmt::Debug;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::port::{DegradationAction, LoanError, ReceiveError, SendError};
use iceoryx2::prelude::{
    AllocationStrategy, BackpressureStrategy, IceoryxSend, PortFactory, ServiceName, ZeroCopySend,
    ipc,
};
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use super::messages::{
    ClockSample, ControlKind, ControlMsg, MetricsSample, SeqHeader, TelemetryHeader, XhatHeader,
};
use super::run::{COORDINATOR_CONTROL_NODE, Node, RunError, RunId, create_receiver_node};
use super::sleepers::Doorbell;
use super::topology::{PubSubLimits, Topology, control_limits};

/// Names of the services inside a run's namespace.
pub mod service_names {
    pub const CLOCK: &str = "clock";
    pub const METRICS: &str = "metrics";
    pub const CONTROL: &str = "control";
    pub const CONFIG: &str = "config";
    pub const COORDINATOR_WAKE: &str = "coordinator/wake";

    pub fn agent_xhat(agent: u32) -> String {
        format!("agent/{agent}/xhat")
    }

    pub fn agent_telemetry(agent: u32) -> String {
        format!("agent/{agent}/telemetry")
    }

    pub fn agent_wake(agent: u32) -> String {
        format!("agent/{agent}/wake")
    }
}

type BoxedError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Failures of the pub/sub streams. Each names the service it happened on.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    #[error(transparent)]
    Node(#[from] Box<RunError>),
    #[error("service {service:?}: invalid service name")]
    ServiceName { service: String },
    #[error("service {service:?}: open or create failed: {source}")]
    OpenService {
        service: String,
        #[source]
        source: BoxedError,
    },
    #[error(
        "service {service:?}: creating the {port} failed: {source} (a low `ulimit -n` shows up here as an internal failure)"
    )]
    CreatePort {
        service: String,
        port: &'static str,
        #[source]
        source: BoxedError,
    },
    #[error("service {service:?}: loan failed: {source}")]
    Loan {
        service: String,
        #[source]
        source: LoanError,
    },
    #[error("service {service:?}: send failed: {source}")]
    Send {
        service: String,
        #[source]
        source: SendError,
    },
    #[error("service {service:?}: receive failed: {source}")]
    Receive {
        service: String,
        #[source]
        source: ReceiveError,
    },
    #[error(
        "service {service:?}: sequence gap, expected sample {expected} but got {got} ({} lost or repeated)",
        got.abs_diff(*expected)
    )]
    Gap {
        service: String,
        expected: u64,
        got: u64,
    },
    #[error("service {service:?}: slice has {got} elements, the stream carries {expected}")]
    LengthMismatch {
        service: String,
        expected: usize,
        got: usize,
    },
    #[error("service {service:?}: sample claims to be from agent {got}, expected agent {expected}")]
    WrongSender {
        service: String,
        expected: u32,
        got: u32,
    },
}

impl StreamError {
    /// The sender's shared memory could not be mapped: in practice its process has exited (and
    /// taken its data segment along) before this reader mapped it. The sender's state is the
    /// caller's to judge (the peer watch names how an agent left); this error is not the reason.
    pub fn sender_gone(&self) -> bool {
        matches!(
            self,
            StreamError::Receive {
                source: ReceiveError::ConnectionFailure(_),
                ..
            }
        )
    }
}

/// Expected next sequence number of one publisher.
#[derive(Debug, Default)]
struct SeqTracker {
    next: u64,
}

impl SeqTracker {
    /// Accepts exactly the next number. On a gap it re-synchronises behind `got`, so a caller that
    /// chooses to carry on after the error is not flooded with follow-up gaps.
    fn check(&mut self, service: &str, got: u64) -> Result<(), StreamError> {
        let expected = self.next;
        self.next = got.wrapping_add(1);
        if got == expected {
            Ok(())
        } else {
            Err(StreamError::Gap {
                service: service.to_owned(),
                expected,
                got,
            })
        }
    }
}

fn service_name(service: &str) -> Result<ServiceName, StreamError> {
    ServiceName::new(service).map_err(|_| StreamError::ServiceName {
        service: service.to_owned(),
    })
}

fn open_err<E: std::error::Error + Send + Sync + 'static>(service: &str, e: E) -> StreamError {
    StreamError::OpenService {
        service: service.to_owned(),
        source: Box::new(e),
    }
}

fn port_err<E: std::error::Error + Send + Sync + 'static>(
    service: &str,
    port: &'static str,
    e: E,
) -> StreamError {
    StreamError::CreatePort {
        service: service.to_owned(),
        port,
        source: Box::new(e),
    }
}

fn degrade_and_fail<A, B>(_: A, _: &B) -> DegradationAction {
    DegradationAction::DegradeAndFail
}

fn open_fixed<T>(
    node: &Node,
    service: &str,
    limits: PubSubLimits,
) -> Result<PubSubFactory<ipc::Service, T, SeqHeader>, StreamError>
where
    T: Debug + ZeroCopySend + IceoryxSend + Copy + 'static,
{
    node.service_builder(&service_name(service)?)
        .publish_subscribe::<T>()
        .user_header::<SeqHeader>()
        .max_publishers(limits.max_publishers)
        .max_subscribers(limits.max_subscribers)
        .max_nodes(limits.max_nodes)
        .history_size(0)
        .subscriber_max_buffer_size(limits.buffer)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| open_err(service, e))
}

fn open_slice<H>(
    node: &Node,
    service: &str,
    limits: PubSubLimits,
) -> Result<PubSubFactory<ipc::Service, [f64], H>, StreamError>
where
    H: Debug + ZeroCopySend + Default + Copy + 'static,
{
    node.service_builder(&service_name(service)?)
        .publish_subscribe::<[f64]>()
        .user_header::<H>()
        .max_publishers(limits.max_publishers)
        .max_subscribers(limits.max_subscribers)
        .max_nodes(limits.max_nodes)
        .history_size(0)
        .subscriber_max_buffer_size(limits.buffer)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| open_err(service, e))
}

/// Publisher side of a fixed-size stream with a [`SeqHeader`].
struct FixedPub<T: Debug + ZeroCopySend + IceoryxSend + Copy + 'static> {
    service: String,
    factory: PubSubFactory<ipc::Service, T, SeqHeader>,
    port: Publisher<ipc::Service, T, SeqHeader>,
    seq: u64,
    doorbell: Option<Doorbell>,
}

// By hand: iceoryx2's ports and factories print nothing useful; the service and count do.
impl<T: Debug + ZeroCopySend + IceoryxSend + Copy + 'static> Debug for FixedPub<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FixedPub")
            .field("service", &self.service)
            .field("seq", &self.seq)
            .finish_non_exhaustive()
    }
}

impl<T: Debug + ZeroCopySend + IceoryxSend + Copy + 'static> FixedPub<T> {
    fn new(node: &Node, service: &str, limits: PubSubLimits) -> Result<Self, StreamError> {
        Self::with_pool(node, service, limits, None)
    }

    /// `pool`: at most this many samples out at once (sent and not yet released by every
    /// reader), so a loan fails instead of the oldest unread sample being overwritten.
    fn with_pool(
        node: &Node,
        service: &str,
        limits: PubSubLimits,
        pool: Option<usize>,
    ) -> Result<Self, StreamError> {
        let factory = open_fixed::<T>(node, service, limits)?;
        let mut builder = factory
            .publisher_builder()
            .max_loaned_samples(2)
            .backpressure_strategy(BackpressureStrategy::DiscardData)
            .set_degradation_handler(degrade_and_fail);
        if let Some(pool) = pool {
            builder = builder.override_sample_preallocation(move |_| pool);
        }
        let port = builder
            .create()
            .map_err(|e| port_err(service, "publisher", e))?;
        Ok(Self {
            service: service.to_owned(),
            factory,
            port,
            seq: 0,
            doorbell: None,
        })
    }

    fn publish(&mut self, value: T) -> Result<usize, StreamError> {
        let mut sample = self
            .port
            .loan_uninit()
            .map_err(|source| StreamError::Loan {
                service: self.service.clone(),
                source,
            })?;
        sample.user_header_mut().seq = self.seq;
        let delivered = sample
            .write_payload(value)
            .send()
            .map_err(|source| StreamError::Send {
                service: self.service.clone(),
                source,
            })?;
        self.seq += 1;
        if let Some(d) = &self.doorbell {
            d.ring(self.seq);
        }
        Ok(delivered)
    }

    fn subscriber_count(&self) -> usize {
        self.factory.dynamic_config().number_of_subscribers()
    }
}

/// Subscriber side of a fixed-size stream with a [`SeqHeader`].
struct FixedSub<T: Debug + ZeroCopySend + IceoryxSend + Copy + 'static> {
    service: String,
    port: Subscriber<ipc::Service, T, SeqHeader>,
}

impl<T: Debug + ZeroCopySend + IceoryxSend + Copy + 'static> Debug for FixedSub<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FixedSub")
            .field("service", &self.service)
            .finish_non_exhaustive()
    }
}

impl<T: Debug + ZeroCopySend + IceoryxSend + Copy + 'static> FixedSub<T> {
    fn new(node: &Node, service: &str, limits: PubSubLimits) -> Result<Self, StreamError> {
        let factory = open_fixed::<T>(node, service, limits)?;
        let port = factory
            .subscriber_builder()
            .buffer_size(limits.buffer)
            .set_degradation_handler(degrade_and_fail)
            .create()
            .map_err(|e| port_err(service, "subscriber", e))?;
        Ok(Self {
            service: service.to_owned(),
            port,
        })
    }

    /// Next sample with its sequence number and publisher, without checking the sequence.
    fn next_raw(
        &self,
    ) -> Result<Option<(u64, iceoryx2::identifiers::UniquePublisherId, T)>, StreamError> {
        let sample = self.port.receive().map_err(|source| StreamError::Receive {
            service: self.service.clone(),
            source,
        })?;
        Ok(sample.map(|s| (s.user_header().seq, s.header().publisher_id(), *s.payload())))
    }
}

// ---------------------------------------------------------------------------------------------
// clock

/// Coordinator side of `clock`.
#[derive(Debug)]
pub struct ClockPublisher(FixedPub<ClockSample>);

impl ClockPublisher {
    pub fn create(node: &Node, topology: &Topology) -> Result<Self, StreamError> {
        FixedPub::new(node, service_names::CLOCK, topology.clock_limits()).map(Self)
    }

    /// Publishes one entry; returns the number of agents (and tools) it was delivered to.
    pub fn publish(&mut self, entry: &ClockSample) -> Result<usize, StreamError> {
        self.0.publish(*entry)
    }

    /// Counts every entry on `doorbell` (the coordinator's [`super::Counter::Stream`]).
    pub fn set_doorbell(&mut self, doorbell: Doorbell) {
        doorbell.ring(self.0.seq);
        self.0.doorbell = Some(doorbell);
    }

    pub fn subscriber_count(&self) -> usize {
        self.0.subscriber_count()
    }
}

/// Agent side of `clock`.
#[derive(Debug)]
pub struct ClockSubscriber {
    port: FixedSub<ClockSample>,
    seq: SeqTracker,
    doorbell: Option<Doorbell>,
}

impl ClockSubscriber {
    pub fn create(node: &Node, topology: &Topology) -> Result<Self, StreamError> {
        Ok(Self {
            port: FixedSub::new(node, service_names::CLOCK, topology.clock_limits())?,
            seq: SeqTracker::default(),
            doorbell: None,
        })
    }

    /// Looks at `doorbell` (the clock publisher's) before receiving.
    pub fn set_doorbell(&mut self, doorbell: Doorbell) {
        self.doorbell = Some(doorbell);
    }

    /// The next clock entry, if one is pending.
    pub fn try_next(&mut self) -> Result<Option<ClockSample>, StreamError> {
        if let Some(d) = &self.doorbell
            && !d.rung(self.seq.next)
        {
            return Ok(None);
        }
        match self.port.next_raw()? {
            None => Ok(None),
            Some((seq, _, entry)) => {
                self.seq.check(&self.port.service, seq)?;
                Ok(Some(entry))
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// metrics

/// Coordinator side of `metrics`. Lossy by default: it never slows down, whatever the readers
/// do. Held for readers ([`MetricsPublisher::holding_for_readers`], `--wait-for-readers`), it
/// never overwrites a sample a reader has not taken: its pool holds exactly one reader buffer of
/// samples (a sample goes back to the pool once every reader has released it), so while the
/// slowest reader's buffer is full the next loan fails and [`MetricsPublisher::try_publish`]
/// says "not yet" instead of iceoryx2 dropping that reader's oldest sample.
#[derive(Debug)]
pub struct MetricsPublisher {
    port: FixedPub<MetricsSample>,
    /// Each reader's buffer when held for readers.
    held_buffer: Option<usize>,
}

/// One subscriber of `metrics`, as the publisher sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MetricsReader {
    /// iceoryx2's id of the reader's node (decimal, as [`super::NodeInfo::id`]).
    pub node_id: String,
    /// Samples its buffer holds.
    pub buffer: usize,
}

impl MetricsPublisher {
    pub fn create(node: &Node, topology: &Topology) -> Result<Self, StreamError> {
        let port = FixedPub::new(node, service_names::METRICS, topology.metrics_limits())?;
        Ok(Self {
            port,
            held_buffer: None,
        })
    }

    /// A publisher that holds back instead of overwriting (see the type).
    pub fn holding_for_readers(node: &Node, topology: &Topology) -> Result<Self, StreamError> {
        let limits = topology.metrics_limits();
        let port = FixedPub::with_pool(node, service_names::METRICS, limits, Some(limits.buffer))?;
        Ok(Self {
            port,
            held_buffer: Some(limits.buffer),
        })
    }

    /// Sends `sample`; the number of readers it reached.
    pub fn publish(&mut self, sample: &MetricsSample) -> Result<usize, StreamError> {
        self.port.publish(*sample)
    }

    /// Sends `sample` if no reader's buffer is full: `Ok(false)` means try again later (only
    /// when held for readers; otherwise the same as [`Self::publish`]).
    pub fn try_publish(&mut self, sample: &MetricsSample) -> Result<bool, StreamError> {
        let full = |r: &Result<usize, StreamError>| {
            matches!(
                r,
                Err(StreamError::Loan {
                    source: LoanError::OutOfMemory,
                    ..
                })
            )
        };
        let mut sent = self.port.publish(*sample);
        if self.held_buffer.is_some() && full(&sent) {
            // A reader that left holds its samples until the connections are brought up to
            // date (iceoryx2 does that on a send, which a failed loan never reaches).
            let _ = self.port.port.update_connections();
            sent = self.port.publish(*sample);
            if full(&sent) {
                return Ok(false);
            }
        }
        sent.map(|_| true)
    }

    /// The buffer a reader needs so that holding back protects it: a smaller one would still
    /// overflow. `None` unless held for readers.
    pub fn held_buffer(&self) -> Option<usize> {
        self.held_buffer
    }

    /// The subscribers attached now.
    pub fn readers(&self) -> Vec<MetricsReader> {
        let mut out = Vec::new();
        self.port.factory.dynamic_config().list_subscribers(|s| {
            out.push(MetricsReader {
                node_id: s.node_id.value().to_string(),
                buffer: s.buffer_size,
            });
            iceoryx2::prelude::CallbackProgression::Continue
        });
        out
    }
}

/// Reader of `metrics`. Lossy by contract: samples a slow reader misses are counted, not
/// reported as errors.
#[derive(Debug)]
pub struct MetricsSubscriber {
    port: FixedSub<MetricsSample>,
    next: Option<u64>,
    lost: u64,
}

impl MetricsSubscriber {
    pub fn create(node: &Node, topology: &Topology) -> Result<Self, StreamError> {
        Ok(Self {
            port: FixedSub::new(node, service_names::METRICS, topology.metrics_limits())?,
            next: None,
            lost: 0,
        })
    }

    pub fn try_next(&mut self) -> Result<Option<MetricsSample>, StreamError> {
        let Some((seq, _, sample)) = self.port.next_raw()? else {
            return Ok(None);
        };
        // A reader may join late, so the first number it sees is its starting point.
        if let Some(expected) = self.next
            && seq != expected
        {
            self.lost += seq.saturating_sub(expected);
            tracing::debug!(expected, seq, "metrics reader fell behind");
        }
        self.next = Some(seq.wrapping_add(1));
        Ok(Some(sample))
    }

    /// Samples missed since this reader saw its first one.
    pub fn lost(&self) -> u64 {
        self.lost
    }
}

// ---------------------------------------------------------------------------------------------
// control

/// Agent / tool side of `control`.
#[derive(Debug)]
pub struct ControlPublisher {
    port: FixedPub<ControlMsg>,
    agent: u32,
}

impl ControlPublisher {
    /// `agent` is the sender's id, `u32::MAX` for an outside tool.
    pub fn create(node: &Node, topology: &Topology, agent: u32) -> Result<Self, StreamError> {
        Self::for_run(node, topology.n_agents(), topology.extra_readers(), agent)
    }

    /// [`ControlPublisher::create`] for a run of `n_agents` agents and `extra` spare slots,
    /// before the topology is known (an agent puts [`ControlPublisher::id`] into its hello).
    pub fn for_run(
        node: &Node,
        n_agents: u32,
        extra: u32,
        agent: u32,
    ) -> Result<Self, StreamError> {
        Ok(Self {
            port: FixedPub::new(
                node,
                service_names::CONTROL,
                control_limits(n_agents, extra),
            )?,
            agent,
        })
    }

    /// The publisher's iceoryx2 id, as every sample it sends carries it.
    pub fn id(&self) -> u128 {
        self.port.port.id().value()
    }

    pub fn send(&mut self, kind: ControlKind, step: u64, code: u32) -> Result<usize, StreamError> {
        self.port.publish(ControlMsg {
            step,
            kind: kind as u32,
            agent: self.agent,
            pid: std::process::id(),
            code,
        })
    }
}

/// A control message as received by the coordinator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReceivedControl {
    /// The decoded kind; `Err(raw)` for a kind this build does not know.
    pub kind: Result<ControlKind, u32>,
    pub msg: ControlMsg,
    /// The sample came from the publisher admitted for the agent it names
    /// ([`ControlSubscriber::admit`]). Only then are its agent and pid more than claims.
    pub verified: bool,
}

/// Coordinator side of `control`. Several publishers share the service: each agent's own,
/// made known by [`ControlSubscriber::admit`], and any an outside tool opens. Sequence numbers
/// are checked for the agents' publishers only; what others send is never an error of the run.
#[derive(Debug)]
pub struct ControlSubscriber {
    port: FixedSub<ControlMsg>,
    /// Admitted publisher id → its agent, and the sequence of each.
    agents: HashMap<u128, (u32, SeqTracker)>,
    /// Declared after `port`, so dropped after it.
    _node: Node,
}

impl ControlSubscriber {
    /// Opens the subscriber on a node of its own ([`COORDINATOR_CONTROL_NODE`]) that keeps the
    /// unread messages of every publisher of `control` when they leave together.
    pub fn create(run: RunId, topology: &Topology) -> Result<Self, StreamError> {
        let limits = topology.control_limits();
        let node = create_receiver_node(run, COORDINATOR_CONTROL_NODE, limits.max_publishers)
            .map_err(Box::new)?;
        Ok(Self {
            port: FixedSub::new(&node, service_names::CONTROL, limits)?,
            agents: HashMap::new(),
            _node: node,
        })
    }

    /// From now on, messages from `publisher` that name `agent` are that agent's.
    pub fn admit(&mut self, agent: u32, publisher: u128) {
        self.agents
            .insert(publisher, (agent, SeqTracker::default()));
    }

    /// The next control message, if one is pending.
    pub fn try_next(&mut self) -> Result<Option<ReceivedControl>, StreamError> {
        let Some((seq, publisher, msg)) = self.port.next_raw()? else {
            return Ok(None);
        };
        let verified = match self.agents.get_mut(&publisher.value()) {
            Some((agent, seqs)) if *agent == msg.agent => {
                seqs.check(&self.port.service, seq)?;
                true
            }
            _ => false,
        };
        Ok(Some(ReceivedControl {
            kind: msg.kind(),
            msg,
            verified,
        }))
    }
}

// ---------------------------------------------------------------------------------------------
// slices: xhat and telemetry

fn slice_publisher<H>(
    factory: &PubSubFactory<ipc::Service, [f64], H>,
    service: &str,
    len: usize,
) -> Result<Publisher<ipc::Service, [f64], H>, StreamError>
where
    H: Debug + ZeroCopySend + Default + Copy + 'static,
{
    factory
        .publisher_builder()
        .initial_max_slice_len(len.max(1))
        .allocation_strategy(AllocationStrategy::Static)
        .max_loaned_samples(2)
        .backpressure_strategy(BackpressureStrategy::DiscardData)
        .set_degradation_handler(degrade_and_fail)
        .create()
        .map_err(|e| port_err(service, "publisher", e))
}

fn slice_subscriber<H>(
    factory: &PubSubFactory<ipc::Service, [f64], H>,
    service: &str,
    limits: PubSubLimits,
) -> Result<Subscriber<ipc::Service, [f64], H>, StreamError>
where
    H: Debug + ZeroCopySend + Default + Copy + 'static,
{
    factory
        .subscriber_builder()
        .buffer_size(limits.buffer)
        .set_degradation_handler(degrade_and_fail)
        .create()
        .map_err(|e| port_err(service, "subscriber", e))
}

fn send_slice<H>(
    port: &Publisher<ipc::Service, [f64], H>,
    service: &str,
    header: H,
    values: &[f64],
) -> Result<usize, StreamError>
where
    H: Debug + ZeroCopySend + Default + Copy + 'static,
{
    let mut sample = port
        .loan_slice_uninit(values.len())
        .map_err(|source| StreamError::Loan {
            service: service.to_owned(),
            source,
        })?;
    *sample.user_header_mut() = header;
    sample
        .write_from_slice(values)
        .send()
        .map_err(|source| StreamError::Send {
            service: service.to_owned(),
            source,
        })
}

/// Receives one slice sample into `out`; returns its header.
fn receive_slice<H>(
    port: &Subscriber<ipc::Service, [f64], H>,
    service: &str,
    out: &mut [f64],
) -> Result<Option<H>, StreamError>
where
    H: Debug + ZeroCopySend + Default + Copy + 'static,
{
    let Some(sample) = port.receive().map_err(|source| StreamError::Receive {
        service: service.to_owned(),
        source,
    })?
    else {
        return Ok(None);
    };
    let payload = sample.payload();
    if payload.len() != out.len() {
        return Err(StreamError::LengthMismatch {
            service: service.to_owned(),
            expected: out.len(),
            got: payload.len(),
        });
    }
    out.copy_from_slice(payload);
    Ok(Some(*sample.user_header()))
}

fn check_len(service: &str, expected: usize, got: usize) -> Result<(), StreamError> {
    if expected == got {
        Ok(())
    } else {
        Err(StreamError::LengthMismatch {
            service: service.to_owned(),
            expected,
            got,
        })
    }
}

type SliceFactory<H> = PubSubFactory<ipc::Service, [f64], H>;

/// Writer of one agent's fixed-length slice stream: checks length, numbers the samples, rings
/// the doorbell.
struct SliceWriter<H: AgentStamped> {
    service: String,
    port: Publisher<ipc::Service, [f64], H>,
    agent: u32,
    len: usize,
    seq: u64,
    doorbell: Option<Doorbell>,
}

/// What a slice stream's end prints of itself (its iceoryx2 port prints nothing useful).
fn slice_end<'a, 'b>(
    f: &'a mut std::fmt::Formatter<'b>,
    name: &str,
    (service, agent, len): (&str, u32, usize),
) -> std::fmt::DebugStruct<'a, 'b> {
    let mut d = f.debug_struct(name);
    d.field("service", &service)
        .field("agent", &agent)
        .field("len", &len);
    d
}

impl<H: AgentStamped> Debug for SliceWriter<H> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        slice_end(f, "SliceWriter", (&self.service, self.agent, self.len))
            .field("seq", &self.seq)
            .finish_non_exhaustive()
    }
}

impl<H: AgentStamped> SliceWriter<H> {
    fn create(
        node: &Node,
        service: String,
        limits: PubSubLimits,
        agent: u32,
        len: usize,
    ) -> Result<(Self, SliceFactory<H>), StreamError> {
        let factory = open_slice::<H>(node, &service, limits)?;
        let port = slice_publisher(&factory, &service, len)?;
        let writer = Self {
            service,
            port,
            agent,
            len,
            seq: 0,
            doorbell: None,
        };
        Ok((writer, factory))
    }

    fn set_doorbell(&mut self, doorbell: Doorbell) {
        doorbell.ring(self.seq);
        self.doorbell = Some(doorbell);
    }

    /// Sends `values` under the header `header(seq, agent)` makes.
    fn publish(
        &mut self,
        header: impl FnOnce(u64, u32) -> H,
        values: &[f64],
    ) -> Result<usize, StreamError> {
        check_len(&self.service, self.len, values.len())?;
        let delivered = send_slice(
            &self.port,
            &self.service,
            header(self.seq, self.agent),
            values,
        )?;
        self.seq += 1;
        if let Some(d) = &self.doorbell {
            d.ring(self.seq);
        }
        Ok(delivered)
    }
}

/// Agent i's side of `agent/<i>/xhat`.
#[derive(Debug)]
pub struct XhatPublisher {
    writer: SliceWriter<XhatHeader>,
    factory: SliceFactory<XhatHeader>,
}

impl XhatPublisher {
    /// `len` is the fixed number of `f64` per estimate.
    pub fn create(
        node: &Node,
        topology: &Topology,
        agent: u32,
        len: usize,
    ) -> Result<Self, StreamError> {
        let service = service_names::agent_xhat(agent);
        let (writer, factory) =
            SliceWriter::create(node, service, topology.xhat_limits(agent), agent, len)?;
        Ok(Self { writer, factory })
    }

    /// Counts every estimate on `doorbell` (this agent's [`super::Counter::Stream`]).
    pub fn set_doorbell(&mut self, doorbell: Doorbell) {
        self.writer.set_doorbell(doorbell);
    }

    /// Publishes the estimate for (step, stage); returns the number of readers reached.
    pub fn publish(&mut self, step: u64, stage: u32, values: &[f64]) -> Result<usize, StreamError> {
        self.writer.publish(
            |seq, agent| XhatHeader {
                seq,
                step,
                stage,
                agent,
            },
            values,
        )
    }

    pub fn subscriber_count(&self) -> usize {
        self.factory.dynamic_config().number_of_subscribers()
    }
}

/// Headers of the per-agent slice streams: a sequence number and the sending agent.
trait AgentStamped: Debug + ZeroCopySend + Default + Copy + 'static {
    fn seq(&self) -> u64;
    fn agent(&self) -> u32;
}

impl AgentStamped for XhatHeader {
    fn seq(&self) -> u64 {
        self.seq
    }
    fn agent(&self) -> u32 {
        self.agent
    }
}

impl AgentStamped for TelemetryHeader {
    fn seq(&self) -> u64 {
        self.seq
    }
    fn agent(&self) -> u32 {
        self.agent
    }
}

/// Reader of one agent's fixed-length slice stream: checks length, sequence and sender.
struct SliceReader<H: AgentStamped> {
    service: String,
    port: Subscriber<ipc::Service, [f64], H>,
    agent: u32,
    len: usize,
    seq: SeqTracker,
    doorbell: Option<Doorbell>,
}

impl<H: AgentStamped> Debug for SliceReader<H> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        slice_end(f, "SliceReader", (&self.service, self.agent, self.len)).finish_non_exhaustive()
    }
}

impl<H: AgentStamped> SliceReader<H> {
    fn create(
        node: &Node,
        service: String,
        limits: PubSubLimits,
        agent: u32,
        len: usize,
    ) -> Result<Self, StreamError> {
        let factory = open_slice::<H>(node, &service, limits)?;
        let port = slice_subscriber(&factory, &service, limits)?;
        Ok(Self {
            service,
            port,
            agent,
            len,
            seq: SeqTracker::default(),
            doorbell: None,
        })
    }

    fn try_next_into(&mut self, out: &mut [f64]) -> Result<Option<H>, StreamError> {
        check_len(&self.service, self.len, out.len())?;
        if let Some(d) = &self.doorbell
            && !d.rung(self.seq.next)
        {
            return Ok(None);
        }
        let Some(header) = receive_slice(&self.port, &self.service, out)? else {
            return Ok(None);
        };
        self.seq.check(&self.service, header.seq())?;
        if header.agent() != self.agent {
            return Err(StreamError::WrongSender {
                service: self.service.clone(),
                expected: self.agent,
                got: header.agent(),
            });
        }
        Ok(Some(header))
    }
}

/// A reader of `agent/<j>/xhat`.
#[derive(Debug)]
pub struct XhatSubscriber(SliceReader<XhatHeader>);

impl XhatSubscriber {
    /// Reads the estimate of agent `of_agent`.
    pub fn create(
        node: &Node,
        topology: &Topology,
        of_agent: u32,
        len: usize,
    ) -> Result<Self, StreamError> {
        let service = service_names::agent_xhat(of_agent);
        let limits = topology.xhat_limits(of_agent);
        SliceReader::create(node, service, limits, of_agent, len).map(Self)
    }

    pub fn agent(&self) -> u32 {
        self.0.agent
    }

    /// Looks at `doorbell` (agent `of_agent`'s [`super::Counter::Stream`]) before receiving.
    pub fn set_doorbell(&mut self, doorbell: Doorbell) {
        self.0.doorbell = Some(doorbell);
    }

    /// Takes the oldest pending estimate (one sample only: a neighbour may already be one stage
    /// ahead) and copies it into `out`, which must have the stream's length.
    pub fn try_next_into(&mut self, out: &mut [f64]) -> Result<Option<XhatHeader>, StreamError> {
        self.0.try_next_into(out)
    }
}

/// Agent i's side of `agent/<i>/telemetry`.
#[derive(Debug)]
pub struct TelemetryPublisher(SliceWriter<TelemetryHeader>);

impl TelemetryPublisher {
    pub fn create(
        node: &Node,
        topology: &Topology,
        agent: u32,
        len: usize,
    ) -> Result<Self, StreamError> {
        let service = service_names::agent_telemetry(agent);
        SliceWriter::create(node, service, topology.telemetry_limits(), agent, len)
            .map(|(w, _)| Self(w))
    }

    /// Counts every sample on `doorbell` (this agent's [`super::Counter::Telemetry`]).
    pub fn set_doorbell(&mut self, doorbell: Doorbell) {
        self.0.set_doorbell(doorbell);
    }

    pub fn publish(
        &mut self,
        step: u64,
        status: u32,
        values: &[f64],
    ) -> Result<usize, StreamError> {
        self.0.publish(
            |seq, agent| TelemetryHeader {
                seq,
                step,
                agent,
                status,
            },
            values,
        )
    }
}

/// The coordinator's reader of `agent/<i>/telemetry`.
#[derive(Debug)]
pub struct TelemetrySubscriber(SliceReader<TelemetryHeader>);

impl TelemetrySubscriber {
    pub fn create(
        node: &Node,
        topology: &Topology,
        of_agent: u32,
        len: usize,
    ) -> Result<Self, StreamError> {
        let service = service_names::agent_telemetry(of_agent);
        SliceReader::create(node, service, topology.telemetry_limits(), of_agent, len).map(Self)
    }

    pub fn agent(&self) -> u32 {
        self.0.agent
    }

    /// Looks at `doorbell` (agent `of_agent`'s [`super::Counter::Telemetry`]) before receiving.
    pub fn set_doorbell(&mut self, doorbell: Doorbell) {
        self.0.doorbell = Some(doorbell);
    }

    pub fn try_next_into(
        &mut self,
        out: &mut [f64],
    ) -> Result<Option<TelemetryHeader>, StreamError> {
        self.0.try_next_into(out)
    }
}
