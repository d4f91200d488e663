//! Live telemetry from Python: `examples/python/live_metrics.py` (iceoryx2's Python package,
//! ctypes types matching the Rust wire layouts) attaches to a real `ptbc run`, prints E(t) while
//! the run goes, ends with the final grid point, and leaves nothing behind.
//!
//! The interpreter is the tests' Python environment (`target/py-venv`, made from
//! `tools/requirements.txt` on first use: see `ptbc_tests::python`).

use ptbc_tests::*;
use rustix::process::{Pid, Signal, kill_process};
use std::io::{BufRead, BufReader, Read};
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::mpsc;
use std::thread::JoinHandle;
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

/// live_metrics.py as a child process; its stdout lines are timestamped as they come. Killed
/// if the test fails before it ended.
struct Reader {
    child: Child,
    lines: mpsc::Receiver<(Instant, String)>,
    seen: Vec<(Instant, String)>,
    stdout: Option<JoinHandle<()>>,
    stderr: Option<JoinHandle<String>>,
}

impl Reader {
    /// Starts the reader on results directory `out_dir` and waits for its first line. It
    /// waits for DIR/run.json, so it attaches as soon as the coordinator's services exist.
    fn start(python: &Path, out_dir: &Path) -> Self {
        Self::start_with(python, out_dir, &["--agent", "3", "--every", "0.05"])
    }

    /// [`Reader::start`] with other arguments of live_metrics.py.
    fn start_with(python: &Path, out_dir: &Path, args: &[&str]) -> Self {
        let mut child = Command::new(python)
            .arg(script())
            .arg(out_dir)
            .args(args)
            .args(["--timeout", "120"])
            .env("PYTHONUNBUFFERED", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn the Python example");
        let stdout = child.stdout.take().expect("stdout");
        let mut stderr = child.stderr.take().expect("stderr");
        let (tx, rx) = mpsc::channel::<(Instant, String)>();
        let stdout = std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send((Instant::now(), line)).is_err() {
                    break;
                }
            }
        });
        let stderr = std::thread::spawn(move || {
            let mut s = String::new();
            let _ = stderr.read_to_string(&mut s);
            s
        });
        let mut reader = Reader {
            child,
            lines: rx,
            seen: Vec::new(),
            stdout: Some(stdout),
            stderr: Some(stderr),
        };
        let waiting = reader.wait_for_line("its first line", |_| true);
        assert!(waiting.starts_with("# waiting"), "{waiting:?}");
        reader
    }

    fn pid(&self) -> i32 {
        i32::try_from(self.child.id()).expect("pid fits i32")
    }

    /// Waits (60 s at most) for a line that satisfies `want`; keeps every line.
    fn wait_for_line(&mut self, what: &str, want: impl Fn(&str) -> bool) -> String {
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let Ok(line) = self.lines.recv_timeout(left) else {
                panic!("the Python example printed no {what} within 60 s");
            };
            self.seen.push(line.clone());
            if want(&line.1) {
                return line.1;
            }
        }
    }

    /// Waits (60 s at most) for the reader to exit; returns its status, stdout lines and stderr.
    fn finish(mut self) -> (ExitStatus, Vec<(Instant, String)>, String) {
        let deadline = Instant::now() + Duration::from_secs(60);
        let status = loop {
            if let Some(s) = self.child.try_wait().expect("try_wait") {
                break s;
            }
            assert!(
                Instant::now() < deadline,
                "the Python example did not exit within 60 s after the run ended"
            );
            std::thread::sleep(Duration::from_millis(20));
        };
        if let Some(t) = self.stdout.take() {
            t.join().expect("stdout reader");
        }
        let mut lines = std::mem::take(&mut self.seen);
        lines.extend(self.lines.try_iter());
        let stderr = self.stderr.take().map(|t| t.join().expect("stderr reader"));
        (status, lines, stderr.unwrap_or_default())
    }
}

impl Drop for Reader {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// `ptbc run --out OUT --quiet --wait block` in a thread. `--wait block` makes the network
/// slower (a few seconds), so the stream lasts a while.
fn start_run(out_dir: &Path) -> JoinHandle<Output> {
    let out_s = out_dir.to_string_lossy().into_owned();
    std::thread::spawn(move || {
        ptbc(
            &["run", "--out", &out_s, "--quiet", "--wait", "block"],
            TIMEOUT,
        )
    })
}

fn finish_run(run: JoinHandle<Output>) -> String {
    let out = run.join().expect("ptbc run thread");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "ptbc run failed: {stderr}");
    stderr
}

