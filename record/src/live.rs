//! The live view: the run's channels ([`crate::channels`], the same messages as run.mcap) served
//! over the Foxglove WebSocket protocol (`foxglove.websocket.v1`: `serverInfo` and `advertise`
//! as JSON text, each message as a binary `0x01` frame: subscription id u32 LE, log time u64 LE
//! in ns, the JSON payload) to any number of viewers (Foxglove, or a script).
//!
//! A slow or absent viewer never slows the run: the run's thread only offers batches of points
//! to a bounded queue (64 batches) and counts what does not fit; a distributor thread encodes
//! each point once and offers the messages of the channels a viewer subscribed to to its own
//! bounded queue (16 384 messages), counting what a viewer that lags behind misses; each viewer
//! has a thread that writes to it (with a write timeout, after which it is dropped). The server
//! ends with the run: [`PointSink::report`] hands over the rest, every viewer gets what was
//! queued for it and a close frame, the threads are joined, and the counts (viewers, messages
//! sent and dropped) go into summary.json's `foxglove`.

use crate::RecordError;
use crate::channels::{Channels, MESSAGE_ENCODING, SCHEMA_ENCODING};
use crate::mcap_file::Point;
use ptbc_numerics::{ClockEntry, LiveViewReport, MetricsRow, PointSink, Scenario, Summary};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tungstenite::{Message, WebSocket};

/// The WebSocket subprotocol.
pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
/// Where `--foxglove` listens when no address is given.
pub const DEFAULT_ADDR: &str = "127.0.0.1:8765";

/// Batches the run's thread may have handed over and the distributor not yet taken.
const QUEUE: usize = 64;
/// A batch goes to the distributor at this many points or after [`BATCH_AGE`]: handing over
/// point by point would wake its thread for every point, on the run's critical path.
const BATCH: usize = 64;
const BATCH_AGE: Duration = Duration::from_millis(20);
/// Messages waiting for one viewer.
const CLIENT_QUEUE: usize = 16 * 1024;
/// How long the distributor waits for a point before it looks for new viewers.
const POLL: Duration = Duration::from_millis(20);
/// How long a viewer thread waits for the viewer's requests before it sends what is queued.
const READ_POLL: Duration = Duration::from_millis(10);
/// A viewer that does not take a frame for this long is dropped.
const WRITE_TIMEOUT: Duration = Duration::from_secs(2);
/// At the end of the run, how long the viewers have to take what is queued for them before
/// their connections are shut: the run's end never waits longer for a viewer.
const END_GRACE: Duration = Duration::from_secs(1);

#[derive(Debug)]
enum Job {
    Points(Vec<Point>),
    End,
}

/// One encoded message for the viewers.
struct Outgoing {
    channel: usize,
    log_time: u64,
    data: Box<[u8]>,
}

/// What was delivered and what not, for summary.json's `foxglove` at the end.
#[derive(Debug, Default)]
struct Counts {
    /// Viewers that completed the handshake.
    clients: AtomicU64,
    /// Messages written to viewers.
    sent: AtomicU64,
    /// Points the run offered while the distributor's queue was full.
    points: AtomicU64,
    /// Messages of a subscribed channel a viewer missed because its queue was full.
    messages: AtomicU64,
}

impl Counts {
    fn report(&self) -> LiveViewReport {
        LiveViewReport {
            clients: self.clients.load(Ordering::Relaxed),
            sent: self.sent.load(Ordering::Relaxed),
            dropped: self.messages.load(Ordering::Relaxed),
            points_not_served: self.points.load(Ordering::Relaxed),
        }
    }
}

/// The live Foxglove WebSocket server of one run (a [`PointSink`] of the result writer).
#[derive(Debug)]
pub struct LiveServer {
    addr: SocketAddr,
    jobs: Option<SyncSender<Job>>,
    batch: Vec<Point>,
    last_sent: Instant,
    counts: Arc<Counts>,
    thread: Option<JoinHandle<()>>,
}

