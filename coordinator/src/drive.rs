//! The run phase: one wait loop that feeds the clock ([`crate::clock_feed`]), collects the
//! telemetry ([`crate::collection`]), reads the agents' control messages, answers late config
//! requests, and turns quiet slices over to the peer watch ([`crate::peer_watch`]); it holds
//! the clock back while metrics samples wait for a reader ([`crate::readers`]).

use crate::control::{Control, ControlReader, stop_reason};
use crate::peer_watch::Failing;
use crate::readers;
use crate::session::Session;
use crate::stop::{Stop, check_signal};
use ptbc_runtime::bootstrap;
use ptbc_runtime::ipc::{StreamError, WaitError};
use std::time::{Duration, Instant};

/// How often late config requests (hand-started agents) are answered during the run.
const CONFIG_POLL: Duration = Duration::from_millis(20);

/// What one wait of the drive loop brought.
enum Event {
    /// Every agent's telemetry of the current grid point is in.
    Complete,
    Abort(Failing),
    StopRequested {
        pid: u32,
    },
}

/// The first control message that matters to the run phase (`Ready` does not).
fn control_event(control: &mut ControlReader) -> Result<Option<Event>, StreamError> {
    while let Some(msg) = control.try_next()? {
        match msg {
            Control::Abort(f) => return Ok(Some(Event::Abort(f))),
            Control::Stop { pid } => return Ok(Some(Event::StopRequested { pid })),
            Control::Ready(_) => {}
        }
    }
    Ok(None)
}

impl Session<'_> {
    /// The clock and the collection of telemetry, point by point (see [`crate::collection`]
    /// for when a row is written).
    pub fn drive(&mut self) -> Result<(), Stop> {
        let result = self.drive_points();
        // A stop for any other reason than an agent giving up keeps the complete point too.
        if result.is_err() && self.collector.holding() && self.watch.failing().is_none() {
            self.collector.write_held(&mut self.points)?;
        }
        result
    }

    fn drive_points(&mut self) -> Result<(), Stop> {
        let (n, total) = (self.plan.scenario.n_agents(), self.points.total());
        let mut last_config_poll = Instant::now();
        let mut config_warned = false;
        let mut last_peer_check = Instant::now();
        self.watch.progress();
        self.feed.publish_ahead(&mut self.points)?;
        while self.points.done() < total {
            check_signal()?;
            self.update_regime();
            if self.collector.metrics.backed_up() {
                self.release_metrics()?;
            }
            let done = self.points.done() as u64;
            let have = self.collector.have();
            if self.collector.holding()
                && (0..n).all(|i| have[i] || self.watch.gave_up_after(i, done))
            {
                self.collector.write_held(&mut self.points)?;
                continue;
            }
            if let Some(f) = self.watch.failing()
                && done >= f.step
            {
                return Err(self.watch.agent_gave_up(&f, &self.points));
            }
            if last_config_poll.elapsed() >= CONFIG_POLL {
                last_config_poll = Instant::now();
                // A broken config service must not stop a run that no longer needs it.
                if let Err(e) = self.admission.answer_hellos()
                    && !config_warned
                {
                    config_warned = true;
                    tracing::warn!("answering late config requests: {e}");
                }
            }
            if let Some(due) = self.feed.held_until()
                && Instant::now() >= due
                && !self.collector.metrics.backed_up()
            {
                self.watch.progress();
                self.feed.publish_ahead(&mut self.points)?;
            }
            match self.wait_event() {
                Ok(Event::Complete) => self.on_complete()?,
                Ok(Event::Abort(f)) => self.watch.gave_up(f),
                Ok(Event::StopRequested { pid }) => {
                    let when = match self.points.entry(self.points.done()) {
                        Some(e) => format!("at step {} (t = {})", e.index, e.t),
                        None => "before the first grid point".to_string(),
                    };
                    return Err(Stop::Requested(stop_reason(pid, &when)));
                }
                Err(WaitError::Condition(e)) => {
                    return Err(Stop::Failed(format!("telemetry: {e}")));
                }
                Err(WaitError::Wake(e)) => return Err(Stop::Failed(format!("wake-up: {e}"))),
                Err(WaitError::Timeout { .. }) => {
                    let backed_up = self.collector.metrics.backed_up();
                    if backed_up {
                        self.collector
                            .metrics
                            .check_stall(self.watch.progress_timeout())?;
                        // The agents wait for the reader, not the other way round.
                        self.watch.progress();
                    }
                    // A paced slice ends at the held point's due time, a held-back metrics
                    // sample is tried again soon; the peers are still checked, once a full
                    // slice.
                    if (self.feed.held_until().is_some() || backed_up)
                        && last_peer_check.elapsed() < bootstrap::WAIT_SLICE
                    {
                        continue;
                    }
                    last_peer_check = Instant::now();
                    match self.watch.failing() {
                        Some(f) => self.watch.drain(&f, &self.points)?,
                        None => self.watch.check_peers(
                            self.collector.have(),
                            self.collector.collected(),
                            &self.points,
                        )?,
                    }
                }
            }
        }
        // The last samples still wait for a reader.
        while self.collector.metrics.backed_up() {
            check_signal()?;
            self.collector.metrics.flush()?;
            self.collector
                .metrics
                .check_stall(self.watch.progress_timeout())?;
            std::thread::sleep(readers::RETRY);
        }
        Ok(())
    }

    /// Held-back metrics samples go out as the readers make room; once all are out, the clock
    /// goes on.
    fn release_metrics(&mut self) -> Result<(), Stop> {
        if self.collector.metrics.flush()? {
            self.watch.progress();
            if !self.collector.metrics.backed_up() {
                self.feed_if_room()?;
            }
        }
        Ok(())
    }

    /// One wait slice for a control message or the rest of the current grid point.
    fn wait_event(&mut self) -> Result<Event, WaitError<StreamError>> {
        let (control, collector) = (&mut self.control, &mut self.collector);
        let own_flag = self.board.flag(self.plan.topo.n_agents() as usize);
        // A paced clock holding a point back: wake up when it is due.
        let slice = self.feed.held_until().map_or(bootstrap::WAIT_SLICE, |due| {
            due.saturating_duration_since(Instant::now())
                .min(bootstrap::WAIT_SLICE)
        });
        let slice = if collector.metrics.backed_up() {
            slice.min(readers::RETRY)
        } else {
            slice
        };
        self.plan
            .strategy
            .wait_with(&self.listener, slice, own_flag, &mut self.adapt, || {
                if let Some(event) = control_event(control)? {
                    return Ok(Some(event));
                }
                Ok(collector.receive()?.then_some(Event::Complete))
            })
    }

    /// A complete grid point: rows written, and the clock fed once the agents have used half
    /// its window (unless the run is going down).
    fn on_complete(&mut self) -> Result<(), Stop> {
        self.watch.progress();
        self.collector.complete(&mut self.points)?;
        self.feed_if_room()
    }

    /// Feeds the clock once the agents have used half its window, unless the run is going
    /// down or metrics samples wait for a reader.
    fn feed_if_room(&mut self) -> Result<(), Stop> {
        let ahead = self
            .points
            .next()
            .saturating_sub(self.collector.collected());
        if self.watch.failing().is_none()
            && ahead <= self.feed.window() / 2
            && !self.collector.metrics.backed_up()
        {
            self.feed.publish_ahead(&mut self.points)?;
        }
        Ok(())
    }
}
