//! The live `metrics` stream and the readers it waits for (`--wait-for-readers K`): the
//! start-up wait until K readers are attached, the samples held back while a reader's buffer is
//! full, the removal of a reader that died (its port would hold the run back until the progress
//! timeout), and the verdict on a reader that stopped reading.
//!
//! Without the flag the stream is lossy: a sample goes out once, to whoever keeps up, and a
//! failed send is ignored (no reader is part of the run). With it, every sample is queued and
//! sent as soon as no reader's buffer is full ([`MetricsPublisher::try_publish`]); the drive
//! loop stops feeding the clock while samples wait, so the queue stays within a clock window.

use crate::peer_watch::PeerWatch;
use crate::stop::{Stop, check_signal};
use ptbc_runtime::ipc::{self, MetricsPublisher, MetricsSample, Node, RunId, Topology};
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// How often the start-up wait checks that the admitted agents are still alive.
const LIVENESS_CHECK: Duration = Duration::from_millis(500);

/// How often a held-back sample is tried again (a reader's read does not wake the coordinator).
pub const RETRY: Duration = Duration::from_millis(1);

/// How long samples may be held back before the readers' nodes are looked at for a dead one,
/// and how often while they stay held: listing the run's nodes reads a file per node, too much
/// for every retry, and a reader that is merely slow gets its buffer's worth of time anyway.
const DEAD_READER_CHECK: Duration = Duration::from_millis(200);

#[derive(Debug)]
pub struct MetricsOut {
    publisher: MetricsPublisher,
    run: RunId,
    /// Readers waited for; 0: lossy.
    readers: u32,
    /// Samples not sent yet, oldest first (only when waiting for readers).
    pending: VecDeque<MetricsSample>,
    /// Since when the oldest pending sample has been refused.
    blocked_since: Option<Instant>,
    /// When the readers' nodes were last looked at for a dead one.
    last_dead_check: Option<Instant>,
}

impl MetricsOut {
    /// The `metrics` publisher of the run; held for readers when `readers` > 0.
    pub fn create(
        node: &Node,
        topo: &Topology,
        run: RunId,
        readers: u32,
    ) -> Result<Self, ipc::StreamError> {
        let publisher = if readers > 0 {
            MetricsPublisher::holding_for_readers(node, topo)?
        } else {
            MetricsPublisher::create(node, topo)?
        };
        Ok(Self {
            publisher,
            run,
            readers,
            pending: VecDeque::new(),
            blocked_since: None,
            last_dead_check: None,
        })
    }

    /// The sample of a row just written.
    pub fn push(&mut self, sample: MetricsSample) -> Result<(), Stop> {
        if self.readers == 0 {
            // Lossy by contract: nobody in the run reads it.
            let _ = self.publisher.publish(&sample);
            return Ok(());
        }
        self.pending.push_back(sample);
        self.flush().map(|_| ())
    }

    /// Sends what the readers have room for; true if anything went out.
    pub fn flush(&mut self) -> Result<bool, Stop> {
        let mut sent = false;
        while let Some(sample) = self.pending.front() {
            let went = self
                .publisher
                .try_publish(sample)
                .map_err(|e| Stop::Failed(format!("live metrics (--wait-for-readers): {e}")))?;
            if !went {
                self.blocked_since.get_or_insert_with(Instant::now);
                return Ok(sent);
            }
            self.pending.pop_front();
            self.blocked_since = None;
            sent = true;
        }
        Ok(sent)
    }

    /// Samples wait for a reader: the clock must not run further ahead.
    pub fn backed_up(&self) -> bool {
        !self.pending.is_empty()
    }

