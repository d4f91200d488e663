//! ptbc against an independent solver: tools/reference.py re-implements docs/model.md with NumPy and
//! integrates it with SciPy's DOP853 at rtol 1e-12 (in τ before T, as docs/model.md §8 says). It
//! shares no code with ptbc, so agreement checks the equations, the signs, the gains, the clock
//! and the metrics, not just self-consistency.
//!
//! NumPy and SciPy come from the tests' Python environment (`target/py-venv`, made from
//! `tools/requirements.txt` on first use: see `ptbc_tests::python`).

use ptbc_tests::*;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

fn reference(dir: &Path) -> serde_json::Value {
    reference_with(dir, &[], Duration::from_secs(300))
}

/// tools/reference.py on `dir` with the extra arguments `args`.
fn reference_with(dir: &Path, args: &[&str], deadline: Duration) -> serde_json::Value {
    let python = python::interpreter();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/reference.py");
    let out = run_with_deadline(
        Command::new(python).arg(script).arg(dir).args(args),
        deadline,
    );
    assert!(
        out.status.success(),
        "reference.py {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("reference JSON")
}

/// Compares metrics.csv with the reference at the checkpoints.
fn compare(dir: &Path, rel: f64) {
    compare_listing(dir, rel, false);
}

/// [`compare`], printing the relative error of every quantity at every checkpoint when `list`;
/// then T⁻ is listed but not asserted (see the undisturbed variants).
fn compare_listing(dir: &Path, rel: f64, list: bool) {
    let refs = reference(dir);
    let rows = metrics(dir);
    let t_minus = summary(dir)["t_minus"].as_f64().unwrap();
    let names = [
        "E_yhat",
        "E_y",
        "observer_error",
        "disturbance_error",
        "control_max",
    ];
    for (key, r) in refs.as_object().unwrap() {
        let t = if key == "T-" {
            t_minus
        } else {
            key.parse::<f64>().unwrap()
        };
        let row = rows
            .iter()
            .find(|x| x[0] == t)
            .unwrap_or_else(|| panic!("no grid point at t = {t}"));
        for (k, name) in names.iter().enumerate() {
            let ours = row[k + 1];
            let theirs = r[name].as_f64().unwrap();
            let err = (ours - theirs).abs();
            if *name == "disturbance_error" {
                // The estimate converges within a fraction of a second; what is left is the
                // solvers' own error in tracking ω (|ω| ~ 10).
                assert!(
                    err <= 1e-6,
                    "{name} at t = {key}: ours {ours:e}, reference {theirs:e}"
                );
                continue;
            }
            if list {
                println!(
                    "{}: {name} at t = {key}: relative error {:.1e}",
                    dir.display(),
                    err / theirs.abs()
                );
                if key == "T-" {
                    continue;
                }
            }
            let tol = if key == "T-" {
                // E ≈ 2e-11 there: double-precision cancellation in ŷ1 − s·ŷj (values ~10)
                // limits any solver to about 1e-3 relative.
                1e-2 * theirs.abs() + 1e-13
            } else {
                rel * theirs.abs()
            };
            assert!(
                err <= tol,
                "{name} at t = {key}: ours {ours:e}, reference {theirs:e}, relative error {:e}",
                err / theirs.abs()
            );
        }
    }
}

#[test]
fn paper_example_agrees_with_an_independent_solver() {
    let dir = simulate_variant("reference-paper", "prescribed", true, "");
    compare(&dir.join("out"), 1e-7);
}

#[test]
fn asymptotic_baseline_agrees_with_an_independent_solver() {
    let dir = simulate_variant("reference-asym", "asymptotic", true, "");
    compare(&dir.join("out"), 1e-7);
}

/// The reference's own tests (tools/test_reference.py): its link model against an exact solution
/// of a linear network, its limits, the skipped interval, switching edges and per-agent f.
#[test]
fn the_reference_passes_its_own_tests() {
    let python = python::interpreter();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/test_reference.py");
    let out = run_with_deadline(Command::new(python).arg(script), Duration::from_secs(300));
    assert!(
        out.status.success(),
        "tools/test_reference.py failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// tools/reference.py --tight (Radau at rtol 1e-13, atol 1e-18) on the run in `out`, live: its
/// own error, measured against Radau at rtol 3e-14 on the paper example without disturbance, is
/// at most 1.1e-11 relative at the checkpoints but T⁻, far below the run's. With `fixture` it
/// also writes its values there (`--fixture`).
fn live_tight_reference(out: &Path, fixture: Option<&Path>) -> serde_json::Value {
    let path = fixture.map(|p| p.to_string_lossy().to_string());
    let mut args = vec!["--tight"];
    if let Some(p) = &path {
        args.extend(["--fixture", p]);
    }
    reference_with(out, &args, Duration::from_secs(900))
}

/// The tight reference of the variant `name` whose run is in `out`: the committed fixture
/// tests/reference/<name>.json, which must have been made for this scenario (its digest); with
/// `PTBC_BLESS_REFERENCE=1` a live run that rewrites the fixture. The Radau runs take 45–210 s
/// a variant; the fixtures keep CI from paying for four of them
/// ([`the_tight_reference_reproduces_its_fixture`] pays for one).
fn tight_reference(name: &str, out: &Path) -> serde_json::Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("reference")
        .join(format!("{name}.json"));
    if std::env::var_os("PTBC_BLESS_REFERENCE").is_some() {
        return live_tight_reference(out, Some(&path));
    }
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| {
        panic!(
            "{}: {e}; write it with PTBC_BLESS_REFERENCE=1",
            path.display()
        )
    });
    let fixture: serde_json::Value = serde_json::from_str(&text).expect("fixture JSON");
    assert_eq!(
        fixture["scenario_digest"].as_str(),
        Some(scenario_digest(out).as_str()),
        "{} was made for another scenario than this run's: rewrite it with \
         PTBC_BLESS_REFERENCE=1 cargo test --release -p ptbc-tests --test reference",
        path.display()
    );
    println!(
        "{}: reference from {} (reference.py version {}, {})",
        out.display(),
        path.display(),
        fixture["tool"]["version"],
        fixture["command"]
    );
    fixture["reference"].clone()
}

/// SHA-256 of `out`/scenario.toml without its `step_scale`, `post_T_step_scale` and
/// `tolerance` lines (the reference does not depend on the run's step choice):
/// tools/reference.py's `scenario_digest`.
fn scenario_digest(out: &Path) -> String {
    use sha2::{Digest, Sha256};
    let text = std::fs::read_to_string(out.join("scenario.toml")).expect("scenario.toml");
    let step_choice = |line: &str| {
        let line = line.trim_start();
        ["step_scale", "post_T_step_scale", "tolerance"]
            .iter()
            .any(|key| {
                line.strip_prefix(key)
                    .is_some_and(|rest| rest.trim_start().starts_with('='))
            })
    };
    let kept: Vec<&str> = text.lines().filter(|l| !step_choice(l)).collect();
    Sha256::digest(kept.join("\n").as_bytes())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Simulates the paper example with `kind`, `--no-disturbance` when `!disturbed`, and the extra
/// solver line `solver` into a fresh directory.
fn simulate_variant(name: &str, kind: &str, disturbed: bool, solver: &str) -> TempDir {
    let dir = tempdir(name);
    let scenario = dir.join("scenario.toml");
    std::fs::write(
        &scenario,
        ptbc_numerics::scenario::PAPER_EXAMPLE
            .replace(r#"kind = "prescribed""#, &format!(r#"kind = "{kind}""#))
            .replace("scheme = \"rk4\"", &format!("scheme = \"rk4\"\n{solver}")),
    )
    .unwrap();
    let out_dir = dir.join("out");
    let mut args = vec![
        "simulate".to_string(),
        scenario.to_string_lossy().to_string(),
        "--out".into(),
        out_dir.to_string_lossy().to_string(),
        "--no-plots".into(),
        "--quiet".into(),
    ];
    if !disturbed {
        args.push("--no-disturbance".into());
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = ptbc(&args, Duration::from_secs(120));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    dir
}

/// summary.json's error estimate and `step_control` against the error measured with the tight
/// reference `refs`, listed (`--nocapture`): at every checkpoint and t_end the run agrees with
/// the reference within `agree` relative (E_yhat, E_y, observer error, max ‖u‖), and wherever
/// the measured error is above 1e-8 relative the estimate is within a factor 10 of it; at T⁻
/// the estimate is at least the round-off floor, and (`t_minus_measured`: the reference's T⁻ is
/// this run's) not below a tenth of the measured error; the overall estimate is within a factor
/// 10 of the worst measured error (or below 1e-7 when that is below 1e-8).
fn check_estimate(out: &Path, refs: &serde_json::Value, agree: f64, t_minus_measured: bool) {
    let s = summary(out);
    let control = &s["step_control"];
    println!("{}: step_control {control}", out.display());
    assert_eq!(control["met"], true, "{control}");
    let est = &s["error_estimate"];
    assert_eq!(est["order"], 4, "{est}");
    let rows = metrics(out);
    let mut worst: f64 = 0.0;
    let points = est["points"].as_array().expect("error_estimate.points");
    assert!(points.len() >= 9, "checkpoints, T- and t_end: {est}");
    for p in points {
        let t = p["t"].as_f64().unwrap();
        let at_t_minus = p["at"] == "T-";
        let r = if at_t_minus {
            &refs["T-"]
        } else {
            refs.as_object()
                .unwrap()
                .iter()
                .find(|(k, _)| k.parse::<f64>().ok() == Some(t))
                .unwrap_or_else(|| panic!("no reference at t = {t}"))
                .1
        };
        for q in ["E_yhat", "E_y", "observer_error"] {
            let value = p[q]["value"].as_f64().unwrap();
            let error = p[q]["error"].as_f64().unwrap();
            let round_off = p[q]["round_off"].as_f64().unwrap();
            assert!(round_off > 0.0 && error >= round_off, "{q} at {t}: {p}");
            if at_t_minus && !t_minus_measured {
                continue;
            }
            let theirs = r[q].as_f64().unwrap();
            let measured = (value - theirs).abs();
            println!(
                "{}: {q} at t = {t}{}: measured {:.1e}, estimated {:.1e} relative (ratio {:.2})",
                out.display(),
                if at_t_minus { " (T-)" } else { "" },
                measured / theirs.abs(),
                error / value.abs(),
                error / measured
            );
            if at_t_minus {
                assert!(
                    error >= measured / 10.0,
                    "{q} at T-: estimated {error:e} below a tenth of the measured {measured:e}"
                );
                continue;
            }
            let rel = measured / theirs.abs();
            worst = worst.max(rel);
            assert!(
                rel <= agree,
                "{q} at t = {t}: ours {value:e}, reference {theirs:e}, relative error {rel:e}"
            );
            if rel > 1e-8 {
                assert!(
                    error >= measured / 10.0 && error <= measured * 10.0,
                    "{q} at t = {t}: estimated {error:e}, measured {measured:e}"
                );
            }
        }
        if !at_t_minus {
            let row = rows
                .iter()
                .find(|x| x[0] == t)
                .unwrap_or_else(|| panic!("no grid point at t = {t}"));
            let (ours, theirs) = (row[5], r["control_max"].as_f64().unwrap());
            let rel = (ours - theirs).abs() / theirs.abs();
            println!(
                "{}: control_max at t = {t}: measured {rel:.1e}",
                out.display()
            );
            assert!(
                rel <= agree,
                "control_max at t = {t}: relative error {rel:e}"
            );
        }
    }
    let overall = est["overall_relative"].as_f64().unwrap();
    println!(
        "{}: overall estimated relative error {overall:.2e}, worst measured {worst:.2e}",
        out.display()
    );
    if worst > 1e-8 {
        assert!(overall >= worst / 10.0 && overall <= worst * 10.0);
    } else {
        assert!(overall <= 1e-7);
    }
}

/// One variant with default settings (within 1e-7 of the tight reference, the estimate
/// checked) and with `tolerance = 1e-10` (within 1e-9), against one reference run shared by
/// both: the Radau reference is the slow part.
fn tolerance_is_met(name: &str, kind: &str, disturbed: bool) {
    let default = simulate_variant(&format!("tol-{name}"), kind, disturbed, "");
    let tight = simulate_variant(
        &format!("tol-{name}-1e-10"),
        kind,
        disturbed,
        "tolerance = 1e-10",
    );
    let refs = tight_reference(name, &default.join("out"));
    check_estimate(&default.join("out"), &refs, 1e-7, true);
    check_estimate(&tight.join("out"), &refs, 1e-9, false);
}

#[test]
fn tolerance_and_estimate_of_the_paper_example() {
    tolerance_is_met("paper", "prescribed", true);
}

#[test]
fn tolerance_and_estimate_of_the_asymptotic_baseline() {
    tolerance_is_met("asym", "asymptotic", true);
}

/// Without the disturbance observer the stability bound alone would give steps several times
/// longer (and errors of 1e-6); the tolerance picks shorter ones. The coarse pass's doubled step
/// then stays inside RK4's asymptotic range, where the estimate holds.
#[test]
fn tolerance_and_estimate_of_the_undisturbed_prescribed_variant() {
    tolerance_is_met("sigma0", "prescribed", false);
}

#[test]
fn tolerance_and_estimate_of_the_undisturbed_asymptotic_variant() {
    tolerance_is_met("sigma0-asym", "asymptotic", false);
}

/// tools/reference.py --tight, live, still gives the values of its committed fixture (the σ = 0
/// asymptotic variant: the quickest of the four to integrate), within far less than the
/// tolerances the fixtures hold runs to.
#[test]
fn the_tight_reference_reproduces_its_fixture() {
    let dir = simulate_variant("tight-live", "asymptotic", false, "");
    let out = dir.join("out");
    let fixture = tight_reference("sigma0-asym", &out);
    let live = live_tight_reference(&out, None);
    let mut compared = 0;
    for (key, want) in fixture.as_object().expect("reference values") {
        for (q, v) in want.as_object().expect("quantities") {
            let (want, got) = (v.as_f64().unwrap(), live[key][q].as_f64().unwrap());
            assert!(
                (got - want).abs() <= 1e-10 * want.abs() + 1e-22,
                "{q} at {key}: live {got:e}, fixture {want:e}"
            );
            compared += 1;
        }
    }
    assert!(compared >= 40, "{compared} values");
}