impl LiveServer {
    /// Listens on `addr` and serves `scenario`'s channels from the first point on.
    pub fn start(addr: SocketAddr, scenario: &Scenario) -> Result<Self, RecordError> {
        let listener =
            TcpListener::bind(addr).map_err(|error| RecordError::Listen { addr, error })?;
        let addr = listener
            .local_addr()
            .map_err(|error| RecordError::Listen { addr, error })?;
        listener
            .set_nonblocking(true)
            .map_err(|error| RecordError::Listen { addr, error })?;
        let (jobs, queue) = sync_channel(QUEUE);
        let counts = Arc::new(Counts::default());
        let distributor = Distributor {
            listener,
            channels: Channels::of(scenario),
            hello: hello_texts(scenario),
            viewers: Vec::new(),
            counts: counts.clone(),
        };
        let thread = std::thread::Builder::new()
            .name("ptbc-foxglove".into())
            .spawn(move || distributor.run(queue))
            .map_err(|error| RecordError::Listen { addr, error })?;
        Ok(Self {
            addr,
            jobs: Some(jobs),
            batch: Vec::with_capacity(BATCH),
            last_sent: Instant::now(),
            counts,
            thread: Some(thread),
        })
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Offers the batch to the distributor; what does not fit is dropped and counted.
    fn send_batch(&mut self) {
        self.last_sent = Instant::now();
        let Some(jobs) = &self.jobs else { return };
        if self.batch.is_empty() {
            return;
        }
        let points = std::mem::replace(&mut self.batch, Vec::with_capacity(BATCH));
        if let Err(TrySendError::Full(Job::Points(p))) = jobs.try_send(Job::Points(points)) {
            self.counts
                .points
                .fetch_add(p.len() as u64, Ordering::Relaxed);
        }
    }

    /// Stops the server (once) and says what it delivered.
    fn end(&mut self) -> LiveViewReport {
        if self.jobs.is_none() {
            return self.counts.report();
        }
        self.send_batch();
        if let Some(jobs) = self.jobs.take() {
            let _ = jobs.send(Job::End);
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        let r = self.counts.report();
        if r.points_not_served > 0 || r.dropped > 0 {
            tracing::warn!(
                "foxglove: {} grid points not served (the server fell behind) and {} messages \
                 not delivered to slow viewers; the results are complete",
                r.points_not_served,
                r.dropped
            );
        }
        r
    }
}

impl PointSink for LiveServer {
    fn point(&mut self, entry: &ClockEntry, recorded: bool, telemetry: &[f64], row: &MetricsRow) {
        if self.jobs.is_none() {
            return;
        }
        self.batch.push(Point {
            entry: *entry,
            row: *row,
            telemetry: recorded.then(|| telemetry.to_vec()),
        });
        if self.batch.len() >= BATCH || self.last_sent.elapsed() >= BATCH_AGE {
            self.send_batch();
        }
    }

    fn report(&mut self, summary: &mut Summary) {
        summary.foxglove = Some(self.end());
    }

    fn finish(mut self: Box<Self>, _summary: &Summary) {
        self.end();
    }
}

impl Drop for LiveServer {
    fn drop(&mut self) {
        self.end();
    }
}

/// `serverInfo` and `advertise`, the first two texts every viewer gets.
fn hello_texts(scenario: &Scenario) -> Arc<[String; 2]> {
    let channels = Channels::of(scenario);
    let info = serde_json::json!({
        "op": "serverInfo",
        "name": format!("ptbc {}", scenario.name),
        "capabilities": [],
        "supportedEncodings": [],
        "metadata": { "scenario": scenario.name, "agents": scenario.n_agents().to_string() },
    });
    let list: Vec<_> = channels
        .list()
        .iter()
        .enumerate()
        .map(|(i, c)| {
            serde_json::json!({
                "id": i + 1,
                "topic": c.topic,
                "encoding": MESSAGE_ENCODING,
                "schemaName": c.schema_name,
                "schema": c.schema,
                "schemaEncoding": SCHEMA_ENCODING,
            })
        })
        .collect();
    let advertise = serde_json::json!({ "op": "advertise", "channels": list });
    Arc::new([info.to_string(), advertise.to_string()])
}

/// A viewer's queue, the channels it subscribed to, its thread, and its socket (to shut it at
/// the end).
struct Viewer {
    queue: SyncSender<Arc<Outgoing>>,
    wanted: Wanted,
    thread: JoinHandle<()>,
    socket: TcpStream,
}

/// Per channel index, whether a viewer subscribed to it (set by its thread, read by the
/// distributor, which queues only those: a viewer's queue is not filled with what it never sends).
type Wanted = Arc<[AtomicBool]>;

/// What a viewer's thread works from.
struct ViewerFeed {
    hello: Arc<[String; 2]>,
    queue: Receiver<Arc<Outgoing>>,
    wanted: Wanted,
    counts: Arc<Counts>,
}

struct Distributor {
    listener: TcpListener,
    channels: Channels,
    hello: Arc<[String; 2]>,
    viewers: Vec<Viewer>,
    counts: Arc<Counts>,
}

impl Distributor {
    fn run(mut self, jobs: Receiver<Job>) {
        loop {
            self.accept();
            match jobs.recv_timeout(POLL) {
                Ok(Job::Points(points)) => points.iter().for_each(|p| self.offer(p)),
                Ok(Job::End) | Err(RecvTimeoutError::Disconnected) => break,
                Err(RecvTimeoutError::Timeout) => {}
            }
        }
        // Every viewer drains its queue and closes, within END_GRACE; one that is slower is
        // cut off.
        let viewers = std::mem::take(&mut self.viewers);
        let deadline = Instant::now() + END_GRACE;
        let mut ending = Vec::with_capacity(viewers.len());
        for Viewer {
            queue,
            thread,
            socket,
            ..
        } in viewers
        {
            drop(queue);
            ending.push((thread, socket));
        }
        while Instant::now() < deadline && ending.iter().any(|(t, _)| !t.is_finished()) {
            std::thread::sleep(Duration::from_millis(5));
        }
        for (thread, socket) in ending {
            if !thread.is_finished() {
                let _ = socket.shutdown(Shutdown::Both);
            }
            let _ = thread.join();
        }
    }

    fn accept(&mut self) {
        while let Ok((stream, peer)) = self.listener.accept() {
            let socket = match stream.try_clone() {
                Ok(s) => s,
                Err(e) => {
                    tracing::warn!(%peer, "foxglove viewer refused: {e}");
                    continue;
                }
            };
            let (queue, rx) = sync_channel(CLIENT_QUEUE);
            let wanted: Wanted = (0..self.channels.list().len())
                .map(|_| AtomicBool::new(false))
                .collect();
            let feed = ViewerFeed {
                hello: self.hello.clone(),
                queue: rx,
                wanted: wanted.clone(),
                counts: self.counts.clone(),
            };
            let spawned = std::thread::Builder::new()
                .name("ptbc-foxglove-viewer".into())
                .spawn(move || {
                    if let Err(e) = serve_viewer(stream, feed) {
                        tracing::info!(%peer, "foxglove viewer ended: {e}");
                    }
                });
            match spawned {
                Ok(thread) => self.viewers.push(Viewer {
                    queue,
                    wanted,
                    thread,
                    socket,
                }),
                Err(e) => tracing::warn!(%peer, "foxglove viewer refused: {e}"),
            }
        }
    }

    fn offer(&mut self, p: &Point) {
        if self.viewers.is_empty() {
            return;
        }
        let mut out = Vec::new();
        self.channels.encode_point(
            &p.entry,
            &p.row,
            p.telemetry.as_deref(),
            |channel, log_time, data| {
                out.push(Arc::new(Outgoing {
                    channel,
                    log_time,
                    data: data.into(),
                }));
            },
        );
        let counts = &self.counts;
        self.viewers.retain(|v| {
            for m in &out {
                if !v.wanted[m.channel].load(Ordering::Relaxed) {
                    continue;
                }
                match v.queue.try_send(m.clone()) {
                    Ok(()) => {}
                    Err(TrySendError::Full(_)) => {
                        counts.messages.fetch_add(1, Ordering::Relaxed);
                    }
                    Err(TrySendError::Disconnected(_)) => return false,
                }
            }
            true
        });
    }
}

/// One viewer: the handshake, the hello texts, then its subscriptions served until the run
/// ends (its queue closes) or the viewer goes.
fn serve_viewer(stream: TcpStream, feed: ViewerFeed) -> Result<(), tungstenite::Error> {
    let ViewerFeed {
        hello,
        queue,
        wanted,
        counts,
    } = feed;
    stream.set_nonblocking(false)?;
    stream.set_write_timeout(Some(WRITE_TIMEOUT))?;
    let mut ws = tungstenite::accept_hdr(stream, choose_subprotocol)
        .map_err(|e| tungstenite::Error::Io(std::io::Error::other(e.to_string())))?;
    counts.clients.fetch_add(1, Ordering::Relaxed);
    ws.get_ref().set_read_timeout(Some(READ_POLL))?;
    for text in hello.iter() {
        ws.send(Message::text(text.clone()))?;
    }
    // Subscription id per channel index.
    let mut subscribed: Vec<Option<u32>> = Vec::new();
    loop {
        match ws.read() {
            Ok(Message::Text(t)) => {
                subscriptions(&t, &mut subscribed);
                for (i, w) in wanted.iter().enumerate() {
                    let on = subscribed.get(i).is_some_and(Option::is_some);
                    w.store(on, Ordering::Relaxed);
                }
            }
            Ok(Message::Close(_)) => return Ok(()),
            Ok(_) => {}
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(e),
        }
        loop {
            match queue.try_recv() {
                Ok(m) => {
                    if let Some(Some(id)) = subscribed.get(m.channel) {
                        ws.write(Message::binary(frame(*id, &m)))?;
                        counts.sent.fetch_add(1, Ordering::Relaxed);
                    }
                }
                Err(std::sync::mpsc::TryRecvError::Empty) => break,
                Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                    ws.flush()?;
                    let _ = ws.close(None);
                    return finish_close(&mut ws);
                }
            }
        }
        ws.flush()?;
    }
}

/// After our close frame: waits briefly for the viewer's, so the connection ends cleanly.
fn finish_close(ws: &mut WebSocket<TcpStream>) -> Result<(), tungstenite::Error> {
    for _ in 0..50 {
        match ws.read() {
            Ok(_) => {}
            Err(tungstenite::Error::ConnectionClosed) => return Ok(()),
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                let _ = ws.flush();
            }
            Err(_) => return Ok(()),
        }
    }
    Ok(())
}

