//! MCAP recordings (issue 18): `--mcap` writes DIR/run.mcap in every mode, read back with the
//! Python `mcap` package by `examples/python/read_mcap.py` (channels and schemas as the README
//! documents, /metrics = metrics.csv and /agents/* = trajectory.csv value for value, the
//! attachments equal the files); the result files are the same with and without it; a run
//! killed mid-way leaves a file readable up to its last whole chunk.

use ptbc_tests::net::Net;
use ptbc_tests::*;
use rustix::process::Signal;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

const TIMEOUT: Duration = Duration::from_secs(240);

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/python/read_mcap.py")
}

fn paper() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../scenarios/paper-example-1.toml")
        .to_string_lossy()
        .into_owned()
}

/// read_mcap.py DIR ARGS, which must succeed; its JSON report.
fn read_mcap(dir: &Path, args: &[&str]) -> serde_json::Value {
    let out = run_with_deadline(
        Command::new(python::interpreter())
            .arg(script())
            .arg(dir)
            .args(args)
            .stdin(Stdio::null()),
        TIMEOUT,
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "read_mcap.py {}: {stderr}",
        dir.display()
    );
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("read_mcap.py output: {e}"))
}

fn ptbc_in(mode: &str, out: &Path, extra: &[&str]) {
    let (s, o) = (paper(), out.to_string_lossy().into_owned());
    let mut args = vec![mode, &s, "--out", &o, "--quiet", "--no-plots"];
    args.extend_from_slice(extra);
    ptbc_ok(&args, TIMEOUT);
}

#[test]
fn run_mcap_of_the_paper_example_in_every_mode_equals_the_csv_files() {
    let dir = tempdir("mcap-modes");
    let (sim, run, plain) = (dir.join("simulate"), dir.join("run"), dir.join("plain"));
    ptbc_in("simulate", &sim, &["--mcap"]);
    ptbc_in("run", &run, &["--mcap"]);
    ptbc_in("simulate", &plain, &[]);
    assert!(!plain.join("run.mcap").exists(), "run.mcap without --mcap");

    let r = read_mcap(&run, &["--same-as", &sim.to_string_lossy()]);
    let s = read_mcap(&sim, &[]);
    for report in [&r, &s] {
        let channels: Vec<&str> = report["channels"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c.as_str().unwrap())
            .collect();
        let mut want = vec!["/clock", "/links", "/metrics"];
        let agents: Vec<String> = (1..=10).map(|i| format!("/agents/{i}")).collect();
        want.extend(agents.iter().map(String::as_str));
        want.sort();
        assert_eq!(channels, want, "{report}");
        assert_eq!(
            report["metrics_messages"], report["metrics_rows"],
            "{report}"
        );
        assert_eq!(
            report["metrics_rows"].as_u64(),
            Some(metrics(&run).len() as u64)
        );
        // One message per agent per recorded point.
        assert_eq!(
            report["agent_messages"].as_u64(),
            Some(trajectory(&run).1.len() as u64),
            "{report}"
        );
    }
    // The result files do not depend on the recording, in either mode.
    for f in ["metrics.csv", "trajectory.csv"] {
        assert_same_file(&plain, &sim, f);
        assert_same_file(&plain, &run, f);
    }
}

