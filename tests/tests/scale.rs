//! The scale of issue 17 in a test binary of its own, so that its 513 processes do not share
//! the machine with the other end-to-end tests (cargo runs test binaries one after another).

use ptbc_tests::*;
use std::time::Duration;

const TIMEOUT: Duration = Duration::from_secs(240);

/// The scale of issue 17: 513 processes on the machine's cores complete a short run, give the
/// same files as `simulate`, and leave no process and no iceoryx2 file behind.
#[test]
fn five_hundred_twelve_agents_complete_and_leave_nothing_behind() {
    let dir = tempdir("n512");
    // The shared generator's checkpoints lie beyond this short run.
    let text = random_balanced_scenario(512, 11, 0.05)
        .replace("checkpoints = [1.0, 2.0, 2.9]", "checkpoints = []");
    let path = write_text(&dir, "n512.toml", &text);
    let (net, sim) = (dir.join("run"), dir.join("simulate"));
    let (net_s, sim_s) = (net.to_string_lossy(), sim.to_string_lossy());
    // Start-up of 512 processes on a loaded machine can pass the default minute.
    let out = ptbc(
        &[
            "run",
            &path,
            "--out",
            &net_s,
            "--quiet",
            "--no-plots",
            "--startup-timeout",
            "300",
        ],
        Duration::from_secs(600),
    );
    assert!(
        out.status.success(),
        "ptbc run (N = 512) failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s = summary(&net);
    assert_eq!(s["status"], "completed", "{s}");
    distinct_pids(&s, 512);
    assert_nothing_left(&s);
    let out = ptbc(
        &["simulate", &path, "--out", &sim_s, "--quiet", "--no-plots"],
        TIMEOUT,
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    for f in ["metrics.csv", "trajectory.csv"] {
        assert_same_file(&net, &sim, f);
    }
}
