//! Issue 12, parts 5 and 6: who may speak to a run and who may run at all. Real processes.
//!
//! - An outside process publishes on the run's `control` service with the documented layout
//!   (`ptbc::ControlMsg` through ptbc_runtime's ipc types, as any tool would): a forged abort and
//!   a forged ready are ignored and logged as forged, and the run completes exactly as
//!   `ptbc simulate`; a stop from outside ends the run as `interrupted`, recorded as such.
//! - A second Unix user (made and removed by the test with useradd/userdel; the test is skipped
//!   with a message when not run as root) runs the paper example after root has run one, in
//!   their own iceoryx2 root, and neither leaves anything behind; a root folder another user
//!   made is refused with exit 1 and what to do.
//!
//! The forging process is this test process: its node is outside the run, and it leaves before
//! the run ends (a node still attached would keep `ptbc run` from removing the run's files).

use ptbc_runtime::bootstrap::EXTRA_READERS;
use ptbc_runtime::ipc::{self, ControlKind, ControlPublisher, RunId};
use ptbc_tests::net::{Net, wait_for};
use ptbc_tests::*;
use std::os::unix::fs::MetadataExt;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

/// The paper's example with a fixed step after T: about 14 000 grid points, a few seconds of
/// run to forge messages into.
fn busy_scenario(dir: &Path) -> String {
    let text =
        ptbc_numerics::scenario::PAPER_EXAMPLE.replace("t_end = 10.0", "t_end = 10.0\ndt = 0.001");
    assert!(
        text.contains("dt = 0.001"),
        "the paper example changed its [solver]"
    );
    let path = dir.join("busy.toml");
    std::fs::write(&path, text).expect("write scenario");
    path.to_string_lossy().into_owned()
}

/// Publishes `msgs` (kind, claimed agent, step, code) on the run's `control` from this
/// process, then lingers a moment so the coordinator receives them before the publisher goes.
fn forge(run_id: &str, msgs: &[(ControlKind, u32, u64, u32)]) {
    let run: RunId = run_id.parse().expect("run id");
    let node = ipc::create_node(run, "forger").expect("forger's node");
    for &(kind, agent, step, code) in msgs {
        let mut publisher =
            ControlPublisher::for_run(&node, 10, EXTRA_READERS, agent).expect("control publisher");
        publisher
            .send(kind, step, code)
            .expect("forged message sent");
        std::thread::sleep(Duration::from_millis(100));
    }
    std::thread::sleep(Duration::from_millis(200));
}

/// `ptbc simulate SCENARIO` into `dir/simulate`: what the run must have written.
fn simulated(dir: &Path, scenario: &str) -> PathBuf {
    let sim = dir.join("simulate");
    let sim_s = sim.to_string_lossy().into_owned();
    ptbc_ok(
        &["simulate", scenario, "--out", &sim_s, "--quiet"],
        net::DEADLINE,
    );
    sim
}

#[test]
fn forged_abort_and_ready_from_an_outside_publisher_are_ignored_and_logged_as_forged() {
    let dir = tempdir("trust-forged");
    let scenario = busy_scenario(&dir);
    let out = dir.join("run");
    let mut net = Net::going(&scenario, &out, &["--wait", "block", "--no-plots"], 10, 100);
    forge(
        net.run_id(),
        &[
            // The abort of the issue: "agent 0, code 9".
            (ControlKind::Abort, 0, 5, 9),
            (ControlKind::Ready, 3, 0, 0),
        ],
    );
    assert!(
        net.is_running(),
        "the run ended before the forged messages were sent; the test needs a longer scenario"
    );
    let end = net.finish();
    end.assert_code(Some(0), "forged messages must not end the run");
    let pid = std::process::id();
    end.assert_stderr_has(&[
        format!("ignored a forged abort on `control`: it claims to be from agent 1, pid {pid}"),
        format!("ignored a forged ready on `control`: it claims to be from agent 4, pid {pid}"),
    ]);
    assert!(!end.stderr.contains("code 9"), "{}", end.stderr);
    let s = net.summary();
    assert_eq!(s["status"], "completed", "{s}");
    assert!(s["reason"].is_null(), "{s}");
    let sim = simulated(&dir, &scenario);
    for f in ["metrics.csv", "trajectory.csv"] {
        assert_same_file(&out, &sim, f);
    }
    net.assert_nothing_left();
}