#[test]
fn the_links_channel_holds_every_link_event_of_a_networked_run_in_both_modes() {
    let dir = tempdir("mcap-links");
    let paper = std::fs::read_to_string(paper()).unwrap();
    let text = format!(
        "{paper}\n[links]\nsample_period = 1e-2\nloss = 0.25\n\
         [[links.edges]]\nbetween = [1, 5]\ndelay = 3e-2\n\
         [[links.edges]]\nbetween = [2, 3]\nactive = [[0.0, 1.0], [1.5, inf]]\n"
    )
    .replace("t_end = 10.0", "t_end = 5.0");
    let scenario = dir.join("lossy.toml");
    std::fs::write(&scenario, text).unwrap();
    let (sim, run) = (dir.join("simulate"), dir.join("run"));
    for (mode, out) in [("simulate", &sim), ("run", &run)] {
        let (s, o) = (scenario.to_string_lossy(), out.to_string_lossy());
        ptbc_ok(
            &[mode, &s, "--out", &o, "--quiet", "--no-plots", "--mcap"],
            TIMEOUT,
        );
    }
    // read_mcap.py checks the sent / lost / delivered events of every directed link against
    // links.csv, and --same-as the /links payloads of the run against those of the simulate.
    let r = read_mcap(&run, &["--same-as", &sim.to_string_lossy()]);
    let s = read_mcap(&sim, &[]);
    assert_eq!(r["link_messages"], s["link_messages"], "{r}");
    // 28 directed links sampled every 10 ms for 5 s: 501 samples sent per link, each also lost
    // or delivered (a quarter lost); the edge 2–3 switches off at 1.0 and on at 1.5.
    let links = s["link_messages"].as_u64().unwrap();
    assert!(links > 28 * 2 * 500, "{s}");
    // And the paper example without [links] has none (checked by read_mcap.py: no links.csv).
    assert_same_file(&sim, &run, "metrics.csv");
}

#[test]
fn compare_records_both_protocols() {
    let dir = tempdir("mcap-compare");
    let out = dir.join("out");
    ptbc_in("compare", &out, &["--mcap"]);
    for kind in ["prescribed", "asymptotic"] {
        let r = read_mcap(&out.join(kind), &[]);
        assert_eq!(r["metrics_messages"], r["metrics_rows"], "{kind}: {r}");
    }
}

#[test]
fn a_run_killed_mid_way_leaves_a_recording_readable_up_to_its_last_whole_chunk() {
    let dir = tempdir("mcap-killed");
    // The paper example released at 2 simulated seconds per wall second: ~5 s, killed after 1000 rows.
    let scenario = paper();
    let out = dir.join("out");
    let mut net = Net::going(&scenario, &out, &["--mcap", "--pace", "2"], 10, 1000).owning(dir);
    std::thread::sleep(Duration::from_millis(300));
    net.coordinator().signal(Signal::KILL);
    let end = net.finish();
    end.assert_code(Some(1), "ptbc run must fail");
    let r = read_mcap(&net.out, &["--killed"]);
    assert_eq!(r["summary_section"], false, "{r}");
    let got = r["metrics_messages"].as_u64().unwrap();
    let rows = metrics(&net.out).len() as u64;
    assert!(
        got >= 500 && got <= rows,
        "{got} /metrics messages, {rows} rows: {r}"
    );
    net.assert_nothing_left();
}

/// A port nobody listens on now.
fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind 127.0.0.1:0");
    l.local_addr().expect("local address").port()
}

#[test]
fn a_foxglove_viewer_of_a_paced_run_gets_the_metrics_while_it_goes_and_the_last_row() {
    let dir = tempdir("foxglove-live");
    let addr = format!("127.0.0.1:{}", free_port());
    let out = dir.join("out");
    // About 5 s: 10 simulated seconds at 2 per wall second.
    let extra = ["--pace", "2", "--no-plots", "--foxglove", &addr];
    let mut net = Net::start(&paper(), &out, &extra).owning(dir);
    net.discover(10);
    let client = run_with_deadline(
        Command::new(python::interpreter())
            .arg(
                Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/python/foxglove_client.py"),
            )
            .args(["--addr", &addr, "--summary", "--timeout", "60"])
            .stdin(Stdio::null()),
        TIMEOUT,
    );
    let stderr = String::from_utf8_lossy(&client.stderr);
    assert!(client.status.success(), "foxglove_client.py: {stderr}");
    let r: serde_json::Value = serde_json::from_slice(&client.stdout).expect("client JSON");
    let end = net.finish();
    end.assert_code(Some(0), "the paced run with --foxglove must complete");
    let rows = metrics(&net.out);
    let got = r["messages"].as_u64().unwrap_or(0);
    // It connects while the coordinator starts, so it misses at most the first few points.
    assert!(
        got > rows.len() as u64 / 2,
        "{got} of {} samples: {r}",
        rows.len()
    );
    let (first, last) = (
        r["first_unix_s"].as_f64().unwrap(),
        r["last_unix_s"].as_f64().unwrap(),
    );
    assert!(
        last - first > 2.0,
        "samples did not come while the run went: {r}"
    );
    let sample: serde_json::Value =
        serde_json::from_str(r["last"].as_str().expect("a last sample")).expect("sample JSON");
    let want = rows.last().expect("metrics rows");
    let names = [
        "t",
        "E_yhat",
        "E_y",
        "observer_error",
        "disturbance_error",
        "control_max",
    ];
    for (name, v) in names.iter().zip(want) {
        let got = sample[name].as_f64().expect("a number");
        assert_eq!(
            got.to_bits(),
            v.to_bits(),
            "{name}: {got} vs metrics.csv {v}"
        );
    }
    assert_eq!(sample["k"].as_u64(), Some(rows.len() as u64 - 1));
    // summary.json says what the live view delivered: one viewer, every /metrics message it
    // got (it subscribed to that channel only), none dropped.
    let s = net.summary();
    let f = &s["foxglove"];
    assert_eq!(f["clients"].as_u64(), Some(1), "{f}");
    assert_eq!(f["sent"].as_u64(), Some(got), "{f}");
    assert_eq!(f["dropped"].as_u64(), Some(0), "{f}");
    assert_eq!(f["points_not_served"].as_u64(), Some(0), "{f}");
    net.assert_nothing_left();
}

