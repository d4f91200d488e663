//! Wake-up events: `agent/<i>/wake` (agent i sleeps on it) and `coordinator/wake`.
//!
//! An event only says "look again"; the data itself travels on the pub/sub streams. Events are
//! level-like (a notification sent while nobody waits is kept until the next wait), so a
//! notification that races with the reader's last check is not lost; the reader still
//! re-checks after every wake-up because wake-ups can also be spurious.
//!
//! iceoryx2 sends lifecycle events on these services too: [`event_ids::NOTIFIER_DEAD`] when a
//! peer's notifier is found dead by the dead-node cleanup (iceoryx2 does this only when some
//! process runs that cleanup — see [`crate::ipc::cleanup_dead_nodes`]), and
//! [`event_ids::NOTIFIER_DROPPED`] when a peer drops its notifier (clean exit). Both wake the
//! sleeper, which then re-checks its condition and can look at [`WakeListener::peer_loss_seen`].

use std::cell::Cell;
use std::sync::atomic::AtomicU32;
use std::time::Duration;

use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::{Notifier, NotifierNotifyError};
use iceoryx2::prelude::{EventId, ServiceName, ipc};

use super::run::Node;
use super::streams::service_names;
use super::topology::{EventLimits, Topology};

/// Event ids used on the wake services.
pub mod event_ids {
    /// "New data is there."
    pub const DATA: usize = 0;
    /// A notifier of a dead process was removed by the dead-node cleanup.
    pub const NOTIFIER_DEAD: usize = 1;
    /// A notifier was dropped (its process exits or closes the port).
    pub const NOTIFIER_DROPPED: usize = 2;
    /// Largest id in use; configured as `event_id_max_value`.
    pub const MAX: usize = 2;
}

type BoxedError = Box<dyn std::error::Error + Send + Sync + 'static>;

/// Failures of the wake-up events. Each names the service.
#[derive(Debug, thiserror::Error)]
pub enum WakeError {
    #[error("event service {service:?}: invalid service name")]
    ServiceName { service: String },
    #[error("event service {service:?}: open or create failed: {source}")]
    OpenService {
        service: String,
        #[source]
        source: BoxedError,
    },
    #[error(
        "event service {service:?}: creating the {port} failed: {source} (a low `ulimit -n` shows up here as an internal failure)"
    )]
    CreatePort {
        service: String,
        port: &'static str,
        #[source]
        source: BoxedError,
    },
    #[error("event service {service:?}: notify failed: {source}")]
    Notify {
        service: String,
        #[source]
        source: NotifierNotifyError,
    },
    #[error("event service {service:?}: wait failed: {source}")]
    Wait {
        service: String,
        #[source]
        source: ListenerWaitError,
    },
}

fn open_event(
    node: &Node,
    service: &str,
    limits: EventLimits,
) -> Result<iceoryx2::service::port_factory::event::PortFactory<ipc::Service>, WakeError> {
    let name = ServiceName::new(service).map_err(|_| WakeError::ServiceName {
        service: service.to_owned(),
    })?;
    node.service_builder(&name)
        .event()
        .max_notifiers(limits.max_notifiers)
        .max_listeners(limits.max_listeners)
        .max_nodes(limits.max_nodes)
        .event_id_max_value(event_ids::MAX)
        .notifier_dead_event(EventId::new(event_ids::NOTIFIER_DEAD))
        .notifier_dropped_event(EventId::new(event_ids::NOTIFIER_DROPPED))
        .disable_notifier_created_event()
        .open_or_create()
        .map_err(|e| WakeError::OpenService {
            service: service.to_owned(),
            source: Box::new(e),
        })
}

/// The listener a process sleeps on.
#[derive(Debug)]
pub struct WakeListener {
    service: String,
    port: Listener<ipc::Service>,
    peer_loss: Cell<bool>,
}

impl WakeListener {
    /// Agent `agent`'s own listener on `agent/<agent>/wake`.
    pub fn for_agent(node: &Node, topology: &Topology, agent: u32) -> Result<Self, WakeError> {
        Self::new(
            node,
            &service_names::agent_wake(agent),
            topology.agent_wake_limits(agent),
        )
    }

    /// The coordinator's listener on `coordinator/wake`.
    pub fn for_coordinator(node: &Node, topology: &Topology) -> Result<Self, WakeError> {
        Self::new(
            node,
            service_names::COORDINATOR_WAKE,
            topology.coordinator_wake_limits(),
        )
    }

