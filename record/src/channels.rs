//! The channels of a recording and of the live view, and their messages: one definition for the
//! MCAP file and the Foxglove WebSocket server, so both carry the same bytes.
//!
//! Every message is a JSON object (message encoding `json`) described by a JSON Schema (schema
//! encoding `jsonschema`), which Foxglove and PlotJuggler plot without a plugin. Numbers are
//! written with Ryū, the shortest text that reads back as the same f64 (the same digits as the
//! CSV files); a NaN or infinity, which JSON cannot hold, is written as `null` (the schemas
//! still say `number`: Foxglove's schema reader takes one type name per field).
//!
//! Log time: simulated time in nanoseconds, `round((t − min(t0, 0))·1e9)`. For t0 ≥ 0 (the
//! paper example: t0 = 0) the log time is the simulated time itself; a negative t0 is shifted to
//! log time 0, since MCAP times are unsigned. Every message also holds `t` exactly.

use ptbc_numerics::link_events::{LinkEvent, LinkEventCursor};
use ptbc_numerics::{ClockEntry, MetricsRow, Scenario, StepKind, TelemetryLayout};

/// Schema encoding of every channel.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// Message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "json";
/// Topic of the metrics, one message per grid point.
pub const METRICS_TOPIC: &str = "/metrics";
/// Topic of the clock (t, c, g), one message per grid point.
pub const CLOCK_TOPIC: &str = "/clock";
/// Topic of the link events: every sample sent, lost and delivered, every edge switched on or
/// off (none for a scenario without networked links).
pub const LINKS_TOPIC: &str = "/links";

/// Topic of agent `i` (1-based, as in the scenario file), one message per recorded point.
pub fn agent_topic(i: usize) -> String {
    format!("/agents/{i}")
}

const METRICS_SCHEMA: &str = r#"{"title":"ptbc.Metrics","description":"Metrics of one grid point, the columns of metrics.csv (k: the grid index)","type":"object","properties":{"t":{"type":"number"},"k":{"type":"integer"},"E_yhat":{"type":"number"},"E_y":{"type":"number"},"observer_error":{"type":"number"},"disturbance_error":{"type":"number"},"control_max":{"type":"number"}},"required":["t","k","E_yhat","E_y","observer_error","disturbance_error","control_max"]}"#;

const CLOCK_SCHEMA: &str = r#"{"title":"ptbc.Clock","description":"The lock-step clock at one grid point: step kind, step h, c(t) and g(t) = g0*c(t)","type":"object","properties":{"t":{"type":"number"},"k":{"type":"integer"},"kind":{"type":"string","enum":["step","jump","final"]},"h":{"type":"number"},"c":{"type":"number"},"g":{"type":"number"}},"required":["t","k","kind","h","c","g"]}"#;

const AGENT_SCHEMA: &str = r#"{"title":"ptbc.Agent","description":"One agent at a recorded point, the columns of trajectory.csv: output y, its estimate yhat, state x, estimate xhat, control u, disturbance w = K*d and its estimate what","type":"object","properties":{"t":{"type":"number"},"agent":{"type":"integer"},"group":{"type":"integer","enum":[1,2]},"y":{"type":"array","items":{"type":"number"}},"yhat":{"type":"array","items":{"type":"number"}},"x":{"type":"array","items":{"type":"number"}},"xhat":{"type":"array","items":{"type":"number"}},"u":{"type":"array","items":{"type":"number"}},"w":{"type":"array","items":{"type":"number"}},"what":{"type":"array","items":{"type":"number"}}},"required":["t","agent","group","y","yhat","x","xhat","u","w","what"]}"#;

const LINK_SCHEMA: &str = r#"{"title":"ptbc.LinkEvent","description":"An event on the directed link from agent `from` to agent `to` (1-based): a sample k sent, lost or delivered (value: its age on arrival, s), or the edge switched on or off","type":"object","properties":{"t":{"type":"number"},"from":{"type":"integer"},"to":{"type":"integer"},"event":{"type":"string","enum":["sent","lost","delivered","on","off"]},"k":{"type":"integer"},"value":{"type":"number"}},"required":["t","from","to","event"]}"#;

