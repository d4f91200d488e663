//! The clock feed: publishing the grid (times, step sizes, c and g), walked point by point into
//! the [`ClockWindow`], a bounded window ahead of the slowest agent, waking the agents that block, and the abort entry that
//! stops them.

use crate::clock_window::ClockWindow;
use crate::stop::Stop;
use ptbc_runtime::bootstrap;
use ptbc_runtime::ipc::{self, ClockPublisher, Node, SleepBoard, Topology, WakeError, Waker};
use std::sync::Arc;

pub struct ClockFeed<'a> {
    node: &'a Node,
    topo: &'a Topology,
    publisher: ClockPublisher,
    /// Wakers of the agents' events, made when first needed: agents seldom wait for the clock
    /// (it runs a window ahead), and opening N event services up front was a third of the
    /// coordinator's start-up at N = 100.
    agents: Vec<Option<Waker>>,
    /// Who blocks (agents 0..N−1): wake only them.
    board: Arc<SleepBoard>,
}

impl<'a> ClockFeed<'a> {
    pub fn new(
        node: &'a Node,
        topo: &'a Topology,
        publisher: ClockPublisher,
        board: Arc<SleepBoard>,
    ) -> Self {
        Self {
            node,
            topo,
            publisher,
            agents: (0..topo.n_agents()).map(|_| None).collect(),
            board,
        }
    }

    pub fn window(&self) -> usize {
        self.topo.clock_window() as usize
    }

    /// Publishes the points up to a window past the last one written, and wakes the agents.
    pub fn publish_ahead(&mut self, points: &mut ClockWindow) -> Result<(), Stop> {
        let window = self.window();
        let before = points.next();
        while points.next() < points.total() && points.next() < points.done() + window {
            let Some(p) = points.take() else { break };
            self.publisher
                .publish(&bootstrap::to_wire(&p.entry))
                .map_err(|e| Stop::Failed(format!("publishing the clock: {e}")))?;
            points.push(p);
        }
        if points.next() > before {
            self.wake_sleeping_agents()
                .map_err(|e| Stop::Failed(format!("waking agents: {e}")))?;
        }
        Ok(())
    }

    /// Wakes the agents that are blocking (agents still polling see new entries by
    /// themselves, without a kernel wake-up).
    fn wake_sleeping_agents(&mut self) -> Result<(), WakeError> {
        for (i, slot) in self.agents.iter_mut().enumerate() {
            if self.board.flag(i).is_none_or(ipc::is_sleeping) {
                let waker = match slot {
                    Some(w) => w,
                    None => slot.insert(Waker::to_agent(self.node, self.topo, i as u32)?),
                };
                waker.wake()?;
            }
        }
        Ok(())
    }

    /// Tells every agent to stop: an abort entry on the clock, and a wake-up.
    pub fn abort_agents(&mut self) {
        let abort = ipc::ClockSample {
            kind: ipc::ClockKind::Abort as u32,
            ..Default::default()
        };
        let _ = self.publisher.publish(&abort);
        if let Err(e) = self.wake_sleeping_agents() {
            tracing::warn!("waking the agents for the abort: {e}");
        }
    }
}
