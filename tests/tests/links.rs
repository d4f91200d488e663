//! Networked links (issue 13, docs/model.md §10–§11) with real processes: for each of the
//! issue's six cases `ptbc run` equals `ptbc simulate` bit for bit (metrics.csv, trajectory.csv,
//! links.csv) and halving every step changes E at the checkpoints by ≤ 1e-6 relative; loss
//! decisions are the same in every mode and run and change with the seed; a sampled agent
//! publishes one sample per period; and an independent solver (tools/reference.py, written from
//! §10 alone) agrees at the checkpoints for sampled, delayed and lossy links.

use ptbc_numerics::Scenario;
use ptbc_numerics::scenario::PAPER_EXAMPLE;
use ptbc_tests::*;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

const TIMEOUT: Duration = Duration::from_secs(300);
const CHECKPOINTS: [f64; 7] = [1.0, 2.0, 2.9, 2.99, 2.999, 3.5, 5.0];

/// The six cases, as sections appended to the paper example.
fn cases() -> Vec<(&'static str, &'static str)> {
    vec![
        ("sampled", "[links]\nsample_period = 1e-3\n"),
        (
            "delayed",
            "[links]\nsample_period = 1e-3\n\
             [[links.edges]]\nbetween = [1, 5]\ndelay = 5e-3\n\
             [[links.edges]]\nbetween = [3, 8]\ndelay = 5e-3\n",
        ),
        ("lossy", "[links]\nsample_period = 1e-3\nloss = 0.2\n"),
        (
            "outage",
            "[[links.edges]]\nbetween = [2, 3]\nactive = [[0.0, 1.0], [1.5, inf]]\n",
        ),
        (
            // The two antagonistic edges are the only ones between the groups: without them
            // the graph is disconnected on [2, 4).
            "switching",
            "[[links.edges]]\nbetween = [1, 5]\nactive = [[0.0, 2.0], [4.0, inf]]\n\
             [[links.edges]]\nbetween = [3, 8]\nactive = [[0.0, 2.0], [4.0, inf]]\n",
        ),
        (
            "heterogeneous",
            "[[dynamics.agents]]\nid = 3\nf = [\"0.55*sin(x2)\", \"0.22*cos(x3)\", \"2.2*sin(2*x1)\"]\n",
        ),
    ]
}

fn write_scenario(dir: &Path, name: &str, text: &str) -> PathBuf {
    let path = dir.join(format!("{name}.toml"));
    std::fs::write(&path, text).unwrap();
    path
}

fn with(extra: &str) -> String {
    format!("{PAPER_EXAMPLE}\n{extra}")
}

fn halved(text: &str) -> String {
    let out = text.replace("scheme = \"rk4\"", "scheme = \"rk4\"\nstep_scale = 0.5");
    assert_ne!(out, text, "the paper example no longer names its scheme");
    out
}

fn simulate(scenario: &Path, out: &Path) {
    ptbc_ok(
        &[
            "simulate",
            &scenario.to_string_lossy(),
            "--out",
            &out.to_string_lossy(),
            "--quiet",
        ],
        TIMEOUT,
    );
}

fn run(scenario: &Path, out: &Path, env: &[(&str, &str)]) -> String {
    let mut cmd = Command::new(bin("ptbc"));
    cmd.args([
        "run",
        &scenario.to_string_lossy(),
        "--out",
        &out.to_string_lossy(),
        "--quiet",
    ]);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let o = run_with_deadline(&mut cmd, TIMEOUT);
    let stderr = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "ptbc run failed: {stderr}");
    stderr
}

fn same_bytes(a: &Path, b: &Path, file: &str, what: &str) {
    let x = std::fs::read(a.join(file)).unwrap_or_else(|e| panic!("{what}: {file}: {e}"));
    let y = std::fs::read(b.join(file)).unwrap_or_else(|e| panic!("{what}: {file}: {e}"));
    assert!(x == y, "{what}: {file} differs between run and simulate");
}

/// E_yhat at the checkpoints.
fn e_at_checkpoints(dir: &Path) -> Vec<f64> {
    let rows = metrics(dir);
    CHECKPOINTS
        .iter()
        .map(|&t| {
            rows.iter()
                .find(|r| r[0] == t)
                .unwrap_or_else(|| panic!("no grid point at {t}"))[1]
        })
        .collect()
}

