//! A results directory describes exactly one run. Before `run`, `simulate` or `compare` write
//! into a directory, every file that ptbc writes there ([`MANIFEST`], with the temporary names
//! of its atomic writes) is removed, so nothing of an earlier run stays beside the new one —
//! not its figures (`--no-plots`), its `run.json` or the halves of a `compare`. Files that
//! ptbc does not write are left alone, and so is a directory that still holds some.

use crate::error::BadInput;
use anyhow::Result;
use std::path::Path;

/// The files ptbc writes into a results directory, in any mode.
const MANIFEST: [&str; 11] = [
    "metrics.csv",
    "links.csv",
    "run.mcap",
    "trajectory.csv",
    "initial_conditions.json",
    "scenario.toml",
    "summary.json",
    "run.json",
    "compare.json",
    "compare.png",
    "compare.svg",
];

/// Subdirectories ptbc writes: the figures, and the two runs of `compare` (each a results
/// directory of its own).
const FIGURES_DIR: &str = "plots";
const COMPARE_RUNS: [&str; 2] = ["prescribed", "asymptotic"];

/// Removes what an earlier ptbc run wrote into `dir`; returns how many files it removed.
pub fn clear_earlier_run(dir: &Path) -> Result<usize> {
    let mut removed = clear_run_files(dir)?;
    for sub in COMPARE_RUNS {
        let sub = dir.join(sub);
        if sub.is_dir() {
            removed += clear_run_files(&sub)?;
            remove_dir_if_empty(&sub);
        }
    }
    if removed > 0 {
        tracing::debug!(
            "{}: removed {removed} files of an earlier run",
            dir.display()
        );
    }
    Ok(removed)
}

/// The files of one run in `dir` and its figures.
fn clear_run_files(dir: &Path) -> Result<usize> {
    let mut removed = 0;
    for name in MANIFEST {
        removed += remove(&dir.join(name))?;
        removed += remove(&dir.join(format!(".{name}.tmp")))?;
    }
    let plots = dir.join(FIGURES_DIR);
    if plots.is_dir() {
        for stem in crate::plot::FIGURES {
            for ext in ["png", "svg"] {
                let name = format!("{stem}.{ext}");
                removed += remove(&plots.join(&name))?;
                removed += remove(&plots.join(format!(".{name}.tmp")))?;
            }
        }
        remove_dir_if_empty(&plots);
    }
    Ok(removed)
}

fn remove(path: &Path) -> Result<usize> {
    match std::fs::remove_file(path) {
        Ok(()) => Ok(1),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(0),
        Err(e) => Err(BadInput(format!(
            "--out: cannot remove {} of an earlier run: {e}",
            path.display()
        ))
        .into()),
    }
}

/// A directory that held only ptbc's files goes with them; one with other files stays.
fn remove_dir_if_empty(dir: &Path) {
    let _ = std::fs::remove_dir(dir);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_the_files_ptbc_writes_are_removed() {
        let dir = std::env::temp_dir().join(format!("ptbc-results-dir-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        for sub in ["plots", "prescribed/plots", "asymptotic", "notes"] {
            std::fs::create_dir_all(dir.join(sub)).unwrap();
        }
        let ours = [
            "metrics.csv",
            "run.json",
            ".summary.json.tmp",
            "plots/yhat.png",
            "plots/control.svg",
            "prescribed/summary.json",
            "prescribed/plots/consensus_error.png",
            "asymptotic/trajectory.csv",
            "compare.png",
        ];
        let theirs = ["my-notes.txt", "notes/a.md", "plots/mine.png"];
        for f in ours.iter().chain(&theirs) {
            std::fs::write(dir.join(f), b"x").unwrap();
        }
        assert_eq!(clear_earlier_run(&dir).unwrap(), ours.len());
        for f in ours {
            assert!(!dir.join(f).exists(), "{f} stayed");
        }
        for f in theirs {
            assert!(dir.join(f).exists(), "{f} was removed");
        }
        assert!(!dir.join("prescribed").exists() && !dir.join("asymptotic").exists());
        assert!(dir.join("plots").is_dir(), "plots/ still holds mine.png");
        assert_eq!(clear_earlier_run(&dir).unwrap(), 0);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
