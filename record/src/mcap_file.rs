//! `DIR/run.mcap`: the run's channels ([`crate::channels`]) streamed into an MCAP file by a
//! thread of its own, the scenario and the summary as attachments, a metadata record saying how
//! log time maps to simulated time.
//!
//! Memory stays bounded for any N: the caller's thread hands over batches through a bounded
//! queue (it waits when the disk is slower than the run, as the CSV writer does: the recording
//! holds every point), and the MCAP writer streams each chunk (512 KiB) to the file, keeping the
//! message index of the open chunk and one index entry per chunk. The chunk is closed and the
//! file flushed at least every 100 ms, so a run killed mid-way leaves a file whose records up to
//! the chunk open at the kill are whole and CRC-checked (a streaming reader reads them; the open
//! chunk still has the writer's placeholder length, and the summary section and the footer,
//! written at the end, are missing).

use crate::RecordError;
use crate::channels::Channels;
use mcap::records::{MessageHeader, Metadata};
use mcap::{Attachment, WriteOptions, Writer};
use ptbc_numerics::{ClockEntry, MetricsRow, PointSink, Scenario, Summary};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// The file's name in the results directory.
pub const FILE_NAME: &str = "run.mcap";

/// Target size of one chunk (uncompressed).
const CHUNK: u64 = 512 * 1024;
/// Longest time a point waits on the caller's side or in an open chunk.
const FLUSH_EVERY: Duration = Duration::from_millis(100);
/// A batch goes to the thread at this many points or telemetry values, whichever comes first;
/// `QUEUE` batches may wait.
const BATCH: usize = 256;
const BATCH_VALUES: usize = 32 * 1024;
const QUEUE: usize = 16;

/// One grid point, as the thread gets it.
#[derive(Debug)]
pub(crate) struct Point {
    pub entry: ClockEntry,
    pub row: MetricsRow,
    /// Every agent's telemetry when the point is recorded.
    pub telemetry: Option<Vec<f64>>,
}

#[derive(Debug)]
enum Job {
    Points(Vec<Point>),
    Finish(String),
}

/// The MCAP recording of one run (a [`PointSink`] of the result writer).
#[derive(Debug)]
pub struct McapRecorder {
    path: PathBuf,
    batch: Vec<Point>,
    batch_values: usize,
    last_sent: Instant,
    jobs: Option<SyncSender<Job>>,
    thread: Option<JoinHandle<Result<u64, RecordError>>>,
}

/// Removes a `run.mcap` an earlier run left in `dir`: next to this run's results it would be
/// taken for this run's recording.
pub fn remove_stale(dir: &Path) {
    let _ = std::fs::remove_file(dir.join(FILE_NAME));
}

impl McapRecorder {
    /// Creates `dir/run.mcap` with the channels, the scenario and the initial conditions.
    pub fn create(dir: &Path, scenario: &Scenario) -> Result<Self, RecordError> {
        let path = dir.join(FILE_NAME);
        let file = McapFile::create(&path, scenario)?;
        let (jobs, queue) = sync_channel(QUEUE);
        let thread = std::thread::Builder::new()
            .name("ptbc-mcap".into())
            .spawn(move || file.run(queue))
            .map_err(|e| RecordError::io(&path, e))?;
        Ok(Self {
            path,
            batch: Vec::with_capacity(BATCH),
            batch_values: 0,
            last_sent: Instant::now(),
            jobs: Some(jobs),
            thread: Some(thread),
        })
    }

    fn send(&mut self, job: Job) {
        let sent = self.jobs.as_ref().is_some_and(|j| j.send(job).is_ok());
        if !sent {
            // The thread stopped on an error; it is reported when the recorder ends.
            self.jobs = None;
        }
    }

    fn send_batch(&mut self) {
        self.last_sent = Instant::now();
        if self.batch.is_empty() {
            return;
        }
        let points = std::mem::replace(&mut self.batch, Vec::with_capacity(BATCH));
        self.batch_values = 0;
        self.send(Job::Points(points));
    }

    /// Sends what is left, ends the file (with `summary` attached when given) and reports.
    fn end(&mut self, summary: Option<String>) {
        self.send_batch();
        if let Some(s) = summary {
            self.send(Job::Finish(s));
        }
        self.jobs = None;
        let Some(thread) = self.thread.take() else {
            return;
        };
        match thread.join() {
            Ok(Ok(messages)) => {
                tracing::info!(path = %self.path.display(), messages, "MCAP recording written")
            }
            Ok(Err(e)) => tracing::warn!("{e}"),
            Err(_) => tracing::warn!("{}: the MCAP writer panicked", self.path.display()),
        }
    }
}

impl PointSink for McapRecorder {
    fn point(&mut self, entry: &ClockEntry, recorded: bool, telemetry: &[f64], row: &MetricsRow) {
        if self.jobs.is_none() {
            return;
        }
        let telemetry = recorded.then(|| telemetry.to_vec());
        self.batch_values += telemetry.as_ref().map_or(0, Vec::len);
        self.batch.push(Point {
            entry: *entry,
            row: *row,
            telemetry,
        });
        if self.batch.len() >= BATCH
            || self.batch_values >= BATCH_VALUES
            || self.last_sent.elapsed() >= FLUSH_EVERY
        {
            self.send_batch();
        }
    }

    fn finish(mut self: Box<Self>, summary: &Summary) {
        let text = serde_json::to_string_pretty(summary).unwrap_or_default() + "\n";
        self.end(Some(text));
    }
}

impl Drop for McapRecorder {
    /// A run that ends without a summary still closes the file properly (summary section and
    /// footer), with every point it was given.
    fn drop(&mut self) {
        self.end(None);
    }
}