    fn new(node: &Node, service: &str, limits: EventLimits) -> Result<Self, WakeError> {
        let factory = open_event(node, service, limits)?;
        let port = factory
            .listener_builder()
            .create()
            .map_err(|e| WakeError::CreatePort {
                service: service.to_owned(),
                port: "listener",
                source: Box::new(e),
            })?;
        Ok(Self {
            service: service.to_owned(),
            port,
            peer_loss: Cell::new(false),
        })
    }

    pub fn service(&self) -> &str {
        &self.service
    }

    /// True once a notifier-dead or notifier-dropped event was seen: some peer went away.
    pub fn peer_loss_seen(&self) -> bool {
        self.peer_loss.get()
    }

    fn record(&self, id: EventId) {
        let id = id.as_value();
        if id == event_ids::NOTIFIER_DEAD || id == event_ids::NOTIFIER_DROPPED {
            self.peer_loss.set(true);
        }
    }

    /// Consumes pending events without blocking (e.g. stale wake-ups before a new phase).
    pub fn drain(&self) -> Result<(), WakeError> {
        self.port
            .try_wait(|a| self.record(a.id))
            .map(|_| ())
            .map_err(|source| self.wait_err(source))
    }

    /// Blocks until an event arrives or `timeout` passes. A signal interrupting the wait is a
    /// wake-up like any other: the caller re-checks its condition (where a stop flag set by the
    /// process' own signal handler belongs).
    pub(crate) fn block(&self, timeout: Duration) -> Result<(), WakeError> {
        // iceoryx2 0.10 sets the timeout as SO_RCVTIMEO in whole microseconds, truncated, and
        // a zero SO_RCVTIMEO means "no timeout": a wait of less than 1 µs would block until the
        // next event, possibly forever. So: nothing left to wait is a poll, and the rest is
        // rounded up to whole microseconds.
        let micros = timeout.as_nanos().div_ceil(1000);
        if micros == 0 {
            return self.drain();
        }
        let timeout = Duration::from_micros(u64::try_from(micros).unwrap_or(u64::MAX));
        match self.port.timed_wait(|a| self.record(a.id), timeout) {
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => Ok(()),
            Err(source) => Err(self.wait_err(source)),
        }
    }

    fn wait_err(&self, source: ListenerWaitError) -> WakeError {
        WakeError::Wait {
            service: self.service.clone(),
            source,
        }
    }
}

/// A notifier pointing at one peer's wake service.
#[derive(Debug)]
pub struct Waker {
    service: String,
    port: Notifier<ipc::Service>,
}

impl Waker {
    /// Notifier on `agent/<agent>/wake` (used by the coordinator and by `agent`'s readers'
    /// writers, i.e. the agents `agent` reads from).
    pub fn to_agent(node: &Node, topology: &Topology, agent: u32) -> Result<Self, WakeError> {
        Self::new(
            node,
            &service_names::agent_wake(agent),
            topology.agent_wake_limits(agent),
        )
    }

    /// Notifier on `coordinator/wake` (used by every agent).
    pub fn to_coordinator(node: &Node, topology: &Topology) -> Result<Self, WakeError> {
        Self::new(
            node,
            service_names::COORDINATOR_WAKE,
            topology.coordinator_wake_limits(),
        )
    }

    fn new(node: &Node, service: &str, limits: EventLimits) -> Result<Self, WakeError> {
        let factory = open_event(node, service, limits)?;
        let port = factory
            .notifier_builder()
            .default_event_id(EventId::new(event_ids::DATA))
            .create()
            .map_err(|e| WakeError::CreatePort {
                service: service.to_owned(),
                port: "notifier",
                source: Box::new(e),
            })?;
        Ok(Self {
            service: service.to_owned(),
            port,
        })
    }

    pub fn service(&self) -> &str {
        &self.service
    }

    /// Wakes the peer if it blocks: through `flag`, its slot on the run's sleep board (a
    /// futex, [`super::wake_sleeper`]; nothing to do while it polls), or, without the board,
    /// through its wake event.
    pub fn wake_if_blocking(&self, flag: Option<&AtomicU32>) -> Result<(), WakeError> {
        match flag {
            Some(flag) => {
                super::wake_sleeper(flag);
                Ok(())
            }
            None => self.wake().map(|_| ()),
        }
    }

    /// Wakes the listener; returns how many listeners were notified (0 if the peer is gone or
    /// not there yet).
    pub fn wake(&self) -> Result<usize, WakeError> {
        self.port.notify().map_err(|source| WakeError::Notify {
            service: self.service.clone(),
            source,
        })
    }
}
