//! The clock feed: publishing the grid (times, step sizes, c and g), walked point by point into
//! the [`ClockWindow`], a bounded window ahead of the slowest agent, waking the agents that block, and the abort entry that
//! stops them.

use crate::clock_window::ClockWindow;
use crate::stop::Stop;
use ptbc_runtime::bootstrap;
use ptbc_runtime::ipc::{self, ClockPublisher, Node, SleepBoard, Topology, WakeError, Waker};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// `--pace`: the clock released no faster than `rate` simulated seconds per wall second, the
/// wall clock starting at the first point published.
#[derive(Debug, Clone, Copy)]
pub struct Pace {
    rate: f64,
    start: Option<(Instant, f64)>,
}

impl Pace {
    /// `rate` > 0 and finite (checked by the arguments).
    pub fn new(rate: f64) -> Self {
        Self { rate, start: None }
    }

    /// When the point at simulated time `t` may go out: start + (t − t0)/rate.
    fn due(&mut self, t: f64) -> Instant {
        let (start, t0) = *self.start.get_or_insert((Instant::now(), t));
        let wait = Duration::try_from_secs_f64(((t - t0) / self.rate).max(0.0))
            .unwrap_or(Duration::from_secs(u64::from(u32::MAX)));
        start.checked_add(wait).unwrap_or(start)
    }
}

#[derive(Debug)]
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
    pace: Option<Pace>,
    /// With a pace: when the next point, held back, is due.
    held_until: Option<Instant>,
}

impl<'a> ClockFeed<'a> {
    pub fn new(
        node: &'a Node,
        topo: &'a Topology,
        publisher: ClockPublisher,
        board: Arc<SleepBoard>,
        pace: Option<Pace>,
    ) -> Self {
        Self {
            node,
            topo,
            publisher,
            agents: (0..topo.n_agents()).map(|_| None).collect(),
            board,
            pace,
            held_until: None,
        }
    }

    pub fn window(&self) -> usize {
        self.topo.clock_window() as usize
    }

    /// With a pace, when the point held back is due (the drive loop waits no longer than that).
    pub fn held_until(&self) -> Option<Instant> {
        self.held_until
    }

    /// Publishes the points up to a window past the last one written (with a pace, only those
    /// due by now), and wakes the agents.
    pub fn publish_ahead(&mut self, points: &mut ClockWindow) -> Result<(), Stop> {
        let window = self.window();
        let before = points.next();
        self.held_until = None;
        while points.next() < points.total() && points.next() < points.done() + window {
            if let (Some(pace), Some(p)) = (&mut self.pace, points.peek()) {
                let due = pace.due(p.entry.t);
                if Instant::now() < due {
                    self.held_until = Some(due);
                    break;
                }
            }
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
            match self.board.flag(i) {
                Some(flag) => {
                    ipc::wake_sleeper(flag);
                }
                None => {
                    let waker = match slot {
                        Some(w) => w,
                        None => slot.insert(Waker::to_agent(self.node, self.topo, i as u32)?),
                    };
                    waker.wake()?;
                }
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
