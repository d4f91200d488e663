//! Golden digests: the SHA-256 of the result files and figures of the main scenarios, recorded
//! before the structure work of the next wave (issues 10 and 13) and checked on every test run.
//! A change of any byte of these files is a change in behaviour and must be deliberate: rerun
//! with `PTBC_BLESS_GOLDEN=1` to rewrite `tests/golden/sha256.txt`, and say why in the commit.

use ptbc_tests::*;
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

const TIMEOUT: Duration = Duration::from_secs(240);

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn golden_file() -> PathBuf {
    repo().join("tests/golden/sha256.txt")
}

fn paper_text() -> String {
    std::fs::read_to_string(repo().join("scenarios/paper-example-1.toml")).unwrap()
}

/// The scenarios under golden control: (name, scenario text, extra arguments of `simulate`).
fn scenarios() -> Vec<(&'static str, String, Vec<&'static str>)> {
    let paper = paper_text();
    let asym = paper.replace(r#"kind = "prescribed""#, r#"kind = "asymptotic""#);
    assert_ne!(
        asym, paper,
        "the paper example no longer names its protocol kind"
    );
    vec![
        ("paper", paper.clone(), vec![]),
        ("asymptotic", asym, vec![]),
        ("sigma0", paper, vec!["--no-disturbance"]),
        ("n50", random_balanced_scenario(50, 7, 3.2), vec![]),
    ]
}

fn sha256(path: &Path) -> String {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// Simulates one scenario and returns "scenario file" → digest for its result files and figures.
fn digests(name: &str, text: &str, extra: &[&str]) -> BTreeMap<String, String> {
    let dir = tempdir(&format!("golden-{name}"));
    let scenario = dir.join(format!("{name}.toml"));
    std::fs::write(&scenario, text).unwrap();
    let out_dir = dir.join("out");
    let (s, o) = (scenario.to_string_lossy(), out_dir.to_string_lossy());
    let mut args = vec!["simulate", &s, "--out", &o, "--quiet"];
    args.extend_from_slice(extra);
    let out = ptbc(&args, TIMEOUT);
    assert!(
        out.status.success(),
        "ptbc {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut files = vec!["metrics.csv".to_string(), "trajectory.csv".to_string()];
    let mut plots: Vec<String> = std::fs::read_dir(out_dir.join("plots"))
        .unwrap()
        .map(|e| format!("plots/{}", e.unwrap().file_name().to_string_lossy()))
        .collect();
    plots.sort();
    assert!(!plots.is_empty(), "{name}: no figures written");
    files.extend(plots);
    files
        .into_iter()
        .map(|f| (format!("{name} {f}"), sha256(&out_dir.join(&f))))
        .collect()
}

fn recorded() -> BTreeMap<String, String> {
    let text = std::fs::read_to_string(golden_file()).unwrap_or_default();
    text.lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with('#'))
        .map(|l| {
            let (digest, key) = l.split_once("  ").expect("`digest  scenario file` lines");
            (key.to_string(), digest.to_string())
        })
        .collect()
}

#[test]
fn result_files_and_figures_match_their_golden_digests() {
    let mut measured = BTreeMap::new();
    for (name, text, extra) in scenarios() {
        measured.extend(digests(name, &text, &extra));
    }
    if std::env::var_os("PTBC_BLESS_GOLDEN").is_some() {
        let mut out = String::from(
            "# SHA-256 of `ptbc simulate` result files (tests/tests/golden.rs); rewrite only with\n\
             # PTBC_BLESS_GOLDEN=1 and a commit message saying why the bytes changed.\n",
        );
        for (k, v) in &measured {
            out.push_str(&format!("{v}  {k}\n"));
        }
        std::fs::write(golden_file(), out).unwrap();
        return;
    }
    let golden = recorded();
    assert!(
        !golden.is_empty(),
        "{} is missing or empty",
        golden_file().display()
    );
    let mut diffs = Vec::new();
    for (k, v) in &golden {
        match measured.get(k) {
            Some(m) if m == v => {}
            Some(m) => diffs.push(format!("{k}: golden {v}, now {m}")),
            None => diffs.push(format!("{k}: not written any more")),
        }
    }
    for k in measured.keys().filter(|k| !golden.contains_key(*k)) {
        diffs.push(format!("{k}: new file without a golden digest"));
    }
    assert!(
        diffs.is_empty(),
        "golden digests differ:\n{}",
        diffs.join("\n")
    );
}