#[test]
fn every_case_runs_as_it_simulates_and_converges() {
    let dir = tempdir("links-cases");
    for (name, extra) in cases() {
        let text = with(extra);
        let scenario = write_scenario(&dir, name, &text);
        let (sim, net) = (
            dir.join(format!("{name}-sim")),
            dir.join(format!("{name}-run")),
        );
        simulate(&scenario, &sim);
        run(&scenario, &net, &[]);
        for file in ["metrics.csv", "trajectory.csv", "links.csv"] {
            same_bytes(&sim, &net, file, name);
        }
        let s = summary(&net);
        assert_eq!(s["status"], "completed", "{name}");
        assert!(s["links"].is_object(), "{name}: summary.json has no links");
        let fine = dir.join(format!("{name}-half"));
        simulate(
            &write_scenario(&dir, &format!("{name}-half"), &halved(&text)),
            &fine,
        );
        for (k, (a, b)) in e_at_checkpoints(&sim)
            .into_iter()
            .zip(e_at_checkpoints(&fine))
            .enumerate()
        {
            let rel = (a - b).abs() / b.abs();
            assert!(
                rel <= 1e-6,
                "{name}: E at t = {} changes by {rel:e} relative when every step is halved \
                 ({a:e} vs {b:e})",
                CHECKPOINTS[k]
            );
        }
    }
}

