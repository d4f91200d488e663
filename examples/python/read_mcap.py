#!/usr/bin/env python3
"""Reads DIR/run.mcap of a ptbc run (`ptbc simulate|run|compare --mcap`) with the `mcap` package and
checks it against the run's CSV files: the channels and schemas as README "Recordings" documents
them, one /metrics message per row of metrics.csv with every value equal exactly, one message per
agent per recorded point with the values of trajectory.csv, the /links events against links.csv
(sent, lost, delivered per directed link), the attachments and the metadata.

  read_mcap.py DIR                 a finished run: the file must be whole (summary section, chunk
                                   and message indexes, statistics; CRCs checked)
  read_mcap.py DIR --killed        a run killed mid-way: the file has no summary or footer, and
                                   the chunk open at the kill still has the writer's placeholder
                                   length; the records before it (whole chunks, CRCs checked) are
                                   read by streaming, and must be the first rows of metrics.csv
  read_mcap.py DIR --same-as DIR2  also: the /metrics, /links and /agents/* payloads equal DIR2's byte for
                                   byte (a `ptbc run` against its `ptbc simulate`)

Prints one line of JSON with what it found; exits 1 naming the first difference.
"""

import argparse
import csv
import json
import math
import struct
import sys
from pathlib import Path

from mcap.reader import NonSeekingReader, make_reader

SCHEMAS = {
    "/metrics": "ptbc.Metrics",
    "/clock": "ptbc.Clock",
    "/links": "ptbc.LinkEvent",
}
METRICS_FIELDS = ["t", "E_yhat", "E_y", "observer_error", "disturbance_error", "control_max"]
AGENT_BLOCKS = ["y", "yhat", "x", "xhat", "u", "w", "what"]


def fail(why):
    print(f"read_mcap.py: {why}", file=sys.stderr)
    sys.exit(1)


def equal(v, text):
    """A JSON value equals a CSV cell bit for bit; JSON's null stands for NaN and infinities."""
    want = float(text)  # "NaN", "inf", "-inf" too
    if v is None:
        return not math.isfinite(want)
    return struct.pack("<d", float(v)) == struct.pack("<d", want)


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], rows[1:]


