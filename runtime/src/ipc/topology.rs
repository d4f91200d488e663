//! The communication graph of a run and the iceoryx2 service limits derived from it.
//!
//! iceoryx2's defaults (2 publishers, 8 subscribers, 20 nodes per pub/sub service; 16
//! notifiers/listeners per event) break at N = 10, and an opener may not ask for more than the
//! creator configured. So every process computes the limits from the same [`Topology`], which the
//! agents receive from the coordinator inside their config.

use serde::{Deserialize, Serialize};

/// Agents, their neighbours, the clock window and the spare reader slots of a run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Topology {
    neighbours: Vec<Vec<u32>>,
    clock_window: u32,
    extra_readers: u32,
    xhat_buffer: u32,
}

/// A topology that cannot be turned into services.
#[derive(Debug, thiserror::Error)]
pub enum TopologyError {
    #[error("topology has no agents")]
    Empty,
    #[error("topology has {0} agents; at most {max} are supported", max = Topology::MAX_AGENTS)]
    TooManyAgents(usize),
    #[error("agent {agent}: neighbour {neighbour} is out of range (N = {n})")]
    NeighbourOutOfRange {
        agent: u32,
        neighbour: u32,
        n: usize,
    },
    #[error("agent {agent} lists itself as neighbour")]
    SelfLoop { agent: u32 },
    #[error("agent {agent} lists neighbour {neighbour} twice")]
    DuplicateNeighbour { agent: u32, neighbour: u32 },
    #[error("clock window must be at least 1")]
    ZeroWindow,
}

/// Limits of one pub/sub service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct PubSubLimits {
    pub max_publishers: usize,
    pub max_subscribers: usize,
    pub max_nodes: usize,
    pub buffer: usize,
}

/// Limits of one event service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct EventLimits {
    pub max_notifiers: usize,
    pub max_listeners: usize,
    pub max_nodes: usize,
}

/// Limits of the request-response service `config`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct ReqRespLimits {
    pub max_clients: usize,
    pub max_nodes: usize,
}

impl Topology {
    /// Agent ids are `u32` on the wire, but the limits above scale with N; 4096 keeps every
    /// service far below iceoryx2's internal maxima.
    pub const MAX_AGENTS: usize = 4096;

    /// `neighbours[i]` = agents whose estimate agent `i` reads.
    pub fn new(neighbours: Vec<Vec<u32>>, clock_window: u32) -> Result<Self, TopologyError> {
        let n = neighbours.len();
        if n == 0 {
            return Err(TopologyError::Empty);
        }
        if n > Self::MAX_AGENTS {
            return Err(TopologyError::TooManyAgents(n));
        }
        if clock_window == 0 {
            return Err(TopologyError::ZeroWindow);
        }
        for (agent, list) in (0u32..).zip(&neighbours) {
            for (k, &neighbour) in list.iter().enumerate() {
                if neighbour as usize >= n {
                    return Err(TopologyError::NeighbourOutOfRange {
                        agent,
                        neighbour,
                        n,
                    });
                }
                if neighbour == agent {
                    return Err(TopologyError::SelfLoop { agent });
                }
                if list[..k].contains(&neighbour) {
                    return Err(TopologyError::DuplicateNeighbour { agent, neighbour });
                }
            }
        }
        Ok(Self {
            neighbours,
            clock_window,
            extra_readers: 1,
            xhat_buffer: 4,
        })
    }

    /// Ring of `n` agents, each reading its two neighbours (one for n = 2, none for n = 1).
    pub fn ring(n: u32, clock_window: u32) -> Result<Self, TopologyError> {
        let neighbours = (0..n)
            .map(|i| {
                let mut v = vec![(i + n - 1) % n, (i + 1) % n];
                v.retain(|&j| j != i);
                v.dedup();
                v
            })
            .collect();
        Self::new(neighbours, clock_window)
    }

    /// Reader slots reserved on every service for outside tools (default 1).
    pub fn with_extra_readers(mut self, extra: u32) -> Self {
        self.extra_readers = extra;
        self
    }

    /// Buffer of each estimate subscriber (default 4). In lock-step a neighbour is at most one
    /// (step, stage) ahead, so 2 suffice; the rest is margin.
    pub fn with_xhat_buffer(mut self, buffer: u32) -> Self {
        self.xhat_buffer = buffer.max(1);
        self
    }

    pub fn n_agents(&self) -> u32 {
        // `new` caps the length at MAX_AGENTS, so this never truncates.
        self.neighbours.len() as u32
    }

    pub fn clock_window(&self) -> u32 {
        self.clock_window
    }

    pub fn extra_readers(&self) -> u32 {
        self.extra_readers
    }

    /// Agents whose estimate `agent` reads (empty for an unknown agent).
    pub fn neighbours(&self, agent: u32) -> &[u32] {
        self.neighbours
            .get(agent as usize)
            .map(Vec::as_slice)
            .unwrap_or(&[])
    }

    /// Agents that read `agent`'s estimate.
    pub fn readers_of(&self, agent: u32) -> Vec<u32> {
        (0u32..)
            .zip(&self.neighbours)
            .filter(|(_, list)| list.contains(&agent))
            .map(|(j, _)| j)
            .collect()
    }