#[test]
fn results_are_the_same_with_a_foxglove_server_and_without() {
    let dir = tempdir("foxglove-same");
    let addr = format!("127.0.0.1:{}", free_port());
    let (with, without) = (dir.join("with"), dir.join("without"));
    ptbc_in("run", &with, &["--foxglove", &addr, "--mcap"]);
    ptbc_in("run", &without, &[]);
    for f in ["metrics.csv", "trajectory.csv"] {
        assert_same_file(&without, &with, f);
    }
}

/// Connects to the live server as a viewer that subscribes to every channel and then never
/// reads: the WebSocket handshake and one masked text frame by hand.
fn stalled_viewer(addr: &str) -> std::net::TcpStream {
    use std::io::{Read, Write};
    let deadline = std::time::Instant::now() + Duration::from_secs(60);
    let mut s = loop {
        match std::net::TcpStream::connect(addr) {
            Ok(s) => break s,
            Err(e) if std::time::Instant::now() < deadline => {
                let _ = e;
                std::thread::sleep(Duration::from_millis(20));
            }
            Err(e) => panic!("connecting to {addr}: {e}"),
        }
    };
    let req = format!(
        "GET / HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\
         Sec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n"
    );
    s.write_all(req.as_bytes()).unwrap();
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        s.read_exact(&mut b).unwrap();
        head.push(b[0]);
    }
    assert!(
        head.starts_with(b"HTTP/1.1 101"),
        "{}",
        String::from_utf8_lossy(&head)
    );
    let subs: Vec<String> = (1..=13)
        .map(|c| format!(r#"{{"id":{c},"channelId":{c}}}"#))
        .collect();
    let text = format!(
        r#"{{"op":"subscribe","subscriptions":[{}]}}"#,
        subs.join(",")
    );
    // FIN + text; masked with key 0, so the payload goes as it is.
    let mut frame = vec![0x81u8, 0x80 | 126];
    frame.extend_from_slice(&(text.len() as u16).to_be_bytes());
    frame.extend_from_slice(&[0, 0, 0, 0]);
    frame.extend_from_slice(text.as_bytes());
    s.write_all(&frame).unwrap();
    s
}

#[test]
fn a_viewer_that_stops_reading_does_not_stop_the_run() {
    let dir = tempdir("foxglove-stalled");
    let addr = format!("127.0.0.1:{}", free_port());
    let out = dir.join("out");
    let extra = ["--no-plots", "--foxglove", &addr];
    let mut net = Net::start(&paper(), &out, &extra).owning(dir);
    let _viewer = stalled_viewer(&addr);
    net.discover(10);
    let end = net.finish();
    end.assert_code(Some(0), "the run must complete with a stalled viewer");
    let s = net.summary();
    assert_eq!(s["status"], "completed", "{s}");
    assert_eq!(s["foxglove"]["clients"].as_u64(), Some(1), "{s}");
    net.assert_nothing_left();
}
