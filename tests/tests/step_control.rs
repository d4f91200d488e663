//! `solver.tolerance` end to end (numerics `step_control`): a checkpoint where E has collapsed
//! to round-off does not drive the step scale, a tolerance that cannot be met stops within the
//! step budget and says why, results directories of a run with a chosen scale take the next
//! run of the same scenario, and a segment after T that needs smaller steps gets them alone.

use ptbc_numerics::scenario::PAPER_EXAMPLE;
use ptbc_tests::*;
use std::path::Path;
use std::time::Duration;

const TIMEOUT: Duration = Duration::from_secs(240);

/// The paper example with `from` replaced by `to` (which must occur).
fn paper_with(from: &str, to: &str) -> String {
    assert!(
        PAPER_EXAMPLE.contains(from),
        "the paper example has no {from:?}"
    );
    PAPER_EXAMPLE.replacen(from, to, 1)
}

/// `ptbc simulate SCENARIO --out OUT`; its summary.json.
fn simulate(scenario: &str, out: &Path) -> serde_json::Value {
    simulate_with(scenario, out, &[])
}

/// [`simulate`] with the extra arguments `extra`.
fn simulate_with(scenario: &str, out: &Path, extra: &[&str]) -> serde_json::Value {
    let out_s = out.to_string_lossy();
    let mut args = vec![
        "simulate",
        scenario,
        "--out",
        &out_s,
        "--no-plots",
        "--quiet",
    ];
    args.extend_from_slice(extra);
    ptbc_ok(&args, TIMEOUT);
    summary(out)
}

/// With T = 2 the checkpoint t = 2 lies at T, where E ≈ 1e-11 and its estimate is round-off
/// (relative 1e-3 whatever the step): it is flagged and the scale stays the one of T = 3 (a
/// run of T = 2 once chose 1000× smaller steps).
#[test]
fn a_checkpoint_at_round_off_does_not_drive_the_step() {
    let dir = tempdir("step-t2");
    let t3 = write_text(&dir, "t3.toml", PAPER_EXAMPLE);
    let t2 = write_text(&dir, "t2.toml", &paper_with("\nT = 3.0\n", "\nT = 2.0\n"));
    let (s3, s2) = (
        simulate(&t3, &dir.join("t3")),
        simulate(&t2, &dir.join("t2")),
    );
    for s in [&s3, &s2] {
        assert_eq!(s["step_control"]["met"], true, "{}", s["step_control"]);
        assert_eq!(s["step_control"]["source"], "chosen");
    }
    assert_eq!(s2["t_prescribed"], 2.0);
    let (n3, n2) = (s3["steps"].as_f64().unwrap(), s2["steps"].as_f64().unwrap());
    assert!(n2 <= 3.0 * n3, "T = 2: {n2} steps, T = 3: {n3}");
    let at_t = s2["error_estimate"]["points"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["t"] == 2.0 && p["at"] == "checkpoint")
        .expect("the checkpoint t = 2")
        .clone();
    assert!(at_t["relative"].as_f64().unwrap() > 1e-6, "{at_t}");
    for q in ["E_yhat", "E_y", "observer_error"] {
        assert_eq!(at_t[q]["round_off_bound"], true, "{q}: {at_t}");
    }
    let overall = s2["error_estimate"]["overall_relative"].as_f64().unwrap();
    assert!(overall <= 1e-8, "{overall}");
}

/// Without the disturbance observer the first grid is good to ~1e-6, and the smallest
/// tolerance allowed would need a grid far beyond 16× it: the search stops within that budget,
/// and summary.json says the tolerance was not met and why.
#[test]
fn an_unreachable_tolerance_stops_within_the_budget_and_says_why() {
    let dir = tempdir("step-unmet");
    let solver = |line: &str| paper_with("scheme = \"rk4\"", &format!("scheme = \"rk4\"\n{line}"));
    let given = write_text(&dir, "given.toml", &solver("step_scale = 1.0"));
    let tight = write_text(&dir, "tight.toml", &solver("tolerance = 1e-13"));
    let sigma0 = ["--no-disturbance"];
    let first = simulate_with(&given, &dir.join("first"), &sigma0)["steps"]
        .as_f64()
        .unwrap();
    let out = dir.join("out");
    let s = simulate_with(&tight, &out, &["--no-disturbance", "--mcap"]);
    let control = &s["step_control"];
    assert_eq!(control["met"], false, "{control}");
    let reason = control["reason"].as_str().expect("a reason");
    assert!(
        reason.contains("budget") || reason.contains("asymptotic range"),
        "{reason}"
    );
    // The recording's copy of the summary is the one on disk, reason and all: the last try's
    // summary states the search's verdict as it is written, not rewritten afterwards.
    assert_eq!(mcap_summary(&out), s, "run.mcap's summary.json attachment");
    let steps = s["steps"].as_f64().unwrap();
    assert!(steps <= 16.0 * first, "{steps} steps > 16 × {first}");
    assert!(
        s["error_estimate"]["overall_relative"].as_f64().unwrap() > 1e-13,
        "{control}"
    );
}