    fn n(&self) -> usize {
        self.neighbours.len()
    }

    fn x(&self) -> usize {
        self.extra_readers as usize
    }

    /// Entries an agent may have unread: W in flight plus a final and an abort entry.
    fn clock_buffer(&self) -> usize {
        self.clock_window as usize + 2
    }

    pub(crate) fn clock_limits(&self) -> PubSubLimits {
        PubSubLimits {
            max_publishers: 1,
            max_subscribers: self.n() + self.x(),
            max_nodes: self.n() + 1 + self.x(),
            buffer: self.clock_buffer(),
        }
    }

    pub(crate) fn xhat_limits(&self, agent: u32) -> PubSubLimits {
        let readers = self.readers_of(agent).len();
        PubSubLimits {
            max_publishers: 1,
            max_subscribers: readers + self.x(),
            max_nodes: readers + 1 + self.x(),
            buffer: self.xhat_buffer as usize,
        }
    }

    pub(crate) fn telemetry_limits(&self) -> PubSubLimits {
        PubSubLimits {
            max_publishers: 1,
            max_subscribers: 1 + self.x(),
            max_nodes: 2 + self.x(),
            // An agent runs at most W steps ahead of the coordinator's consumption.
            buffer: self.clock_buffer(),
        }
    }

    pub(crate) fn metrics_limits(&self) -> PubSubLimits {
        PubSubLimits {
            max_publishers: 1,
            max_subscribers: 1 + self.x(),
            max_nodes: 2 + self.x(),
            buffer: 64,
        }
    }

    pub(crate) fn control_limits(&self) -> PubSubLimits {
        control_limits(self.n_agents(), self.extra_readers)
    }

    pub(crate) fn agent_wake_limits(&self, agent: u32) -> EventLimits {
        let writers = self.neighbours(agent).len();
        EventLimits {
            max_notifiers: writers + 1 + self.x(),
            max_listeners: 1,
            max_nodes: writers + 2 + self.x(),
        }
    }

    pub(crate) fn coordinator_wake_limits(&self) -> EventLimits {
        EventLimits {
            max_notifiers: self.n() + self.x(),
            max_listeners: 1,
            max_nodes: self.n() + 1 + self.x(),
        }
    }
}

/// Limits of `config` depend on N only: agents know N from their command line before they have
/// a topology.
/// Config clients beyond the N agents and the extra readers: agents keep their config client
/// for the whole run (see `ConfigLease`), so hand-started agents and tools asking later need
/// slots of their own to be told why they are turned away.
pub(crate) const LATE_CONFIG_CLIENTS: usize = 8;

/// Limits of `control`, from N and X alone: an agent opens it before it knows the topology
/// (its publisher id goes into its hello), and so does every late caller of `config` before it
/// is turned away, hence the same spare slots for them.
pub(crate) fn control_limits(n_agents: u32, extra: u32) -> PubSubLimits {
    let (n, x) = (n_agents as usize, extra as usize);
    PubSubLimits {
        max_publishers: n + x + LATE_CONFIG_CLIENTS,
        max_subscribers: 1 + x,
        max_nodes: n + 1 + 2 * x + LATE_CONFIG_CLIENTS,
        // Buffers are per publisher-subscriber connection; an agent sends Ready and at most
        // one Abort.
        buffer: 8,
    }
}

pub(crate) fn config_limits(n_agents: u32, extra: u32) -> ReqRespLimits {
    let (n, x) = (n_agents as usize, extra as usize);
    ReqRespLimits {
        max_clients: n + x + LATE_CONFIG_CLIENTS,
        max_nodes: n + 1 + x + LATE_CONFIG_CLIENTS,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ring_and_limits() -> Result<(), TopologyError> {
        let t = Topology::ring(10, 16)?;
        assert_eq!(t.neighbours(0), &[9, 1]);
        assert_eq!(t.readers_of(0), vec![1, 9]);
        assert_eq!(t.clock_limits().max_subscribers, 11);
        assert_eq!(t.clock_limits().max_nodes, 12);
        assert_eq!(t.clock_limits().buffer, 18);
        assert_eq!(t.xhat_limits(3).max_subscribers, 3);
        assert_eq!(t.agent_wake_limits(3).max_notifiers, 4);
        assert_eq!(t.coordinator_wake_limits().max_notifiers, 11);
        assert_eq!(Topology::ring(2, 1)?.neighbours(0), &[1]);
        assert!(Topology::ring(1, 1)?.neighbours(0).is_empty());
        Ok(())
    }

    #[test]
    fn invalid_topologies() {
        assert!(matches!(
            Topology::new(vec![], 1),
            Err(TopologyError::Empty)
        ));
        assert!(matches!(
            Topology::new(vec![vec![1], vec![2]], 1),
            Err(TopologyError::NeighbourOutOfRange { agent: 1, .. })
        ));
        assert!(matches!(
            Topology::new(vec![vec![0]], 1),
            Err(TopologyError::SelfLoop { agent: 0 })
        ));
        assert!(matches!(
            Topology::new(vec![vec![1, 1], vec![]], 1),
            Err(TopologyError::DuplicateNeighbour { .. })
        ));
        assert!(matches!(
            Topology::ring(3, 0),
            Err(TopologyError::ZeroWindow)
        ));
    }
}