/// One channel: topic and schema.
#[derive(Debug, Clone)]
pub struct Channel {
    /// Its topic.
    pub topic: String,
    /// The schema's name (`ptbc.Metrics`, ...).
    pub schema_name: &'static str,
    /// The JSON Schema.
    pub schema: &'static str,
}

/// Index of a channel in [`Channels::list`].
pub type ChannelIndex = usize;

/// The channels of one run: metrics, clock, links, then one per agent.
#[derive(Debug, Clone)]
pub struct Channels {
    list: Vec<Channel>,
    layout: TelemetryLayout,
    /// Group (1 or 2) of each agent.
    groups: Vec<u8>,
    /// Subtracted from t before it becomes a log time.
    offset: f64,
    line: String,
    /// The link model's events as the grid goes (`None` without networked links).
    links: Option<LinkEventCursor>,
    events: Vec<LinkEvent>,
}

const METRICS: ChannelIndex = 0;
const CLOCK: ChannelIndex = 1;
/// Index of the links channel.
pub const LINKS: ChannelIndex = 2;
const FIRST_AGENT: ChannelIndex = 3;

impl Channels {
    /// The channels of `scenario`'s run.
    pub fn of(scenario: &Scenario) -> Self {
        let mut list = vec![
            Channel {
                topic: METRICS_TOPIC.into(),
                schema_name: "ptbc.Metrics",
                schema: METRICS_SCHEMA,
            },
            Channel {
                topic: CLOCK_TOPIC.into(),
                schema_name: "ptbc.Clock",
                schema: CLOCK_SCHEMA,
            },
            Channel {
                topic: LINKS_TOPIC.into(),
                schema_name: "ptbc.LinkEvent",
                schema: LINK_SCHEMA,
            },
        ];
        list.extend((1..=scenario.n_agents()).map(|i| Channel {
            topic: agent_topic(i),
            schema_name: "ptbc.Agent",
            schema: AGENT_SCHEMA,
        }));
        Self {
            list,
            layout: TelemetryLayout::of(scenario),
            groups: scenario
                .graph
                .signs()
                .iter()
                .map(|&s| if s > 0 { 1 } else { 2 })
                .collect(),
            offset: log_time_offset(scenario.protocol.t0),
            line: String::with_capacity(1024),
            links: scenario
                .has_links()
                .then(|| LinkEventCursor::new(scenario.links.clone())),
            events: Vec::new(),
        }
    }

    /// Every channel, in index order.
    pub fn list(&self) -> &[Channel] {
        &self.list
    }

    /// Seconds subtracted from t to make the log time (`min(t0, 0)`).
    pub fn offset(&self) -> f64 {
        self.offset
    }

    /// The log time of simulated time `t`, in nanoseconds.
    pub fn log_time(&self, t: f64) -> u64 {
        let ns = ((t - self.offset) * 1e9).round();
        if ns.is_finite() && ns > 0.0 {
            ns as u64
        } else {
            0
        }
    }

    /// The messages of one grid point, in channel order: metrics, clock, the link events since
    /// the previous point, and each agent's when the point is `recorded`; `emit(channel, log
    /// time, JSON)`.
    pub fn encode_point(
        &mut self,
        entry: &ClockEntry,
        row: &MetricsRow,
        telemetry: Option<&[f64]>,
        mut emit: impl FnMut(ChannelIndex, u64, &[u8]),
    ) {
        let log_time = self.log_time(entry.t);
        self.metrics_json(entry.index, row);
        emit(METRICS, log_time, self.line.as_bytes());
        self.clock_json(entry);
        emit(CLOCK, log_time, self.line.as_bytes());
        if let Some(links) = &mut self.links {
            let mut events = std::mem::take(&mut self.events);
            events.clear();
            links.advance_to(entry.t, &mut events);
            for e in &events {
                self.encode_link_event(e, &mut emit);
            }
            self.events = events;
        }
        if let Some(telemetry) = telemetry {
            let len = self.layout.len();
            for i in 0..self.groups.len() {
                if let Some(rec) = telemetry.get(i * len..(i + 1) * len) {
                    self.agent_json(entry.t, i, rec);
                    emit(FIRST_AGENT + i, log_time, self.line.as_bytes());
                }
            }
        }
    }

