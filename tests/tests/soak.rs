//! Issue 12, soak: 30 short runs back to back, then 4 at once, leave `/dev/shm` and the
//! iceoryx2 root as they were, and every run completes.
//!
//! "As they were" is judged on what this test can own: other tests (and other users of the
//! machine) start and end ptbc runs meanwhile, whose files come and go in the same folders. So
//! the check is, over the files (not folders) under both: no file of a run this test started
//! (by run id, from each summary) is left; no file appeared that is not a ptbc run's (e.g. a
//! stray iceoryx2 `iox2_…` file or a segment without a prefix); and no file that is not a ptbc
//! run's went away. Files of other ptbc runs are ignored either way.

use ptbc_tests::*;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::time::Duration;

const BACK_TO_BACK: usize = 30;
const AT_ONCE: usize = 4;
const DEADLINE: Duration = Duration::from_secs(120);

/// The paper's example up to t = 0.3 (about 200 grid points, half a second a run).
fn short_scenario(dir: &Path) -> String {
    let text = ptbc_numerics::scenario::PAPER_EXAMPLE
        .replace("t_end = 10.0", "t_end = 0.3")
        .replace("checkpoints = [1.0, 2.0, 2.9, 2.99, 2.999, 3.5, 5.0]\n", "");
    assert!(
        text.contains("t_end = 0.3") && !text.contains("checkpoints"),
        "the paper example changed its [solver]"
    );
    let path = dir.join("short.toml");
    std::fs::write(&path, text).expect("write scenario");
    path.to_string_lossy().into_owned()
}

/// Every file under `/dev/shm` and the iceoryx2 root.
fn snapshot() -> BTreeSet<PathBuf> {
    let mut all = BTreeSet::new();
    for dir in [PathBuf::from("/dev/shm"), iceoryx2_root()] {
        collect(&dir, &mut all);
    }
    all
}

fn collect(dir: &Path, all: &mut BTreeSet<PathBuf>) {
    let Ok(rd) = std::fs::read_dir(dir) else {
        return;
    };
    for e in rd.flatten() {
        if e.file_type().is_ok_and(|t| t.is_dir()) {
            collect(&e.path(), all);
        } else {
            all.insert(e.path());
        }
    }
}

/// A file of some ptbc run (`ptbc_<16 hex>_…`).
fn of_a_run(f: &Path) -> bool {
    let name = f
        .file_name()
        .map(|n| n.to_string_lossy())
        .unwrap_or_default();
    name.strip_prefix("ptbc_")
        .and_then(|rest| rest.get(..17))
        .is_some_and(|id| id.ends_with('_') && id[..16].bytes().all(|b| b.is_ascii_hexdigit()))
}

/// Runs `ptbc run SCENARIO --out OUT` and returns its run id once it completed and left
/// neither process nor file.
fn run_once(scenario: &str, out: &Path) -> String {
    let out_s = out.to_string_lossy().into_owned();
    let o = ptbc_ok(
        &["run", scenario, "--out", &out_s, "--quiet", "--no-plots"],
        DEADLINE,
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!err.contains("still attached"), "{err}");
    let s = summary(out);
    assert_eq!(s["status"], "completed", "{s}");
    assert_nothing_left(&s);
    s["execution"]["run_id"]
        .as_str()
        .expect("run id in summary")
        .to_owned()
}

#[test]
fn thirty_runs_back_to_back_and_four_at_once_leave_shm_and_the_iceoryx2_root_as_they_were() {
    let dir = tempdir("soak");
    let scenario = short_scenario(&dir);
    let before = snapshot();
    let mut ours: Vec<String> = (0..BACK_TO_BACK)
        .map(|k| run_once(&scenario, &dir.join(format!("serial-{k}"))))
        .collect();
    let parallel: Vec<_> = (0..AT_ONCE)
        .map(|k| {
            let (scenario, out) = (scenario.clone(), dir.join(format!("parallel-{k}")));
            std::thread::spawn(move || run_once(&scenario, &out))
        })
        .collect();
    for h in parallel {
        ours.push(h.join().expect("a concurrent run"));
    }
    let distinct: BTreeSet<&String> = ours.iter().collect();
    assert_eq!(distinct.len(), ours.len(), "run ids repeat: {ours:?}");

    let after = snapshot();
    let left: Vec<&PathBuf> = after
        .iter()
        .filter(|f| {
            let name = f.to_string_lossy();
            ours.iter().any(|id| name.contains(&format!("ptbc_{id}_")))
        })
        .collect();
    assert!(left.is_empty(), "the soak's runs left {left:?}");
    let appeared: Vec<&PathBuf> = after.difference(&before).filter(|f| !of_a_run(f)).collect();
    assert!(
        appeared.is_empty(),
        "files of no ptbc run appeared: {appeared:?}"
    );
    let vanished: Vec<&PathBuf> = before.difference(&after).filter(|f| !of_a_run(f)).collect();
    assert!(
        vanished.is_empty(),
        "files of no ptbc run went away: {vanished:?}"
    );
}

#[test]
fn only_run_files_are_taken_for_run_files() {
    assert!(of_a_run(Path::new(
        "/dev/shm/ptbc_0123456789abcdef_9204dd183d1c4d8e1ff592a30766ffa6765aa8b5_node.0_10_0.global_mgmt"
    )));
    assert!(of_a_run(Path::new("/x/ptbc_0123456789abcdef_sleepers")));
    assert!(!of_a_run(Path::new("/dev/shm/iox2_abc.global_mgmt")));
    assert!(!of_a_run(Path::new("/dev/shm/ptbc_short_x")));
    assert!(!of_a_run(Path::new("/dev/shm/ptbc_0123456789abcdefx")));
}