/// The protocol's binary message-data frame.
fn frame(subscription: u32, m: &Outgoing) -> Vec<u8> {
    let mut f = Vec::with_capacity(13 + m.data.len());
    f.push(0x01);
    f.extend_from_slice(&subscription.to_le_bytes());
    f.extend_from_slice(&m.log_time.to_le_bytes());
    f.extend_from_slice(&m.data);
    f
}

/// Applies a viewer's `subscribe` / `unsubscribe` request (others are ignored).
fn subscriptions(text: &str, subscribed: &mut Vec<Option<u32>>) {
    let Ok(v) = serde_json::from_str::<serde_json::Value>(text) else {
        return;
    };
    let ids = |key: &str| v[key].as_array().cloned().unwrap_or_default();
    match v["op"].as_str() {
        Some("subscribe") => {
            for s in ids("subscriptions") {
                let (Some(id), Some(channel)) = (s["id"].as_u64(), s["channelId"].as_u64()) else {
                    continue;
                };
                let (Ok(id), Some(index)) = (u32::try_from(id), (channel as usize).checked_sub(1))
                else {
                    continue;
                };
                if index >= subscribed.len() {
                    subscribed.resize(index + 1, None);
                }
                subscribed[index] = Some(id);
            }
        }
        Some("unsubscribe") => {
            let gone: Vec<u64> = ids("subscriptionIds")
                .iter()
                .filter_map(|i| i.as_u64())
                .collect();
            for s in subscribed.iter_mut() {
                if s.is_some_and(|id| gone.contains(&u64::from(id))) {
                    *s = None;
                }
            }
        }
        _ => {}
    }
}

/// The handshake: the viewer must offer `foxglove.websocket.v1`, which the answer names.
#[allow(clippy::result_large_err)]
fn choose_subprotocol(req: &Request, mut resp: Response) -> Result<Response, ErrorResponse> {
    let offered = req
        .headers()
        .get_all("Sec-WebSocket-Protocol")
        .iter()
        .filter_map(|h| h.to_str().ok())
        .any(|h| h.split(',').any(|p| p.trim() == SUBPROTOCOL));
    if !offered {
        let mut e = ErrorResponse::new(Some(format!("subprotocol {SUBPROTOCOL} required")));
        *e.status_mut() = tungstenite::http::StatusCode::BAD_REQUEST;
        return Err(e);
    }
    resp.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        tungstenite::http::HeaderValue::from_static(SUBPROTOCOL),
    );
    Ok(resp)
}