/// A results directory of a run whose scale was chosen (scenario.toml states it) takes a
/// second `ptbc simulate` and a `ptbc run` of the same scenario; a scale the user gives that
/// differs is a different scenario, refused as before, and so is dropping a given scale.
#[test]
fn a_chosen_scale_is_no_difference_of_the_scenario() {
    let dir = tempdir("step-rerun");
    let out = dir.join("out");
    let out_s = out.to_string_lossy().to_string();
    let scenario = write_text(&dir, "paper.toml", PAPER_EXAMPLE);
    let first = simulate(&scenario, &out);
    let held = std::fs::read_to_string(out.join("scenario.toml")).unwrap();
    assert!(held.contains("step_scale"), "{held}");
    let again = simulate(&scenario, &out);
    assert_eq!(first["steps"], again["steps"]);
    let run = ptbc_ok(&["run", &scenario, "--out", &out_s, "--quiet"], TIMEOUT);
    assert!(run.status.success());
    let s = summary(&out);
    assert_eq!(s["execution"]["mode"], "run");
    assert_eq!(s["step_control"], first["step_control"]);
    assert_nothing_left(&s);

    let given = write_text(
        &dir,
        "given.toml",
        &paper_with("scheme = \"rk4\"", "scheme = \"rk4\"\nstep_scale = 0.5"),
    );
    let refused = ptbc(
        &["simulate", &given, "--out", &out_s, "--no-plots", "--quiet"],
        TIMEOUT,
    );
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(
        err.contains("differs") && err.contains("solver.step_scale"),
        "{err}"
    );

    // Results of a given scale: the same scale again is the same scenario, none is not.
    let out2 = dir.join("given");
    let out2_s = out2.to_string_lossy().to_string();
    simulate(&given, &out2);
    simulate(&given, &out2);
    let refused = ptbc(
        &[
            "simulate",
            &scenario,
            "--out",
            &out2_s,
            "--no-plots",
            "--quiet",
        ],
        TIMEOUT,
    );
    assert_eq!(refused.status.code(), Some(2));
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(err.contains("solver.step_scale"), "{err}");
}

/// The paper example without the disturbance observer at `tolerance = 1e-10`: the error after T
/// is partly its own segment's and partly carried over from before T, and the search tells the
/// two apart (measured: 0.083 before T, 0.106 after, three tries; one scale for both was 0.1).
/// It gets two scales, each segment meets the tolerance on its own points, scenario.toml states
/// both, and `ptbc run` of the same scenario chooses the same ones and equals `ptbc simulate`
/// bit for bit.
#[test]
fn the_segment_after_t_gets_a_scale_of_its_own() {
    let dir = tempdir("step-segments");
    let text = paper_with("scheme = \"rk4\"", "scheme = \"rk4\"\ntolerance = 1e-10");
    let scenario = write_text(&dir, "segments.toml", &text);
    let sim_dir = dir.join("sim");
    let sigma0 = "--no-disturbance";
    let sim = simulate_with(&scenario, &sim_dir, &[sigma0]);
    let control = &sim["step_control"];
    println!("step_control {control}");
    assert_eq!(control["met"], true, "{control}");
    assert_eq!(control["source"], "chosen", "{control}");
    let pre = control["step_scale"].as_f64().unwrap();
    let post = control["post_T_step_scale"]
        .as_f64()
        .expect("a scale after T");
    assert!((post - pre).abs() > 0.01 * pre, "two scales: {control}");
    let segments = control["segments"].as_array().expect("segments");
    assert_eq!(segments.len(), 2, "{control}");
    for (seg, (name, scale)) in segments.iter().zip([("pre_T", pre), ("post_T", post)]) {
        assert_eq!(seg["segment"], name, "{control}");
        assert_eq!(seg["step_scale"].as_f64(), Some(scale), "{control}");
        assert_eq!(seg["met"], true, "{control}");
    }
    let held = std::fs::read_to_string(sim_dir.join("scenario.toml")).unwrap();
    assert!(held.contains("post_T_step_scale"), "{held}");

    let run_dir = dir.join("run");
    let run_s = run_dir.to_string_lossy().to_string();
    ptbc_ok(
        &["run", &scenario, "--out", &run_s, "--quiet", sigma0],
        TIMEOUT,
    );
    let run = summary(&run_dir);
    assert_eq!(run["execution"]["mode"], "run");
    assert_eq!(run["step_control"], sim["step_control"]);
    assert_eq!(run["error_estimate"], sim["error_estimate"]);
    for f in ["metrics.csv", "trajectory.csv", "scenario.toml"] {
        assert_same_file(&sim_dir, &run_dir, f);
    }
    assert_nothing_left(&run);
}

/// The summary.json attachment of DIR/run.mcap.
fn mcap_summary(dir: &Path) -> serde_json::Value {
    let bytes = std::fs::read(dir.join("run.mcap")).expect("run.mcap");
    let summary = mcap::read::Summary::read(&bytes)
        .expect("run.mcap's summary section")
        .expect("a summary section");
    let index = summary
        .attachment_indexes
        .iter()
        .find(|a| a.name == "summary.json")
        .expect("a summary.json attachment");
    let attachment = mcap::read::attachment(&bytes, index).expect("the attachment");
    serde_json::from_slice(&attachment.data).expect("JSON")
}