#[test]
fn a_stop_from_an_outside_process_interrupts_the_run_and_is_recorded_as_unverified() {
    let dir = tempdir("trust-stop");
    let scenario = busy_scenario(&dir);
    let out = dir.join("run");
    let mut net = Net::going(&scenario, &out, &["--wait", "block", "--no-plots"], 10, 100);
    forge(net.run_id(), &[(ControlKind::Stop, u32::MAX, 0, 0)]);
    let end = net.finish();
    end.assert_code(Some(1), "a stop on request is not a completed run");
    let pid = std::process::id();
    let want = format!("stop requested by an outside process (pid claimed {pid}, unverified)");
    end.assert_stderr_has(&[&want]);
    let s = net.summary();
    assert_eq!(s["status"], "interrupted", "{s}");
    let reason = s["reason"].as_str().unwrap_or_default();
    assert!(reason.starts_with(&want), "{reason}");
    // What was gathered is a prefix of the complete run.
    let done = s["grid_points_done"].as_u64().expect("grid_points_done") as usize;
    let rows = metrics(&out);
    assert_eq!(rows.len(), done);
    assert!(
        done > 0 && done < s["grid_points"].as_u64().unwrap_or(0) as usize,
        "{s}"
    );
    let sim = metrics(&simulated(&dir, &scenario));
    assert_eq!(
        rows[..],
        sim[..done],
        "the rows before the stop differ from simulate"
    );
    net.assert_nothing_left();
}

// ---------------------------------------------------------------------------------------------
// A second Unix user
// ---------------------------------------------------------------------------------------------

/// A Unix user made for one test, removed (with whatever of theirs the test made) on drop.
struct TempUser {
    name: String,
    uid: u32,
    gid: u32,
    /// Made for the user, removed as root at the end.
    theirs: Vec<PathBuf>,
}

impl TempUser {
    fn create() -> Self {
        let name = format!("ptbc-t{}", std::process::id());
        let o = Command::new("useradd")
            .args([
                "--no-create-home",
                "--user-group",
                "--shell",
                "/usr/sbin/nologin",
            ])
            .arg(&name)
            .output()
            .expect("useradd runs");
        assert!(
            o.status.success(),
            "useradd {name}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        let id = |flag: &str| -> u32 {
            let o = Command::new("id")
                .arg(flag)
                .arg(&name)
                .output()
                .expect("id runs");
            String::from_utf8_lossy(&o.stdout)
                .trim()
                .parse()
                .expect("numeric id")
        };
        let (uid, gid) = (id("-u"), id("-g"));
        Self {
            name,
            uid,
            gid,
            theirs: Vec::new(),
        }
    }

    /// A fresh directory that belongs to the user.
    fn dir(&mut self, name: &str) -> PathBuf {
        // Removed with the user's other directories.
        let dir = tempdir(name).keep();
        rustix::fs::chown(
            &dir,
            Some(rustix::fs::Uid::from_raw(self.uid)),
            Some(rustix::fs::Gid::from_raw(self.gid)),
        )
        .expect("chown");
        self.theirs.push(dir.clone());
        dir
    }

    /// `ptbc ARGS` as this user, in an environment without root's XDG_RUNTIME_DIR.
    fn ptbc(&self, args: &[&str], home: &Path) -> Output {
        let mut cmd = Command::new(bin("ptbc"));
        cmd.args(args)
            .env_remove("XDG_RUNTIME_DIR")
            .env("HOME", home)
            .env("USER", &self.name)
            .current_dir(home)
            .uid(self.uid)
            .gid(self.gid);
        run_with_deadline(&mut cmd, net::DEADLINE)
    }

    /// The user's iceoryx2 root as ptbc picks it without XDG_RUNTIME_DIR: in /dev/shm when
    /// that is a tmpfs, else in /tmp.
    fn root(&self) -> PathBuf {
        const TMPFS_MAGIC: u64 = 0x0102_1994;
        let tmpfs = rustix::fs::statfs("/dev/shm").is_ok_and(|s| s.f_type as u64 == TMPFS_MAGIC);
        let dir = if tmpfs { "/dev/shm" } else { "/tmp" };
        PathBuf::from(format!("{dir}/iceoryx2-{}", self.uid))
    }
}

impl Drop for TempUser {
    fn drop(&mut self) {
        for d in self.theirs.iter().chain([&self.root()]) {
            let _ = std::fs::remove_dir_all(d);
        }
        let _ = Command::new("userdel").arg(&self.name).output();
    }
}

/// Files (not folders) under `dir`, recursively.
fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let Ok(rd) = std::fs::read_dir(dir) else {
        return out;
    };
    for e in rd.flatten() {
        let p = e.path();
        if e.file_type().is_ok_and(|t| t.is_dir()) {
            out.extend(files_under(&p));
        } else {
            out.push(p);
        }
    }
    out
}

