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
    let dir = tempdir("reference-paper");
    let d = dir.to_string_lossy().to_string();
    let out = ptbc(
        &["simulate", "--out", &d, "--quiet"],
        Duration::from_secs(120),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    compare(&dir, 1e-7);
}

#[test]
fn asymptotic_baseline_agrees_with_an_independent_solver() {
    let dir = tempdir("reference-asym");
    let scenario = dir.join("asym.toml");
    std::fs::write(
        &scenario,
        ptbc_numerics::scenario::PAPER_EXAMPLE
            .replace(r#"kind = "prescribed""#, r#"kind = "asymptotic""#),
    )
    .unwrap();
    let out_dir = dir.join("out");
    let out = ptbc(
        &[
            "simulate",
            &scenario.to_string_lossy(),
            "--out",
            &out_dir.to_string_lossy(),
            "--quiet",
        ],
        Duration::from_secs(120),
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    compare(&out_dir, 1e-7);
}

/// The variants without the disturbance observer's stiffness (σ = 0, prescribed and asymptotic):
/// the stability bound alone gives steps several times longer than the paper example's, and the
/// accuracy with them. Measured with default settings (worst over E_yhat, E_y, observer error and
/// max ‖u‖ at the checkpoints but T⁻): σ = 0 2.5e-6, asymptotic σ = 0 4.9e-6, against 7.4e-9 for
/// the paper example and 2.1e-8 for the asymptotic baseline with σ. The bound guards today's
/// level until a tolerance-driven step (issue 15, part 1) tightens it to the paper's; run with
/// `--nocapture` for the list of errors. T⁻ is listed, not asserted: without the disturbance
/// observer, max ‖u‖ there is c(T⁻) ≈ 10¹¹ times a cancellation-limited difference (measured
/// 28 % apart from the reference, E_yhat 7.5e-3).
#[test]
fn undisturbed_variants_agree_with_an_independent_solver() {
    let dir = tempdir("reference-sigma0");
    for (name, kind) in [("prescribed", "prescribed"), ("asymptotic", "asymptotic")] {
        let scenario = dir.join(format!("{name}.toml"));
        std::fs::write(
            &scenario,
            ptbc_numerics::scenario::PAPER_EXAMPLE
                .replace(r#"kind = "prescribed""#, &format!(r#"kind = "{kind}""#)),
        )
        .unwrap();
        let out_dir = dir.join(name);
        let out = ptbc(
            &[
                "simulate",
                &scenario.to_string_lossy(),
                "--out",
                &out_dir.to_string_lossy(),
                "--no-disturbance",
                "--no-plots",
                "--quiet",
            ],
            Duration::from_secs(120),
        );
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        compare_listing(&out_dir, 1e-5, true);
    }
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

/// tools/reference.py --tight (Radau at rtol 1e-13, atol 1e-18): its own error, measured against
/// Radau at rtol 3e-14 on the paper example without disturbance, is at most 1.1e-11 relative at
/// the checkpoints but T⁻, far below the run's.
fn tight_reference(dir: &Path) -> serde_json::Value {
    reference_with(dir, &["--tight"], Duration::from_secs(900))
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

/// summary.json's error estimate against the error measured with the tight reference, listed
/// (`--nocapture`): at every checkpoint and t_end the run agrees with the reference within
/// `agree` relative (E_yhat, E_y, observer error), and wherever the measured error is above
/// 1e-8 relative the estimate is within a factor 10 of it; at T⁻ the estimate is at least the
/// round-off floor and not below a tenth of the measured error; the overall estimate is within
/// a factor 10 of the worst measured error (or below 1e-7 when that is below 1e-8).
fn check_estimate(out: &Path, agree: f64) {
    let refs = tight_reference(out);
    let s = summary(out);
    let est = &s["error_estimate"];
    assert_eq!(est["order"], 4, "{est}");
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
            assert!(round_off > 0.0 && error >= round_off, "{q} at {t}: {p}");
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

#[test]
fn error_estimate_of_the_paper_example() {
    let dir = simulate_variant("estimate-paper", "prescribed", true, "");
    check_estimate(&dir.join("out"), 1e-7);
}

#[test]
fn error_estimate_of_the_asymptotic_baseline() {
    let dir = simulate_variant("estimate-asym", "asymptotic", true, "");
    check_estimate(&dir.join("out"), 1e-7);
}

/// Without the disturbance observer the default steps are set by the consensus mode (its
/// |λ·Δt| is 1.1 on the run's grid, 2.2 on the coarse one), where the coarse pass is not yet in
/// RK4's asymptotic range: with default steps the estimate of E_y at t = 2.9 is 24 times below
/// the measured 2.2e-8 (prescribed). At half the step (what a tolerance-driven step would pick)
/// it holds.
#[test]
fn error_estimate_of_the_undisturbed_variants_at_half_step() {
    for kind in ["prescribed", "asymptotic"] {
        let dir = simulate_variant(
            &format!("estimate-sigma0-{kind}"),
            kind,
            false,
            "step_scale = 0.5",
        );
        check_estimate(&dir.join("out"), 1e-6);
    }
}
