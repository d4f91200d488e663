//! Helpers for the end-to-end tests: locating the built binaries, running them with a deadline,
//! reading result files, and checking that a run left nothing behind; [`net`] holds a
//! `ptbc run` under test and its processes.

pub mod net;

pub mod python;
use ptbc_numerics::rng::SplitMix64;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// A binary of the workspace, next to the test executable's `deps/` directory.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile> directory");
    let path = dir.join(name);
    assert!(
        path.is_file(),
        "{} is missing: build the workspace binaries (`cargo test --workspace --release` builds them)",
        path.display()
    );
    path
}

/// Runs `ptbc ARGS` and waits at most `timeout`; kills it and fails the test past that.
pub fn ptbc(args: &[&str], timeout: Duration) -> Output {
    run_with_deadline(Command::new(bin("ptbc")).args(args), timeout)
}

/// [`ptbc`], and asserts that it succeeded (showing its output if not).
pub fn ptbc_ok(args: &[&str], timeout: Duration) -> Output {
    let out = ptbc(args, timeout);
    assert!(
        out.status.success(),
        "ptbc {} failed ({:?}):\nstdout: {}\nstderr: {}",
        args.join(" "),
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Spawns `cmd` with no standard input and its output piped.
pub fn spawn_piped(cmd: &mut Command) -> Child {
    cmd.stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("spawn {cmd:?}: {e}"))
}

pub fn run_with_deadline(cmd: &mut Command, timeout: Duration) -> Output {
    let mut child = spawn_piped(cmd);
    let start = Instant::now();
    loop {
        if child.try_wait().expect("try_wait").is_some() {
            return child.wait_with_output().expect("output");
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            let out = child.wait_with_output().expect("output");
            panic!(
                "command timed out after {timeout:?}: {cmd:?}\nstderr: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// A fresh, empty directory for one test under `$TMPDIR/ptbc-tests/`, removed when the test
/// passes (dropped outside a panic) and kept for diagnosis when it fails, so repeated runs do
/// not fill /tmp. Derefs to its path.
#[derive(Debug)]
pub struct TempDir(PathBuf);

impl std::ops::Deref for TempDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl TempDir {
    /// The path, no longer removed by this guard (its owner removes it).
    pub fn keep(self) -> PathBuf {
        let dir = self.0.clone();
        std::mem::forget(self);
        dir
    }
}

impl AsRef<Path> for TempDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("kept for diagnosis: {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

pub fn tempdir(name: &str) -> TempDir {
    static COUNTER: AtomicUsize = AtomicUsize::new(0);
    let dir = std::env::temp_dir().join("ptbc-tests").join(format!(
        "{name}-{}-{}",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create temp dir");
    TempDir(dir)
}

pub fn summary(dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("summary.json"))
        .unwrap_or_else(|e| panic!("{}/summary.json: {e}", dir.display()));
    serde_json::from_str(&text).expect("summary.json is JSON")
}

/// metrics.csv as rows of numbers (header checked).
pub fn metrics(dir: &Path) -> Vec<[f64; 6]> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).expect("metrics.csv");
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("t,E_yhat,E_y,observer_error,disturbance_error,control_max")
    );
    lines
        .map(|l| {
            let v: Vec<f64> = l.split(',').map(|x| x.parse().expect("number")).collect();
            [v[0], v[1], v[2], v[3], v[4], v[5]]
        })
        .collect()
}

/// trajectory.csv as (header, rows).
pub fn trajectory(dir: &Path) -> (Vec<String>, Vec<Vec<f64>>) {
    let text = std::fs::read_to_string(dir.join("trajectory.csv")).expect("trajectory.csv");
    let mut lines = text.lines();
    let header = lines
        .next()
        .expect("header")
        .split(',')
        .map(str::to_string)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(|x| x.parse().expect("number")).collect())
        .collect();
    (header, rows)
}

/// Asserts two result files are byte-identical.
pub fn assert_same_file(a: &Path, b: &Path, name: &str) {
    let x = std::fs::read(a.join(name)).unwrap_or_else(|e| panic!("{}/{name}: {e}", a.display()));
    let y = std::fs::read(b.join(name)).unwrap_or_else(|e| panic!("{}/{name}: {e}", b.display()));
    if x != y {
        let xs = String::from_utf8_lossy(&x);
        let ys = String::from_utf8_lossy(&y);
        let line = xs
            .lines()
            .zip(ys.lines())
            .position(|(p, q)| p != q)
            .unwrap_or(0);
        panic!(
            "{name} differs between {} and {} (first at line {}):\n  {}\n  {}",
            a.display(),
            b.display(),
            line + 1,
            xs.lines().nth(line).unwrap_or(""),
            ys.lines().nth(line).unwrap_or("")
        );
    }
}

/// This user's iceoryx2 root (the one `ptbc run` uses in the tests' environment).
pub fn iceoryx2_root() -> PathBuf {
    ptbc_runtime::ipc::iceoryx2_root()
        .unwrap_or_else(|e| panic!("{e}"))
        .to_owned()
}

/// Everything under /dev/shm and this user's iceoryx2 root that belongs to run `run_id`.
pub fn leftovers(run_id: &str) -> Vec<PathBuf> {
    let prefix = format!("ptbc_{run_id}_");
    let mut found = Vec::new();
    for root in [PathBuf::from("/dev/shm"), iceoryx2_root()] {
        walk(&root, &prefix, &mut found);
    }
    // The root may be inside /dev/shm (`/dev/shm/iceoryx2-<uid>/`): its files once.
    found.sort();
    found.dedup();
    found
}

fn walk(dir: &Path, prefix: &str, found: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if e.file_name().to_string_lossy().contains(prefix) {
            found.push(p.clone());
        }
        if p.is_dir() {
            walk(&p, prefix, found);
        }
    }
}

/// Is a process with this pid still there (not even a zombie)?
pub fn pid_exists(pid: u64) -> bool {
    Path::new(&format!("/proc/{pid}")).exists()
}

/// Asserts a finished run left no process and no iceoryx2 file behind.
pub fn assert_nothing_left(summary: &serde_json::Value) {
    let exec = &summary["execution"];
    let run_id = exec["run_id"].as_str().expect("run id in summary");
    let left = leftovers(run_id);
    assert!(left.is_empty(), "run {run_id} left {left:?}");
    let mut pids: Vec<u64> = exec["agent_pids"]
        .as_array()
        .expect("agent pids")
        .iter()
        .filter_map(|p| p.as_u64())
        .collect();
    if let Some(c) = exec["coordinator_pid"].as_u64() {
        pids.push(c);
    }
    for pid in pids {
        assert!(
            !pid_exists(pid),
            "process {pid} of run {run_id} is still there"
        );
    }
}

/// A connected, structurally balanced signed graph on `n` agents with random groups, as a
/// scenario that gives only edge signs (the groups must be derived). A random spanning tree
/// plus about n/2 extra edges keeps the mean degree near 3.
pub fn random_balanced_scenario(n: usize, seed: u64, t_end: f64) -> String {
    let mut rng = SplitMix64::new(seed);
    let group: Vec<i64> = (0..n)
        .map(|i| {
            if i == 0 || rng.next_u64().is_multiple_of(2) {
                1
            } else {
                -1
            }
        })
        .collect();
    let mut edges: Vec<(usize, usize)> = Vec::new();
    for i in 1..n {
        let j = (rng.next_u64() % i as u64) as usize;
        edges.push((j, i));
    }
    while edges.len() < n - 1 + n / 2 {
        let a = (rng.next_u64() % n as u64) as usize;
        let b = (rng.next_u64() % n as u64) as usize;
        let key = (a.min(b), a.max(b));
        if a != b && !edges.iter().any(|&(x, y)| (x.min(y), x.max(y)) == key) {
            edges.push(key);
        }
    }
    let edge_text: Vec<String> = edges
        .iter()
        .map(|&(a, b)| {
            let weight = 0.5 + (rng.next_u64() % 1000) as f64 / 1000.0;
            format!(
                "  {{ between = [{}, {}], weight = {weight}, sign = {} }},",
                a + 1,
                b + 1,
                group[a] * group[b]
            )
        })
        .collect();
    format!(
        r#"name = "random-balanced-{n}"
[network]
agents = {n}
edges = [
{}
]
[dynamics]
f = ["0.5*sin(x2)", "0.2*cos(x3)", "2*sin(2*x1)"]
C = [[1.4, 0.0, 0.0], [0.0, 0.8, 0.0]]
[exosystem]
Q = [[-0.4, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.4, 0.0], [0.0, 0.0, 0.0, 0.0]]
K = [[0.6, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.2, 0.0]]
[protocol]
T = 3.0
h = 3.0
k1 = 3.4
k2 = 0.8
alpha = 6.0
[initial]
seed = {seed}
[solver]
t_end = {t_end}
checkpoints = [1.0, 2.0, 2.9]
"#,
        edge_text.join("\n")
    )
}

/// Asserts that summary.json names `n` distinct agent pids, none of them the coordinator's.
pub fn distinct_pids(s: &serde_json::Value, n: usize) {
    let mut pids: Vec<u64> = s["execution"]["agent_pids"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p.as_u64().unwrap())
        .collect();
    assert_eq!(pids.len(), n);
    assert!(pids.iter().all(|&p| p > 0));
    pids.sort_unstable();
    pids.dedup();
    assert_eq!(pids.len(), n, "agent pids are not distinct: {s}");
    let coordinator = s["execution"]["coordinator_pid"].as_u64().unwrap();
    assert!(!pids.contains(&coordinator));
}

/// Writes `text` to `dir/name`; its path as text (for a command line).
pub fn write_text(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.to_string_lossy().to_string()
}