fn signal(pid: i32, sig: Signal) {
    let target = Pid::from_raw(pid).unwrap_or_else(|| panic!("pid {pid} is not a process"));
    kill_process(target, sig).unwrap_or_else(|e| panic!("kill({pid}, {sig:?}): {e}"));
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

/// The values `keys` of a line printed by live_metrics.py are `row` of metrics.csv bit for bit.
fn assert_same_bits(line: &str, keys: &[&str; 6], row: &[f64; 6], what: &str) {
    for (key, want) in keys.iter().zip(row) {
        let got = number(line, key);
        assert_eq!(
            got.to_bits(),
            want.to_bits(),
            "{what}, {key}: Python got {got:?}, metrics.csv has {want:?}\n{line}"
        );
    }
}

#[test]
fn python_example_follows_a_live_run() {
    let python = python();
    let dir = tempdir("python-live");
    let out_dir = dir.join("run");

    // The reader starts first. The run's start-up does not wait for it (metrics is lossy): it
    // may still miss the first samples, and copes with a first sequence number above 0.
    let reader = Reader::start(&python, &out_dir);
    finish_run(start_run(&out_dir));
    let run_ended = Instant::now();
    let (status, lines, stderr) = reader.finish();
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
    assert_same_bits(last, &keys, final_row, "the last sample");
    let end = text.last().copied().unwrap_or_default();
    assert!(end.contains("final grid point reached"), "{end}");
    eprintln!("{}\n{last}\n{end}", lines[1].1);

    // Neither the run nor the reader left a node, a segment or a file behind.
    assert_nothing_left(&s);
    let _ = std::fs::remove_dir_all(&dir);
}

/// `ptbc run --wait-for-readers 1`: the reader, started before the run, receives every metrics
/// sample, and each is its row of metrics.csv bit for bit.
#[test]
fn a_reader_waited_for_receives_every_sample() {
    let python = python();
    let dir = tempdir("python-every");
    let out_dir = dir.join("run");
    let reader = Reader::start_with(
        &python,
        &out_dir,
        &["--agent", "0", "--every", "0", "--exact"],
    );
    let out_s = out_dir.to_string_lossy().into_owned();
    let run = std::thread::spawn(move || {
        ptbc(
            &["run", "--out", &out_s, "--quiet", "--wait-for-readers", "1"],
            TIMEOUT,
        )
    });
    finish_run(run);
    let (status, lines, stderr) = reader.finish();
    let text: Vec<&str> = lines.iter().map(|(_, l)| l.as_str()).collect();
    assert!(
        status.success(),
        "live_metrics.py exited with {status}\nstderr:\n{stderr}"
    );
    let rows = metrics(&out_dir);
    let samples: Vec<&str> = text
        .iter()
        .copied()
        .filter(|l| l.starts_with("seq="))
        .collect();
    assert_eq!(
        samples.len(),
        rows.len(),
        "samples received vs rows of metrics.csv; last lines: {:?}",
        &text[text.len().saturating_sub(3)..]
    );
    let keys = ["t", "E_yhat", "E_y", "obs_err", "dist_err", "u_max"];
    for (k, (line, row)) in samples.iter().zip(&rows).enumerate() {
        assert_eq!(number(line, "seq") as usize, k, "{line}");
        assert_eq!(number(line, "step") as usize, k, "{line}");
        assert_same_bits(line, &keys, row, &format!("row {k}"));
    }
    let end = text.last().copied().unwrap_or_default();
    assert!(end.contains("final grid point reached"), "{end}");
    assert!(end.contains("(first seq 0, 0 lost)"), "{end}");
    let s = summary(&out_dir);
    assert_eq!(s["status"], "completed", "{s}");
    assert_nothing_left(&s);
    let _ = std::fs::remove_dir_all(&dir);
}

/// A run in a fresh directory `name` (results in DIR/run) with a reader attached: returns once
/// the reader has received samples while the run still goes.
struct Attached {
    dir: TempDir,
    out_dir: PathBuf,
    reader: Reader,
    run: JoinHandle<Output>,
}

fn reader_attached_to_a_run(name: &str) -> Attached {
    let python = python();
    let dir = tempdir(name);
    let out_dir = dir.join("run");
    let mut reader = Reader::start(&python, &out_dir);
    let run = start_run(&out_dir);
    reader.wait_for_line("sample", |l| l.starts_with("seq="));
    assert!(
        !run.is_finished(),
        "the run ended before the reader could be stopped, so this test shows nothing"
    );
    Attached {
        dir,
        out_dir,
        reader,
        run,
    }
}

/// SIGKILL: the reader's node, ports and connections stay registered as a dead node.
fn kill9(reader: Reader) {
    signal(reader.pid(), Signal::KILL);
    let (status, _, _) = reader.finish();
    assert_eq!(status.signal(), Some(Signal::KILL.as_raw()), "{status}");
}

fn run_id(out_dir: &Path) -> String {
    summary(out_dir)["execution"]["run_id"]
        .as_str()
        .expect("run id in summary.json")
        .to_owned()
}

/// `ptbc clean ARGS --grace GRACE`, stdout.
fn clean(args: &[&str]) -> String {
    let mut all = vec!["clean", "--grace", CLEAN_GRACE];
    all.extend_from_slice(args);
    let out = ptbc(&all, Duration::from_secs(60));
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "ptbc {all:?}: {}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// Files are this old before `ptbc clean` takes them: other tests' runs that are just starting
/// (files before their first node) are younger.
const CLEAN_GRACE: &str = "3";

/// (files, folders) from `ptbc clean`'s line `run ID: VERB N files and M folders …`.
fn clean_counts(stdout: &str, run: &str, verb: &str) -> Option<(usize, usize)> {
    let head = format!("run {run}: {verb} ");
    let rest = stdout.lines().find_map(|l| l.strip_prefix(head.as_str()))?;
    let words: Vec<&str> = rest.split_whitespace().collect();
    match words.as_slice() {
        [files, "files", "and", dirs, "folders", ..] => {
            Some((files.parse().ok()?, dirs.parse().ok()?))
        }
        _ => panic!("unexpected `ptbc clean` line for run {run}: {rest:?}"),
    }
}

#[test]
fn reader_killed_mid_run_leaves_nothing_behind() {
    let Attached {
        dir,
        out_dir,
        reader,
        run,
    } = reader_attached_to_a_run("python-killed");
    kill9(reader);
    let stderr = finish_run(run);
    assert!(!stderr.contains("still attached"), "{stderr}");
    let s = summary(&out_dir);
    assert_eq!(s["status"], "completed", "{s}");
    // The run's own cleanup took the dead node's files with the rest.
    assert_nothing_left(&s);
    let id = run_id(&out_dir);
    let dry = clean(&["--dry-run"]);
    assert_eq!(clean_counts(&dry, &id, "would remove"), None, "{dry}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn reader_attached_past_the_run_is_named_and_ptbc_clean_removes_what_it_counts() {
    let Attached {
        dir,
        out_dir,
        reader,
        run,
    } = reader_attached_to_a_run("python-stopped");
    // Stopped, the reader keeps its node alive past the run's end: the run may not remove the
    // files then, and says so.
    let pid = reader.pid();
    signal(pid, Signal::STOP);
    let stderr = finish_run(run);
    let ended = Instant::now();
    let id = run_id(&out_dir);
    let left = leftovers(&id);
    let warnings: Vec<&str> = stderr
        .lines()
        .filter(|l| l.contains("still attached"))
        .collect();
    assert_eq!(warnings.len(), 1, "one warning line expected:\n{stderr}");
    let warning = warnings[0];
    for part in [
        format!("run {id}"),
        format!("node py-live-metrics-{pid} (pid {pid})"),
        format!("the run's {} files", left.len()),
        "`ptbc clean` removes them".to_owned(),
    ] {
        assert!(warning.contains(&part), "no {part:?} in {warning:?}");
    }
    assert!(
        !left.is_empty(),
        "the run removed the files of a live reader"
    );

    // Then it dies without cleaning up.
    kill9(reader);
    let grace = Duration::from_secs_f64(CLEAN_GRACE.parse().expect("grace"));
    std::thread::sleep(
        (ended + grace + Duration::from_millis(200)).saturating_duration_since(Instant::now()),
    );

    // The dry run counts what the real one removes, and that is everything of the run.
    let dry = clean(&["--dry-run"]);
    let planned = clean_counts(&dry, &id, "would remove")
        .unwrap_or_else(|| panic!("ptbc clean --dry-run does not list run {id}:\n{dry}"));
    assert_eq!(
        planned.0,
        left.len(),
        "dry run vs files left {left:?}\n{dry}"
    );
    let real = clean(&[]);
    let removed = clean_counts(&real, &id, "removed")
        .unwrap_or_else(|| panic!("ptbc clean does not report run {id}:\n{real}"));
    assert_eq!(
        removed, planned,
        "ptbc clean:\n{real}\nptbc clean --dry-run:\n{dry}"
    );
    assert_nothing_left(&summary(&out_dir));
    let _ = std::fs::remove_dir_all(&dir);
}