#[test]
fn a_disconnected_epoch_is_reported_not_refused() {
    let dir = tempdir("links-epochs");
    let (_, extra) = cases()[4];
    let scenario = write_scenario(&dir, "switching", &with(extra));
    let out = dir.join("out");
    simulate(&scenario, &out);
    let s = summary(&out);
    let epochs = s["links"]["epochs"].as_array().unwrap();
    let spans: Vec<(f64, f64, bool)> = epochs
        .iter()
        .map(|e| {
            (
                e["start"].as_f64().unwrap(),
                e["end"].as_f64().unwrap(),
                e["connected"].as_bool().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        spans,
        [(0.0, 2.0, true), (2.0, 4.0, false), (4.0, 10.0, true)]
    );
    let row = s["conditions"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["id"] == "4c@e2")
        .expect("a 4c row for epoch 2");
    assert_eq!(row["lhs"].as_f64(), Some(0.0));
    assert_eq!(row["holds"], false);
}

/// The samples `agent` (1-based) reports in its log line "link samples".
fn logged(stderr: &str, agent: usize, key: &str) -> u64 {
    let line = stderr
        .lines()
        .find(|l| l.contains("link samples") && l.contains(&format!("agent={agent} ")))
        .unwrap_or_else(|| panic!("agent {agent} logged no link samples:\n{stderr}"));
    let rest = line
        .split(&format!("{key}="))
        .nth(1)
        .unwrap_or_else(|| panic!("no {key} in {line}"));
    rest.split(|c: char| !c.is_ascii_digit())
        .next()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no number after {key} in {line}"))
}

#[test]
fn a_sampled_agent_publishes_one_sample_per_period_and_loss_is_the_same_everywhere() {
    let dir = tempdir("links-published");
    let text = with("[links]\nsample_period = 1e-3\nloss = 0.2\n");
    let scenario = write_scenario(&dir, "lossy", &text);
    let model = Scenario::from_toml_str(&text, "lossy").unwrap();
    let net = dir.join("run");
    let stderr = run(&scenario, &net, &[("RUST_LOG", "ptbc_agent=debug")]);
    // t0 = 0 to t_end = 10 s every 1 ms: 10001 samples, not 4 estimates per RK step.
    let timing = model.links.timing();
    assert_eq!(timing.sample_count(1e-3), 10_001);
    for agent in 1..=10 {
        assert_eq!(logged(&stderr, agent, "samples_published"), 10_001);
        // What agent i dropped is what the link model drops on its incoming links, except that
        // a receiver never waits for a dropped sample it does not need: the last ones of a link
        // may end the run unread (at most one per link with delay 0, as here).
        let incoming: Vec<_> = model
            .links
            .links()
            .iter()
            .filter(|l| l.receiver + 1 == agent)
            .collect();
        let want: u64 = incoming
            .iter()
            .map(|l| l.dropped_samples(timing, model.links.seed(), 10.0).count() as u64)
            .sum();
        let got = logged(&stderr, agent, "samples_dropped");
        assert!(want > 0);
        assert!(
            got <= want && want - got <= incoming.len() as u64,
            "agent {agent}: dropped {got} of the link model's {want}"
        );
    }
    // The same sets in another run and in simulate (the trajectories would differ otherwise).
    let again = dir.join("again");
    run(&scenario, &again, &[]);
    let sim = dir.join("sim");
    simulate(&scenario, &sim);
    for file in ["links.csv", "trajectory.csv", "metrics.csv"] {
        same_bytes(&net, &again, file, "two runs");
        same_bytes(&net, &sim, file, "run and simulate");
    }
    // Another seed drops other samples on every link.
    let reseeded = Scenario::from_toml_str(
        &text.replace("loss = 0.2\n", "loss = 0.2\nseed = 7\n"),
        "reseeded",
    )
    .unwrap();
    assert_eq!(model.links.seed(), 2025, "the default is initial.seed");
    for (a, b) in model.links.links().iter().zip(reseeded.links.links()) {
        let set = |m: &Scenario, l: &ptbc_numerics::links::DirectedLink| {
            l.dropped_samples(m.links.timing(), m.links.seed(), 10.0)
                .collect::<Vec<u64>>()
        };
        assert_ne!(set(&model, a), set(&reseeded, b));
    }
    let sim7 = dir.join("sim7");
    simulate(
        &write_scenario(
            &dir,
            "seed7",
            &text.replace("loss = 0.2\n", "loss = 0.2\nseed = 7\n"),
        ),
        &sim7,
    );
    assert_ne!(
        std::fs::read(sim.join("links.csv")).unwrap(),
        std::fs::read(sim7.join("links.csv")).unwrap()
    );
}

#[test]
fn sampled_delayed_lossy_links_agree_with_an_independent_solver() {
    let dir = tempdir("links-reference");
    let text = with(
        "[links]\nsample_period = 1e-2\nloss = 0.25\n\
         [[links.edges]]\nbetween = [1, 5]\ndelay = 3e-2\n\
         [[links.edges]]\nfrom = 8\nto = 3\ndelay = 1.5e-2\nloss = 0.5\n",
    )
    .replace("t_end = 10.0", "t_end = 5.0")
    // ptbc's own error at the default steps is some 1e-7 here (held values jump at every
    // arrival) and falls 15× per halving; a quarter of the steps puts it near 1e-9.
    .replace("scheme = \"rk4\"", "scheme = \"rk4\"\nstep_scale = 0.25");
    let scenario = write_scenario(&dir, "reference", &text);
    let out = dir.join("out");
    simulate(&scenario, &out);
    let python = python::interpreter();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/reference.py");
    let times: Vec<String> = CHECKPOINTS.iter().map(|t| t.to_string()).collect();
    let o = run_with_deadline(
        Command::new(python)
            .arg(script)
            .arg(&out)
            .arg("--times")
            .args(&times),
        TIMEOUT,
    );
    assert!(
        o.status.success(),
        "reference.py failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let refs: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows = metrics(&out);
    for (key, r) in refs.as_object().unwrap() {
        let t: f64 = key.parse().unwrap();
        let row = rows.iter().find(|x| x[0] == t).unwrap();
        for (k, name) in ["E_yhat", "E_y", "observer_error"].iter().enumerate() {
            let (ours, theirs) = (row[k + 1], r[name].as_f64().unwrap());
            let rel = (ours - theirs).abs() / theirs.abs();
            assert!(
                rel <= 1e-8,
                "{name} at t = {key}: ours {ours:e}, reference {theirs:e}, relative {rel:e}"
            );
        }
    }
}

/// Sampled and continuous senders side by side, with delays that let agents run ahead of each
/// other, under the smallest clock window: no estimate or sample is overwritten or reordered,
/// and the files are those of simulate.
#[test]
fn mixed_senders_under_a_small_window_run_as_they_simulate() {
    let dir = tempdir("links-mixed");
    let scenario = write_scenario(
        &dir,
        "mixed",
        &with(
            "[links]\n[[links.agents]]\nid = 3\nsample_period = 2e-3\n\
             [[links.agents]]\nid = 8\nsample_period = 1e-3\n\
             [[links.edges]]\nfrom = 8\nto = 3\ndelay = 2e-2\nloss = 0.3\n\
             [[links.edges]]\nfrom = 3\nto = 2\ndelay = 7e-3\n",
        ),
    );
    let sim = dir.join("sim");
    simulate(&scenario, &sim);
    for window in ["2", "16"] {
        let net = dir.join(format!("run-w{window}"));
        let mut cmd = Command::new(bin("ptbc"));
        cmd.args([
            "run",
            &scenario.to_string_lossy(),
            "--out",
            &net.to_string_lossy(),
            "--quiet",
            "--window",
            window,
        ]);
        let o = run_with_deadline(&mut cmd, TIMEOUT);
        assert!(
            o.status.success(),
            "ptbc run --window {window}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
        for file in ["metrics.csv", "trajectory.csv", "links.csv"] {
            same_bytes(&sim, &net, file, &format!("window {window}"));
        }
    }
}