    /// The message of a link event on [`LINKS`]: `emit(channel, log time, JSON)` with 1-based
    /// agents, the event's word, the sample index `k` and, for `delivered`, its age as `value`.
    pub fn encode_link_event(
        &mut self,
        e: &LinkEvent,
        mut emit: impl FnMut(ChannelIndex, u64, &[u8]),
    ) {
        let l = &mut self.line;
        l.clear();
        l.push_str("{\"t\":");
        push_number(l, e.t);
        l.push_str(&format!(
            ",\"from\":{},\"to\":{},\"event\":\"{}\"",
            e.sender + 1,
            e.receiver + 1,
            e.kind.as_str()
        ));
        l.push_str(",\"k\":");
        match e.sample {
            Some(k) => l.push_str(&k.to_string()),
            None => l.push_str("null"),
        }
        push_key(l, "value");
        push_number(l, e.age.unwrap_or(f64::NAN));
        l.push('}');
        emit(LINKS, self.log_time(e.t), self.line.as_bytes());
    }

    fn metrics_json(&mut self, k: u64, row: &MetricsRow) {
        let l = &mut self.line;
        l.clear();
        l.push_str("{\"t\":");
        push_number(l, row.t);
        l.push_str(",\"k\":");
        l.push_str(&k.to_string());
        for (name, v) in [
            ("E_yhat", row.e_yhat),
            ("E_y", row.e_y),
            ("observer_error", row.observer_error),
            ("disturbance_error", row.disturbance_error),
            ("control_max", row.control_max),
        ] {
            push_key(l, name);
            push_number(l, v);
        }
        l.push('}');
    }

    fn clock_json(&mut self, e: &ClockEntry) {
        let l = &mut self.line;
        l.clear();
        l.push_str("{\"t\":");
        push_number(l, e.t);
        l.push_str(",\"k\":");
        l.push_str(&e.index.to_string());
        l.push_str(match e.kind {
            StepKind::Step => ",\"kind\":\"step\"",
            StepKind::Jump => ",\"kind\":\"jump\"",
            StepKind::Final => ",\"kind\":\"final\"",
        });
        for (name, v) in [("h", e.h), ("c", e.c[0]), ("g", e.g[0])] {
            push_key(l, name);
            push_number(l, v);
        }
        l.push('}');
    }

    fn agent_json(&mut self, t: f64, i: usize, rec: &[f64]) {
        let layout = self.layout;
        let l = &mut self.line;
        l.clear();
        l.push_str("{\"t\":");
        push_number(l, t);
        l.push_str(&format!(
            ",\"agent\":{},\"group\":{}",
            i + 1,
            self.groups[i]
        ));
        for (name, values) in [
            ("y", layout.y(rec)),
            ("yhat", layout.yhat(rec)),
            ("x", layout.x(rec)),
            ("xhat", layout.xhat(rec)),
            ("u", layout.u(rec)),
            ("w", layout.w(rec)),
            ("what", layout.what(rec)),
        ] {
            push_key(l, name);
            l.push('[');
            for (j, &v) in values.iter().enumerate() {
                if j > 0 {
                    l.push(',');
                }
                push_number(l, v);
            }
            l.push(']');
        }
        l.push('}');
    }
}

/// `min(t0, 0)`: log times start at 0 for a negative t0 and equal t otherwise.
pub fn log_time_offset(t0: f64) -> f64 {
    t0.min(0.0)
}

fn push_key(l: &mut String, name: &str) {
    l.push_str(",\"");
    l.push_str(name);
    l.push_str("\":");
}

