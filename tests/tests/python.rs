//! Live telemetry from Python: `examples/python/live_metrics.py` (iceoryx2's Python package,
//! ctypes types matching the Rust wire layouts) attaches to a real `ptbc run`, prints E(t) while
//! the run goes, ends with the final grid point, and leaves nothing behind.
//!
//! The interpreter is the tests' Python environment (`target/py-venv`, made from
//! `tools/requirements.txt` on first use: see `ptbc_tests::python`).

use ptbc_tests::*;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

const IOX2_VERSION: &str = "0.10.0";
const TIMEOUT: Duration = Duration::from_secs(240);

fn script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/python/live_metrics.py")
}

/// The environment's interpreter, after checking that its iceoryx2 is the version the Rust side
/// uses (tools/requirements.txt pins it; the two must move together).
fn python() -> PathBuf {
    let python = python::interpreter();
    let out = Command::new(&python)
        .args([
            "-c",
            "import importlib.metadata as m; print(m.version('iceoryx2'))",
        ])
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("cannot start {}: {e}", python.display()));
    let version = String::from_utf8_lossy(&out.stdout).trim().to_owned();
    assert_eq!(
        version, IOX2_VERSION,
        "tools/requirements.txt gives iceoryx2 {version:?}, the Rust side uses {IOX2_VERSION}: \
         pin iceoryx2=={IOX2_VERSION} there"
    );
    python
}

/// Kills the child if the test fails before it ended.
struct Guard(Child);

impl Drop for Guard {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// `key=value` fields of a line printed by live_metrics.py.
fn field<'a>(line: &'a str, key: &str) -> Option<&'a str> {
    line.split_whitespace()
        .find_map(|w| w.strip_prefix(key)?.strip_prefix('='))
}

fn number(line: &str, key: &str) -> f64 {
    field(line, key)
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no number {key}= in {line:?}"))
}

#[test]
fn python_example_follows_a_live_run() {
    let python = python();
    let dir = tempdir("python-live");
    let out_dir = dir.join("run");
    let out_s = out_dir.to_string_lossy().to_string();

    // The reader starts first and waits for DIR/run.json, so it attaches as soon as the
    // coordinator's services exist. The run's start-up does not wait for it (metrics is lossy):
    // it may still miss the first samples, and copes with a first sequence number above 0.
    let mut child = Command::new(python)
        .arg(script())
        .arg(&out_dir)
        .args(["--agent", "3", "--every", "0.05", "--timeout", "120"])
        .env("PYTHONUNBUFFERED", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn the Python example");
    let stdout = child.stdout.take().expect("stdout");
    let mut stderr = child.stderr.take().expect("stderr");
    let reader = Guard(child);
    let (tx, rx) = mpsc::channel::<(Instant, String)>();
    let lines_thread = std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            if tx.send((Instant::now(), line)).is_err() {
                break;
            }
        }
    });
    let err_thread = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stderr.read_to_string(&mut s);
        s
    });

    let mut lines: Vec<(Instant, String)> = Vec::new();
    let waiting = rx
        .recv_timeout(Duration::from_secs(60))
        .expect("the Python example printed nothing within 60 s");
    assert!(waiting.1.starts_with("# waiting"), "{waiting:?}");
    lines.push(waiting);

    // `--wait block` makes the network slower (a few seconds), so the stream lasts a while.
    let run = ptbc(
        &["run", "--out", &out_s, "--quiet", "--wait", "block"],
        TIMEOUT,
    );
    let run_ended = Instant::now();
    assert!(
        run.status.success(),
        "ptbc run failed: {}",
        String::from_utf8_lossy(&run.stderr)
    );

    let mut reader = reader;
    let deadline = Instant::now() + Duration::from_secs(60);
    let status = loop {
        if let Some(s) = reader.0.try_wait().expect("try_wait") {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "the Python example did not exit within 60 s after the run ended"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    lines_thread.join().expect("stdout reader");
    lines.extend(rx.try_iter());
    let stderr = err_thread.join().expect("stderr reader");
    let text: Vec<&str> = lines.iter().map(|(_, l)| l.as_str()).collect();
    assert!(
        status.success(),
        "live_metrics.py exited with {status}\nstdout:\n{}\nstderr:\n{stderr}",
        text.join("\n")
    );

    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("run.json")).expect("run.json"))
            .expect("run.json is JSON");
    let s = summary(&out_dir);
    assert_eq!(s["status"], "completed", "{s}");
    assert_eq!(info["run_id"], s["execution"]["run_id"], "{info}");
    let grid_points = info["grid_points"].as_u64().expect("grid_points") as usize;
    let rows = metrics(&out_dir);
    assert_eq!(rows.len(), grid_points, "metrics.csv rows vs run.json");

    // Samples arrived while the run was going: lines of grid points before the last one,
    // read by this test before `ptbc run` had ended.
    let live: Vec<&(Instant, String)> = lines
        .iter()
        .filter(|(at, l)| {
            l.starts_with("seq=")
                && *at < run_ended
                && (number(l, "step") as usize) + 1 < grid_points
        })
        .collect();
    assert!(
        live.len() >= 2,
        "expected several samples while the run was going, got {}:\n{}",
        live.len(),
        text.join("\n")
    );
    // Telemetry of agent 3 came along.
    assert!(
        live.iter().any(|(_, l)| l.contains("| agent 3 step=")),
        "{}",
        text.join("\n")
    );

    // The last sample is the final row of metrics.csv, bit for bit.
    let last = text
        .iter()
        .find(|l| l.starts_with("last "))
        .unwrap_or_else(|| panic!("no `last` line:\n{}", text.join("\n")));
    assert_eq!(
        number(last, "step") as usize,
        grid_points - 1,
        "the last sample is not the final grid point: {last}"
    );
    let final_row = rows.last().expect("metrics.csv has rows");
    let keys = [
        "t",
        "e_yhat",
        "e_y",
        "observer_error",
        "disturbance_error",
        "control_max",
    ];
    for (k, key) in keys.iter().enumerate() {
        let got = number(last, key);
        assert_eq!(
            got.to_bits(),
            final_row[k].to_bits(),
            "{key}: Python got {got:?}, metrics.csv has {:?}\n{last}",
            final_row[k]
        );
    }
    let end = text.last().copied().unwrap_or_default();
    assert!(end.contains("final grid point reached"), "{end}");
    eprintln!("{}\n{last}\n{end}", lines[1].1);

    // Neither the run nor the reader left a node, a segment or a file behind.
    assert_nothing_left(&s);
    let _ = std::fs::remove_dir_all(&dir);
}