fn shm_files_of(uid: u32) -> Vec<PathBuf> {
    files_under(Path::new("/dev/shm"))
        .into_iter()
        .filter(|f| std::fs::symlink_metadata(f).is_ok_and(|m| m.uid() == uid))
        .collect()
}

#[test]
fn a_second_user_runs_the_paper_example_after_root_and_neither_leaves_anything() {
    if !rustix::process::geteuid().is_root() {
        eprintln!(
            "skipped: making a second Unix user needs root (run the tests as root, as CI does)"
        );
        return;
    }
    // Root's run first: it makes root's iceoryx2 root (and iceoryx2's shared /tmp/iceoryx2 of
    // older builds, 0750 root, is no obstacle to anyone any more).
    let dir = tempdir("trust-root");
    let root_out = dir.join("root");
    let root_out_s = root_out.to_string_lossy().into_owned();
    ptbc_ok(
        &["run", "--out", &root_out_s, "--quiet", "--no-plots"],
        net::DEADLINE,
    );
    let root_summary = summary(&root_out);
    assert_eq!(root_summary["status"], "completed");
    assert_nothing_left(&root_summary);

    let mut user = TempUser::create();
    let home = user.dir("trust-user");
    let out = home.join("run");
    let out_s = out.to_string_lossy().into_owned();

    // A root folder of that name made by someone else (here: root) is refused before anything
    // runs, with what to do, and exit 1.
    std::fs::create_dir(user.root()).expect("squat the user's root");
    let o = user.ptbc(&["run", "--out", &out_s, "--quiet"], &home);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!("{}", user.root().display()))
            && err.contains("belongs to uid 0")
            && err.contains("XDG_RUNTIME_DIR"),
        "{err}"
    );
    assert_eq!(err.lines().count(), 1, "{err}");
    assert!(!out.exists(), "a refused run wrote {}", out.display());
    assert!(
        shm_files_of(user.uid).is_empty(),
        "{:?}",
        shm_files_of(user.uid)
    );
    std::fs::remove_dir(user.root()).expect("unsquat");

    let o = user.ptbc(&["run", "--out", &out_s, "--quiet", "--no-plots"], &home);
    assert!(
        o.status.success(),
        "the second user's run failed ({:?}): {}",
        o.status,
        String::from_utf8_lossy(&o.stderr)
    );
    let s = summary(&out);
    assert_eq!(s["status"], "completed", "{s}");
    // The same run, bit for bit, whoever runs it.
    for f in ["metrics.csv", "trajectory.csv"] {
        assert_same_file(&out, &root_out, f);
    }
    // Nothing of the user's run is left anywhere: not in /dev/shm (where nothing else of
    // theirs can be: the user is new), not in their root, which is theirs alone.
    let run_id = s["execution"]["run_id"].as_str().expect("run id");
    assert!(
        shm_files_of(user.uid).is_empty(),
        "{:?}",
        shm_files_of(user.uid)
    );
    let meta = std::fs::symlink_metadata(user.root()).expect("the user's iceoryx2 root");
    assert!(meta.is_dir() && meta.uid() == user.uid, "{meta:?}");
    assert_eq!(meta.mode() & 0o077, 0, "mode {:o}", meta.mode());
    let theirs = files_under(&user.root());
    assert!(theirs.is_empty(), "the user's run {run_id} left {theirs:?}");
    // Nor did it touch root's: its run's files are gone too, and nothing there is the user's.
    assert!(leftovers(run_id).is_empty());
    let in_roots = files_under(&iceoryx2_root())
        .into_iter()
        .filter(|f| std::fs::symlink_metadata(f).is_ok_and(|m| m.uid() == user.uid))
        .collect::<Vec<_>>();
    assert!(in_roots.is_empty(), "{in_roots:?}");
    wait_for("the user's processes are gone", net::DEADLINE, || {
        no_process_of(user.uid)
    });
}

/// No process runs as `uid`.
fn no_process_of(uid: u32) -> bool {
    std::fs::read_dir("/proc")
        .map(|rd| {
            rd.flatten()
                .filter(|e| {
                    e.file_name()
                        .to_str()
                        .is_some_and(|n| n.parse::<u32>().is_ok())
                })
                .all(|e| std::fs::metadata(e.path()).map_or(true, |m| m.uid() != uid))
        })
        .unwrap_or(true)
}
