//! The iceoryx2 side of a bridge: the estimates that cross hosts in both directions, the
//! wake-ups of the local readers, and the pace of the bridge's loop.
//!
//! A bridge stands in, on its host, for every process of the run that lives elsewhere: it
//! publishes a remote agent's `agent/<j>/xhat` (counted on the sleep board in j's slot, so local
//! readers see it as they would see j) and subscribes to the local estimates that remote agents
//! read. Each estimate crosses once per host, whatever number of readers it has there.

use crate::wire::{self, Body};
use crate::zlink::{Outlet, Session};
use ptbc_runtime::ipc::{
    self, Counter, Doorbell, Node, RunId, SleepBoard, Topology, Waker, XhatPublisher,
    XhatSubscriber,
};
use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Failures of a bridge's run, as one line.
pub type Fail = String;

pub fn fail<E: std::fmt::Display>(what: &str) -> impl FnOnce(E) -> Fail + '_ {
    move |e| format!("{what}: {e}")
}

/// Estimates across hosts and the wakers of local processes.
#[derive(Debug)]
pub struct Relay {
    board: Option<Arc<SleepBoard>>,
    /// Local agents whose estimate some remote agent reads, with the Zenoh stream it goes out on.
    xhat_out: Vec<(XhatSubscriber, Outlet)>,
    /// Remote agents some local agent reads: their stand-in publisher and the local readers.
    xhat_in: HashMap<u32, (XhatPublisher, Vec<u32>)>,
    /// Wakers of local agents (by id) and of the coordinator (slot N), opened on first use.
    wakers: HashMap<usize, Waker>,
    buf: Vec<f64>,
}

impl Relay {
    /// Creates the estimate ports of a host whose agents are those `here` accepts (subscribers
    /// first). `node_of(j)` is the node a stand-in publisher of remote agent j goes on; the
    /// Zenoh streams are the run's on `session`.
    pub fn create<'n>(
        main: &Node,
        node_of: impl Fn(u32) -> &'n Node,
        topo: &Topology,
        here: impl Fn(u32) -> bool,
        board: Option<Arc<SleepBoard>>,
        (session, run): (&Session, RunId),
        n: usize,
    ) -> Result<Self, Fail> {
        let mut xhat_out = Vec::new();
        let mut xhat_in = HashMap::new();
        for i in 0..topo.n_agents() {
            let readers = topo.readers_of(i);
            if here(i) && readers.iter().any(|&r| !here(r)) {
                let sub = XhatSubscriber::create(main, topo, i, n)
                    .map_err(fail("bridge estimate subscriber"))?;
                let out = Outlet::declare(session, wire::xhat_key(run, i))
                    .map_err(fail("bridge estimate stream"))?;
                xhat_out.push((sub, out));
            }
        }
        for j in 0..topo.n_agents() {
            let local: Vec<u32> = topo
                .readers_of(j)
                .into_iter()
                .filter(|&r| here(r))
                .collect();
            if !here(j) && !local.is_empty() {
                let mut publisher = XhatPublisher::create(node_of(j), topo, j, n)
                    .map_err(fail("stand-in estimate publisher"))?;
                if let Some(bell) = board
                    .as_ref()
                    .and_then(|b| Doorbell::new(b.clone(), j as usize, Counter::Stream))
                {
                    publisher.set_doorbell(bell);
                }
                xhat_in.insert(j, (publisher, local));
            }
        }
        Ok(Self {
            board,
            xhat_out,
            xhat_in,
            wakers: HashMap::new(),
            buf: vec![0.0; n],
        })
    }

    /// The remote agents whose estimates agents here read, in order.
    pub fn remote_sources(&self) -> impl Iterator<Item = u32> + use<> {
        let mut js: Vec<u32> = self.xhat_in.keys().copied().collect();
        js.sort_unstable();
        js.into_iter()
    }

    pub fn board(&self) -> Option<&Arc<SleepBoard>> {
        self.board.as_ref()
    }

    /// Sends every estimate the local agents published since the last call; true if any.
    pub fn pump_out(&mut self) -> Result<bool, Fail> {
        let mut moved = false;
        for (sub, out) in &mut self.xhat_out {
            while let Some(h) = sub
                .try_next_into(&mut self.buf)
                .map_err(fail("bridge estimate subscriber"))?
            {
                out.send(Body::Xhat {
                    step: h.step,
                    stage: h.stage,
                    values: self.buf.clone(),
                })
                .map_err(|e| e.to_string())?;
                moved = true;
            }
        }
        Ok(moved)
    }

    /// Publishes remote agent `agent`'s estimate here and wakes its local readers.
    pub fn deliver_xhat(
        &mut self,
        main: &Node,
        topo: &Topology,
        agent: u32,
        step: u64,
        stage: u32,
        values: &[f64],
    ) -> Result<(), Fail> {
        let Some((publisher, readers)) = self.xhat_in.get_mut(&agent) else {
            return Err(format!(
                "an estimate of agent {} arrived, but no agent here reads it",
                agent + 1
            ));
        };
        publisher
            .publish(step, stage, values)
            .map_err(fail("stand-in estimate publisher"))?;
        let readers = readers.clone();
        for r in readers {
            self.wake(main, topo, r as usize)?;
        }
        Ok(())
    }

    /// Wakes the process of board slot `slot` (agent `slot`, or the coordinator at N) if it is
    /// about to block.
    pub fn wake(&mut self, main: &Node, topo: &Topology, slot: usize) -> Result<(), Fail> {
        // With the board, a blocking process sleeps on its flag (a futex), not on its event.
        if let Some(flag) = self.board.as_ref().and_then(|b| b.flag(slot)) {
            ipc::wake_sleeper(flag);
            return Ok(());
        }
        let waker = match self.wakers.entry(slot) {
            std::collections::hash_map::Entry::Occupied(o) => o.into_mut(),
            std::collections::hash_map::Entry::Vacant(v) => {
                let w = if slot == topo.n_agents() as usize {
                    Waker::to_coordinator(main, topo)
                } else {
                    Waker::to_agent(main, topo, slot as u32)
                };
                v.insert(w.map_err(fail("bridge waker"))?)
            }
        };
        waker.wake().map_err(fail("bridge waker"))?;
        Ok(())
    }
}

/// How long the bridge's loop waits for Zenoh messages between looks at its iceoryx2 ports:
/// short while messages flow (a lock-step round waits for each), longer once it has been quiet.
#[derive(Debug)]
pub struct Pace {
    last_activity: Instant,
}

impl Default for Pace {
    fn default() -> Self {
        Self {
            last_activity: Instant::now(),
        }
    }
}

impl Pace {
    pub fn moved(&mut self) {
        self.last_activity = Instant::now();
    }

    pub fn timeout(&self) -> Duration {
        if self.last_activity.elapsed() < Duration::from_millis(50) {
            Duration::from_micros(20)
        } else {
            Duration::from_millis(1)
        }
    }
}