    /// `Err` once a reader has kept the oldest sample out for longer than `limit`. A reader
    /// whose process died (SIGKILL, crash) is removed first: its port keeps its full buffer
    /// until somebody cleans up its node, and the run goes on for the readers left.
    pub fn check_stall(&mut self, limit: Duration) -> Result<(), Stop> {
        let Some(since) = self.blocked_since else {
            return Ok(());
        };
        if since.elapsed() >= DEAD_READER_CHECK
            && self
                .last_dead_check
                .is_none_or(|t| t.elapsed() >= DEAD_READER_CHECK)
        {
            self.last_dead_check = Some(Instant::now());
            if self.remove_dead_readers() {
                self.blocked_since = None;
                return Ok(());
            }
        }
        let stalled = since.elapsed();
        if stalled <= limit {
            return Ok(());
        }
        let step = self.pending.front().map_or(0, |s| s.step);
        Err(Stop::Failed(format!(
            "--wait-for-readers: a metrics reader read nothing for {:.1} s (its buffer of {} \
             samples is full) at step {step}; readers attached: {}; the run stopped there \
             (--progress-timeout)",
            stalled.as_secs_f64(),
            self.publisher.held_buffer().unwrap_or(0),
            self.describe_readers()
        )))
    }

    /// Removes the resources of the run's dead nodes if one of them holds a metrics reader;
    /// true if it did.
    fn remove_dead_readers(&self) -> bool {
        let Ok(nodes) = ipc::list_nodes(self.run) else {
            return false;
        };
        let readers = self.publisher.readers();
        let dead: Vec<String> = nodes
            .iter()
            .filter(|n| {
                n.state == ipc::PeerState::Dead && readers.iter().any(|r| r.node_id == n.id)
            })
            .map(|n| {
                let pid = n.pid.map_or("?".to_string(), |p| p.to_string());
                format!("node {} (pid {pid})", n.name)
            })
            .collect();
        if dead.is_empty() {
            return false;
        }
        match ipc::cleanup_dead_nodes(self.run) {
            Ok(report) if report.cleaned > 0 => {
                tracing::warn!(
                    "--wait-for-readers: metrics reader {} died; its port was removed and the run \
                     goes on for the {} reader(s) left",
                    dead.join(", "),
                    readers.len().saturating_sub(dead.len())
                );
                true
            }
            Ok(_) => false,
            Err(e) => {
                tracing::warn!("--wait-for-readers: removing a dead metrics reader failed: {e}");
                false
            }
        }
    }

    /// The readers attached, by node name and pid (and state, if not alive).
    fn describe_readers(&self) -> String {
        let nodes = ipc::list_nodes(self.run).unwrap_or_default();
        let names: Vec<String> = self
            .publisher
            .readers()
            .iter()
            .map(|r| match nodes.iter().find(|n| n.id == r.node_id) {
                Some(n) => {
                    let pid = n.pid.map_or("?".to_string(), |p| p.to_string());
                    let state = match n.state {
                        ipc::PeerState::Alive => String::new(),
                        other => format!(", {other:?}").to_lowercase(),
                    };
                    format!("node {} (pid {pid}{state})", n.name)
                }
                None => format!("node id {}", r.node_id),
            })
            .collect();
        if names.is_empty() {
            "none".into()
        } else {
            names.join(", ")
        }
    }

    /// Before step 0: waits until the readers asked for are attached with a full buffer
    /// (a smaller one would still overflow), until `deadline`.
    pub fn wait_for_readers(
        &self,
        watch: &PeerWatch,
        deadline: Instant,
        startup_timeout: f64,
    ) -> Result<(), Stop> {
        let Some(buffer) = self.publisher.held_buffer() else {
            return Ok(());
        };
        let k = self.readers as usize;
        let mut last_liveness = Instant::now();
        loop {
            check_signal()?;
            let readers = self.publisher.readers();
            let full = readers.iter().filter(|r| r.buffer >= buffer).count();
            if full >= k {
                tracing::info!(readers = full, "metrics readers attached");
                return Ok(());
            }
            if Instant::now() > deadline {
                let small = readers.len() - full;
                let small = if small > 0 {
                    format!(
                        " ({small} more with a buffer below {buffer} samples, which would lose \
                         samples: open the subscriber with the default buffer)"
                    )
                } else {
                    String::new()
                };
                return Err(Stop::Failed(format!(
                    "--wait-for-readers {k}: {full} of {k} readers attached to metrics within \
                     {startup_timeout} s (--startup-timeout){small}"
                )));
            }
            if last_liveness.elapsed() >= LIVENESS_CHECK {
                last_liveness = Instant::now();
                watch.check_admitted_alive()?;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}
