//! Collection: every agent's telemetry of a grid point, gathered into one row, written to the
//! result files and published on the live `metrics` stream; progress lines to the launcher.
//!
//! A grid point's row is written once every agent has shown that it *finished* that step: by
//! its telemetry of the next point, or by giving up at a later step. So the rows on disk are
//! exactly those `ptbc simulate` writes, also when an agent fails in the middle of a step (its
//! telemetry of that point is already out then). The last point has no next one and is written
//! as soon as it is complete.

use crate::clock_window::ClockWindow;
use crate::readers::MetricsOut;
use crate::say;
use crate::stop::Stop;
use anyhow::anyhow;
use ptbc_numerics::results::ResultWriter;
use ptbc_runtime::ipc::{self, MetricsSample, StreamError, TelemetrySubscriber};
use std::time::{Duration, Instant};

/// How often the results on disk are brought up to date, so a coordinator killed mid-run
/// leaves what it gathered (the progress line to the launcher goes out at the same rate).
const FLUSH_EVERY: Duration = Duration::from_millis(100);

#[derive(Debug)]
pub struct Collector {
    subs: Vec<TelemetrySubscriber>,
    /// Values of one agent's telemetry.
    len: usize,
    writer: Option<ResultWriter>,
    pub metrics: MetricsOut,
    /// Last progress line to the launcher (and flush of the result files).
    last_report: Instant,
    /// Telemetry of grid point `collected`, filling up.
    telemetry: Vec<f64>,
    /// A complete grid point (index `done`) waiting until every agent has finished it.
    held: Vec<f64>,
    holding: bool,
    /// Which agents' telemetry of `collected` is in.
    have: Vec<bool>,
    /// Agents whose telemetry can no longer be read (their process took its shared memory
    /// along); the peer watch reports how they left.
    gone: Vec<bool>,
    collected: usize,
}

impl Collector {
    pub fn new(
        subs: Vec<TelemetrySubscriber>,
        len: usize,
        writer: ResultWriter,
        metrics: MetricsOut,
    ) -> Self {
        let n = subs.len();
        Self {
            subs,
            len,
            writer: Some(writer),
            metrics,
            last_report: Instant::now(),
            telemetry: vec![0.0; n * len],
            held: vec![0.0; n * len],
            holding: false,
            have: vec![false; n],
            gone: vec![false; n],
            collected: 0,
        }
    }

    /// The grid point being collected.
    pub fn collected(&self) -> usize {
        self.collected
    }

    /// Which agents' telemetry of the point being collected is in.
    pub fn have(&self) -> &[bool] {
        &self.have
    }

    /// A complete point waits for its agents to finish it.
    pub fn holding(&self) -> bool {
        self.holding
    }

    /// The result writer, for the summary.
    pub fn take_writer(&mut self) -> Option<ResultWriter> {
        self.writer.take()
    }

    /// Takes in whatever telemetry of the point being collected has come; true once every
    /// agent's is in.
    pub fn receive(&mut self) -> Result<bool, StreamError> {
        let (len, collecting) = (self.len, self.collected as u64);
        for (i, sub) in self.subs.iter_mut().enumerate() {
            if self.have[i] || self.gone[i] {
                continue;
            }
            let got = match sub.try_next_into(&mut self.telemetry[i * len..(i + 1) * len]) {
                Err(e) if e.sender_gone() => {
                    tracing::debug!("agent {}: {e}", i + 1);
                    self.gone[i] = true;
                    continue;
                }
                got => got?,
            };
            if let Some(h) = got {
                if h.step != collecting {
                    return Err(StreamError::Gap {
                        service: ipc::service_names::agent_telemetry(i as u32),
                        expected: collecting,
                        got: h.step,
                    });
                }
                self.have[i] = true;
            }
        }
        Ok(self.have.iter().all(|&h| h))
    }

    /// Every agent's telemetry of the point being collected is in: the held point is finished
    /// (write it), and this one is held, or written if it is the last.
    pub fn complete(&mut self, points: &mut ClockWindow) -> Result<(), Stop> {
        if self.holding {
            self.write_held(points)?;
        }
        if self.collected + 1 == points.total() {
            let telemetry = std::mem::take(&mut self.telemetry);
            let written = self.write_row(points, &telemetry);
            self.telemetry = telemetry;
            written?;
            self.holding = false;
        } else {
            std::mem::swap(&mut self.held, &mut self.telemetry);
            self.holding = true;
        }
        self.collected += 1;
        self.have.fill(false);
        Ok(())
    }

    /// Writes the held point (every agent has finished it).
    pub fn write_held(&mut self, points: &mut ClockWindow) -> Result<(), Stop> {
        let held = std::mem::take(&mut self.held);
        let written = self.write_row(points, &held);
        self.held = held;
        written?;
        self.holding = false;
        Ok(())
    }

    /// Writes the row of the window's front point, and only then lets the point go.
    fn write_row(&mut self, points: &mut ClockWindow, telemetry: &[f64]) -> Result<(), Stop> {
        let total = points.total();
        let p = *points
            .front()
            .ok_or_else(|| anyhow!("grid point {} was never published", points.done()))?;
        let writer = self.writer.as_mut().ok_or_else(|| anyhow!("no writer"))?;
        let row = writer
            .push(&p.entry, p.recorded, telemetry)
            .map_err(anyhow::Error::from)?;
        points.pop_written();
        self.metrics
            .push(MetricsSample::from_row(p.entry.index, &row))?;
        let done = points.done();
        if self.last_report.elapsed() >= FLUSH_EVERY || done == total {
            self.last_report = Instant::now();
            writer.flush().map_err(anyhow::Error::from)?;
            say(&format!("progress {done} {total} {}", row.t));
        }
        Ok(())
    }
}