/// A JSON number: Ryū's shortest round-trip text; `null` for NaN and infinities.
fn push_number(l: &mut String, v: f64) {
    if v.is_finite() {
        l.push_str(ryu::Buffer::new().format_finite(v));
    } else {
        l.push_str("null");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_read_back_exactly_and_non_finite_is_null() {
        for v in [
            0.0,
            -0.0,
            1.0 / 3.0,
            1e-300,
            1.976019e-11,
            12345678901234567.0,
        ] {
            let mut l = String::new();
            push_number(&mut l, v);
            let back: f64 = serde_json::from_str(&l).unwrap();
            assert_eq!(back.to_bits(), v.to_bits(), "{l}");
        }
        let mut l = String::new();
        push_number(&mut l, f64::NAN);
        assert_eq!(l, "null");
    }

    #[test]
    fn schemas_are_json() {
        for s in [METRICS_SCHEMA, CLOCK_SCHEMA, AGENT_SCHEMA, LINK_SCHEMA] {
            let v: serde_json::Value = serde_json::from_str(s).unwrap();
            assert_eq!(v["type"], "object");
        }
    }

    /// Foxglove's (and Lichtblick's) JSON Schema reader takes one type name per field: with
    /// `["number","null"]` it refused every channel ("Unsupported type"), so nothing could be
    /// plotted. A NaN's `null` needs no schema type of its own: the viewers show a gap.
    #[test]
    fn every_field_has_one_type_name_as_foxglove_reads_it() {
        fn check(path: &str, v: &serde_json::Value) {
            let t = &v["type"];
            assert!(t.is_string(), "{path}: type {t}");
            if let Some(p) = v["properties"].as_object() {
                p.iter().for_each(|(k, f)| check(&format!("{path}.{k}"), f));
            }
            if v["items"].is_object() {
                check(&format!("{path}[]"), &v["items"]);
            }
        }
        for s in [METRICS_SCHEMA, CLOCK_SCHEMA, AGENT_SCHEMA, LINK_SCHEMA] {
            let v: serde_json::Value = serde_json::from_str(s).unwrap();
            check(v["title"].as_str().unwrap(), &v);
        }
    }

    const ROW: MetricsRow = MetricsRow {
        t: 0.0,
        e_yhat: 0.0,
        e_y: 0.0,
        observer_error: 0.0,
        disturbance_error: 0.0,
        control_max: 0.0,
    };

    #[test]
    fn the_link_events_of_a_lossy_run_are_on_the_links_channel() {
        let text = format!(
            "{}\n[links]\nsample_period = 0.5\nloss = 0.3\n",
            ptbc_numerics::scenario::PAPER_EXAMPLE
        );
        let scenario = Scenario::from_toml_str(&text, "lossy").unwrap();
        let clock = ptbc_numerics::Clock::new(&scenario).unwrap();
        let mut c = Channels::of(&scenario);
        let mut links = Vec::new();
        let mut last_point_time = 0;
        for point in clock.cursor() {
            c.encode_point(&point.entry, &ROW, None, |ch, time, data| {
                if ch == LINKS {
                    // At the point's own time: the clock lands on every link instant.
                    assert_eq!(time, last_point_time);
                    let v: serde_json::Value = serde_json::from_slice(data).unwrap();
                    links.push(v);
                } else {
                    last_point_time = time;
                }
            });
        }
        let report = ptbc_numerics::link_report::LinkReport::new(&scenario, scenario.solver.t_end);
        let count = |from: usize, to: usize, event: &str| {
            links
                .iter()
                .filter(|v| v["from"] == from && v["to"] == to && v["event"] == event)
                .count() as u64
        };
        assert!(!report.links.is_empty());
        for r in &report.links {
            let (f, t) = (r.sender, r.receiver);
            assert_eq!(count(f, t, "sent"), r.counts.sent, "{f}→{t}");
            assert_eq!(count(f, t, "lost"), r.counts.dropped, "{f}→{t}");
            assert_eq!(count(f, t, "delivered"), r.counts.delivered, "{f}→{t}");
        }
        assert!(report.links.iter().any(|r| r.counts.dropped > 0));
        let lost = links.iter().find(|v| v["event"] == "lost").unwrap();
        assert!(lost["k"].is_u64() && lost["value"].is_null());
        assert_eq!(c.list()[LINKS].topic, LINKS_TOPIC);
    }

    #[test]
    fn a_run_without_links_has_no_link_events() {
        let scenario =
            Scenario::from_toml_str(ptbc_numerics::scenario::PAPER_EXAMPLE, "paper").unwrap();
        let clock = ptbc_numerics::Clock::new(&scenario).unwrap();
        let mut c = Channels::of(&scenario);
        for point in clock.cursor().take(100) {
            c.encode_point(&point.entry, &ROW, None, |ch, _, _| assert_ne!(ch, LINKS));
        }
    }

    #[test]
    fn log_time_is_simulated_time_from_zero_or_a_negative_t0() {
        assert_eq!(log_time_offset(0.0), 0.0);
        assert_eq!(log_time_offset(2.5), 0.0);
        assert_eq!(log_time_offset(-1.5), -1.5);
    }
}