def messages_whole(path):
    """Every message of a whole file, through its index (seeking reader)."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        if summary is None:
            fail(f"{path}: no summary section")
        if not summary.chunk_indexes:
            fail(f"{path}: no chunk index")
        if summary.statistics is None:
            fail(f"{path}: no statistics")
        # Foxglove's and Lichtblick's readers refuse a chunk without message indexes ("Chunks
        # without message indexes are not currently supported"): every chunk must hold messages.
        for ci in summary.chunk_indexes:
            if not ci.message_index_offsets:
                fail(f"{path}: the chunk at offset {ci.chunk_start_offset} holds no message")
        out = [(ch.topic, sc, ch, m) for sc, ch, m in reader.iter_messages(log_time_order=False)]
        attachments = {a.name: a.data for a in reader.iter_attachments()}
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        channels = {c.topic: (c, summary.schemas.get(c.schema_id)) for c in summary.channels.values()}
        if summary.statistics.message_count != len(out):
            fail(f"statistics count {summary.statistics.message_count} messages, read {len(out)}")
    return out, channels, attachments, metadata


def messages_streamed(path):
    """The messages a streaming reader gets from a file that may end anywhere."""
    out, channels, truncated = [], {}, None
    with open(path, "rb") as f:
        reader = NonSeekingReader(f, validate_crcs=True)
        try:
            for sc, ch, m in reader.iter_messages(log_time_order=False):
                out.append((ch.topic, sc, ch, m))
                channels[ch.topic] = (ch, sc)
        except Exception as e:  # the end of a killed file: the open chunk, or a record cut short
            truncated = f"{type(e).__name__}: {e}"
    return out, channels, truncated


def check_channels(channels, agents):
    want = set(SCHEMAS) | {f"/agents/{i}" for i in range(1, agents + 1)}
    if set(channels) - want:
        fail(f"unexpected channels {sorted(set(channels) - want)}")
    for topic, (ch, sc) in channels.items():
        name = SCHEMAS.get(topic, "ptbc.Agent")
        if ch.message_encoding != "json" or sc is None or sc.encoding != "jsonschema" or sc.name != name:
            fail(f"{topic}: encoding {ch.message_encoding}, schema {sc and (sc.name, sc.encoding)}")
        schema = json.loads(sc.data)
        if schema.get("title") != name or schema.get("type") != "object":
            fail(f"{topic}: schema {schema.get('title')}")
    return want


def check_metrics(msgs, rows, whole):
    metrics = [m for m in msgs if m[0] == "/metrics"]
    if whole and len(metrics) != len(rows):
        fail(f"/metrics: {len(metrics)} messages, metrics.csv {len(rows)} rows")
    if not whole and not 0 < len(metrics) <= len(rows):
        fail(f"/metrics: {len(metrics)} messages of a killed run, metrics.csv {len(rows)} rows")
    for k, ((_, _, _, m), row) in enumerate(zip(metrics, rows)):
        doc = json.loads(m.data)
        if doc["k"] != k:
            fail(f"/metrics message {k} has k = {doc['k']}")
        for name, text in zip(METRICS_FIELDS, row):
            if not equal(doc[name], text):
                fail(f"/metrics message {k}: {name} = {doc[name]!r}, metrics.csv {text}")
        # Log time = simulated time (the paper example's t0 = 0, so no offset).
        if m.log_time != round(doc["t"] * 1e9):
            fail(f"/metrics message {k}: log time {m.log_time} for t = {doc['t']}")
    return len(metrics)


def check_agents(msgs, header, rows, agents, whole):
    per_agent = {i: [] for i in range(1, agents + 1)}
    for topic, _, _, m in msgs:
        if topic.startswith("/agents/"):
            per_agent[int(topic.rsplit("/", 1)[1])].append(json.loads(m.data))
    cols = header[3:]
    for i, docs in per_agent.items():
        mine = [r for r in rows if r[1] == str(i)]
        if (whole and len(docs) != len(mine)) or len(docs) > len(mine):
            fail(f"/agents/{i}: {len(docs)} messages, trajectory.csv {len(mine)} rows")
        for doc, row in zip(docs, mine):
            values = [v for b in AGENT_BLOCKS for v in doc[b]]
            if len(values) != len(cols) or doc["group"] != int(row[2]):
                fail(f"/agents/{i} at t = {doc['t']}: {len(values)} values, group {doc['group']}")
            for name, v, text in zip(cols, values, row[3:]):
                if not equal(v, text):
                    fail(f"/agents/{i} at t = {row[0]}: {name} = {v!r}, trajectory.csv {text}")
            if not equal(doc["t"], row[0]):
                fail(f"/agents/{i}: t = {doc['t']}, trajectory.csv {row[0]}")
    return sum(len(d) for d in per_agent.values())


def check_links(msgs, links_csv):
    """/links against links.csv (the run's counts per directed link); the number of events."""
    events = [json.loads(m.data) for t, _, _, m in msgs if t == "/links"]
    if not links_csv.exists():
        if events:
            fail(f"/links: {len(events)} events, but the run has no links.csv")
        return 0
    header, rows = read_csv(links_csv)
    col = {name: i for i, name in enumerate(header)}
    count = {}
    for e in events:
        key = (e["from"], e["to"], e["event"])
        count[key] = count.get(key, 0) + 1
    for row in rows:
        link = (int(row[col["sender"]]), int(row[col["receiver"]]))
        for event, column in [("sent", "sent"), ("lost", "dropped"), ("delivered", "delivered")]:
            got, want = count.get((*link, event), 0), int(row[col[column]])
            if got != want:
                fail(f"/links {link[0]}->{link[1]}: {got} '{event}' events, links.csv {column} = {want}")
    return len(events)


def payloads(msgs):
    return [(t, bytes(m.data)) for t, _, _, m in msgs if t in ("/metrics", "/links") or t.startswith("/agents/")]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", type=Path)
    ap.add_argument("--killed", action="store_true")
    ap.add_argument("--same-as", type=Path)
    a = ap.parse_args()
    path = a.dir / "run.mcap"
    m_header, m_rows = read_csv(a.dir / "metrics.csv")
    t_header, t_rows = read_csv(a.dir / "trajectory.csv")
    agents = len({r[1] for r in t_rows}) or 1
    report = {"file": str(path), "bytes": path.stat().st_size}
    if a.killed:
        msgs, channels, truncated = messages_streamed(path)
        report["truncated"] = truncated
        with open(path, "rb") as f:
            try:
                whole = make_reader(f).get_summary() is not None
            except Exception:
                whole = False
        report["summary_section"] = whole
    else:
        msgs, channels, attachments, metadata = messages_whole(path)
        run = metadata.get("ptbc.run")
        if run is None or run.get("log_time_offset_s") not in ("0", "-0"):
            fail(f"metadata ptbc.run: {run}")
        agents = int(run["agents"])
        for name in ["scenario.toml", "initial_conditions.json", "summary.json"]:
            if attachments.get(name) != (a.dir / name).read_bytes():
                fail(f"attachment {name} differs from {a.dir / name}")
        report["attachments"] = sorted(attachments)
        want = check_channels(channels, agents)
        if set(channels) != want:
            fail(f"channels {sorted(channels)}, documented {sorted(want)}")
    check_channels(channels, agents)
    report["channels"] = sorted(channels)
    report["messages"] = len(msgs)
    report["metrics_messages"] = check_metrics(msgs, m_rows, not a.killed)
    report["metrics_rows"] = len(m_rows)
    report["agent_messages"] = check_agents(msgs, t_header, t_rows, agents, not a.killed)
    if not a.killed:
        report["link_messages"] = check_links(msgs, a.dir / "links.csv")
    if a.same_as is not None:
        other, *_ = messages_whole(a.same_as / "run.mcap")
        if payloads(msgs) != payloads(other):
            fail(f"/metrics, /links or /agents payloads differ from {a.same_as / 'run.mcap'}")
        report["same_payloads_as"] = str(a.same_as)
    print(json.dumps(report))


if __name__ == "__main__":
    main()