/// The writer thread's side.
struct McapFile {
    path: PathBuf,
    writer: Writer<BufWriter<File>>,
    /// MCAP channel id of each of `channels`.
    ids: Vec<u16>,
    sequence: Vec<u32>,
    channels: Channels,
    messages: u64,
}

impl McapFile {
    fn create(path: &Path, scenario: &Scenario) -> Result<Self, RecordError> {
        let err = |e| RecordError::mcap(path, e);
        let file = File::create(path).map_err(|e| RecordError::io(path, e))?;
        let mut writer = WriteOptions::new()
            .compression(None)
            .chunk_size(Some(CHUNK))
            .profile("")
            .library(concat!("ptbc ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::with_capacity(256 * 1024, file))
            .map_err(err)?;
        let channels = Channels::of(scenario);
        // Metadata and attachments first, outside any chunk: written after the schemas and
        // channels they would close a chunk that holds no message, and Foxglove's and
        // Lichtblick's readers refuse such a chunk (it has no message index).
        writer
            .write_metadata(&run_metadata(scenario, &channels))
            .map_err(err)?;
        let start = channels.log_time(scenario.protocol.t0);
        for (name, media_type, data) in [
            (
                "scenario.toml",
                "application/toml",
                scenario.resolved_toml(),
            ),
            (
                "initial_conditions.json",
                "application/json",
                ptbc_numerics::results::initial_conditions_json(scenario),
            ),
        ] {
            writer
                .attach(&attachment(start, name, media_type, data.into_bytes()))
                .map_err(err)?;
        }
        let mut schemas: BTreeMap<&str, u16> = BTreeMap::new();
        let mut ids = Vec::with_capacity(channels.list().len());
        for c in channels.list() {
            let schema = match schemas.get(c.schema_name) {
                Some(&id) => id,
                None => {
                    let id = writer
                        .add_schema(
                            c.schema_name,
                            crate::channels::SCHEMA_ENCODING,
                            c.schema.as_bytes(),
                        )
                        .map_err(err)?;
                    schemas.insert(c.schema_name, id);
                    id
                }
            };
            ids.push(
                writer
                    .add_channel(
                        schema,
                        &c.topic,
                        crate::channels::MESSAGE_ENCODING,
                        &BTreeMap::new(),
                    )
                    .map_err(err)?,
            );
        }
        Ok(Self {
            path: path.to_path_buf(),
            sequence: vec![0; ids.len()],
            ids,
            writer,
            channels,
            messages: 0,
        })
    }

    fn run(mut self, jobs: Receiver<Job>) -> Result<u64, RecordError> {
        let mut last_flush = Instant::now();
        let mut end_time = 0;
        for job in jobs {
            match job {
                Job::Points(points) => {
                    for p in &points {
                        end_time = self.point(p)?;
                    }
                    if last_flush.elapsed() >= FLUSH_EVERY {
                        last_flush = Instant::now();
                        self.writer
                            .flush()
                            .map_err(|e| RecordError::mcap(&self.path, e))?;
                    }
                }
                Job::Finish(summary) => {
                    let a = attachment(end_time, "summary.json", "application/json", summary);
                    self.writer
                        .attach(&a)
                        .map_err(|e| RecordError::mcap(&self.path, e))?;
                }
            }
        }
        self.writer
            .finish()
            .map_err(|e| RecordError::mcap(&self.path, e))?;
        Ok(self.messages)
    }

    /// Writes one point's messages; returns its log time.
    fn point(&mut self, p: &Point) -> Result<u64, RecordError> {
        let Self {
            writer,
            ids,
            sequence,
            channels,
            messages,
            ..
        } = self;
        let mut result = Ok(());
        channels.encode_point(
            &p.entry,
            &p.row,
            p.telemetry.as_deref(),
            |c, log_time, data| {
                if result.is_err() {
                    return;
                }
                sequence[c] = sequence[c].wrapping_add(1);
                let header = MessageHeader {
                    channel_id: ids[c],
                    sequence: sequence[c],
                    log_time,
                    publish_time: log_time,
                };
                result = writer.write_to_known_channel(&header, data);
                *messages += 1;
            },
        );
        result.map_err(|e| RecordError::mcap(&self.path, e))?;
        Ok(self.channels.log_time(p.entry.t))
    }
}

fn attachment(
    log_time: u64,
    name: &str,
    media_type: &str,
    data: impl Into<Vec<u8>>,
) -> Attachment<'static> {
    Attachment {
        log_time,
        create_time: log_time,
        name: name.into(),
        media_type: media_type.into(),
        data: Cow::Owned(data.into()),
    }
}

/// The `ptbc.run` metadata record: what the run is and how to read its times.
fn run_metadata(scenario: &Scenario, channels: &Channels) -> Metadata {
    let mut m = BTreeMap::new();
    let mut put = |k: &str, v: String| {
        m.insert(k.to_string(), v);
    };
    put("scenario", scenario.name.clone());
    put("agents", scenario.n_agents().to_string());
    put("n", scenario.n().to_string());
    put("m", scenario.m().to_string());
    put("t0", scenario.protocol.t0.to_string());
    put("t_end", scenario.solver.t_end.to_string());
    put("log_time_offset_s", channels.offset().to_string());
    put(
        "log_time",
        "nanoseconds of simulated time: round((t - log_time_offset_s) * 1e9); \
         log_time_offset_s = min(t0, 0)"
            .into(),
    );
    put(
        "groups",
        scenario
            .graph
            .signs()
            .iter()
            .map(|&s| if s > 0 { "1" } else { "2" })
            .collect::<Vec<_>>()
            .join(","),
    );
    Metadata {
        name: "ptbc.run".into(),
        metadata: m,
    }
}
