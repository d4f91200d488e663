//! What `ptbc` says (issue 11, parts 5 and 6), checked on the real binary with the exact first
//! line of stderr and the exit code: log colour only on a terminal and never with NO_COLOR;
//! `-q` keeps the result in one line; toml's syntax errors keep their source line and caret;
//! --disturb errors name the flag and the value typed; `ptbc plot DIR` says what is wrong with
//! DIR and redraws a compare run; every failing condition has a note; "stays below" in words;
//! and results of another scenario are never replaced without --force.

use ptbc_numerics::scenario::PAPER_EXAMPLE;
use ptbc_tests::{bin, run_with_deadline, summary, tempdir};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

const T: Duration = Duration::from_secs(120);
const EXIT_BAD_INPUT: i32 = 2;

struct Out {
    what: String,
    code: Option<i32>,
    stdout: String,
    stderr: String,
}

impl Out {
    fn first_line(&self) -> &str {
        self.stderr.lines().next().unwrap_or("")
    }

    fn assert_ok(&self) -> &Self {
        assert_eq!(
            self.code,
            Some(0),
            "{}: stderr {}\nstdout {}",
            self.what,
            self.stderr,
            self.stdout
        );
        self
    }

    /// Exit 2, nothing on stdout, and stderr's first line exactly `first`.
    fn assert_refused(&self, first: &str) {
        assert_eq!(
            (self.code, self.first_line()),
            (Some(EXIT_BAD_INPUT), first),
            "{}: stderr {}",
            self.what,
            self.stderr
        );
        assert!(
            self.stdout.is_empty(),
            "{}: stdout {}",
            self.what,
            self.stdout
        );
    }
}

/// `ptbc ARGS` in `cwd`, without RUST_LOG or NO_COLOR from the test's environment.
fn ptbc_in(cwd: &Path, args: &[&str]) -> Out {
    let out = run_with_deadline(
        Command::new(bin("ptbc"))
            .args(args)
            .current_dir(cwd)
            .env_remove("RUST_LOG")
            .env_remove("NO_COLOR"),
        T,
    );
    Out {
        what: format!("ptbc {}", args.join(" ")),
        code: out.status.code(),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

fn s(p: &Path) -> &str {
    p.to_str().expect("a UTF-8 temporary path")
}

/// The paper's example with `old` replaced by `new` (which must occur).
fn paper_with(old: &str, new: &str) -> String {
    assert!(PAPER_EXAMPLE.contains(old), "the example lacks {old:?}");
    PAPER_EXAMPLE.replacen(old, new, 1)
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("write the scenario");
    p
}

// ---------------------------------------------------------------------------------------------
// Colour
// ---------------------------------------------------------------------------------------------

/// `ptbc ARGS` with stderr on a fresh pseudo-terminal: its exit code and what reached the
/// terminal.
fn stderr_on_a_terminal(args: &[&str], env: &[(&str, &str)]) -> (Option<i32>, String) {
    use rustix::pty::{OpenptFlags, grantpt, openpt, ptsname, unlockpt};
    let master = openpt(OpenptFlags::RDWR | OpenptFlags::NOCTTY | OpenptFlags::CLOEXEC)
        .expect("open a pseudo-terminal");
    grantpt(&master).expect("grantpt");
    unlockpt(&master).expect("unlockpt");
    let name = ptsname(&master, Vec::new()).expect("ptsname");
    let slave = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .open(name.to_str().expect("a UTF-8 pty name"))
        .expect("open the terminal side");
    let mut master = std::fs::File::from(master);
    // Reads until the last holder of the terminal side is gone (EIO).
    let reader = std::thread::spawn(move || {
        let mut buf = Vec::new();
        let mut chunk = [0u8; 4096];
        while let Ok(n) = master.read(&mut chunk) {
            if n == 0 {
                break;
            }
            buf.extend_from_slice(&chunk[..n]);
        }
        String::from_utf8_lossy(&buf).into_owned()
    });
    let mut child = {
        // The command holds the terminal side until it is dropped, right after the spawn.
        let mut cmd = Command::new(bin("ptbc"));
        cmd.args(args)
            .env_remove("RUST_LOG")
            .env_remove("NO_COLOR")
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::from(slave));
        cmd.spawn().expect("spawn ptbc")
    };
    let start = std::time::Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().expect("try_wait") {
            break st;
        }
        if start.elapsed() > T {
            let _ = child.kill();
            panic!("ptbc {args:?} on a terminal did not finish within {T:?}");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    (status.code(), reader.join().expect("terminal reader"))
}

#[test]
fn log_lines_are_coloured_only_on_a_terminal_and_never_with_no_color() {
    let dir = tempdir("msg-colour");
    let out = dir.join("out");
    let args = ["simulate", "--no-plots", "--force", "--out", s(&out)];
    let piped = ptbc_in(&dir, &args);
    piped.assert_ok();
    assert!(
        piped
            .first_line()
            .contains(" INFO simulating in one process"),
        "{}",
        piped.stderr
    );
    assert!(
        !piped.stderr.contains('\x1b'),
        "escape codes in a pipe: {:?}",
        piped.stderr
    );

    let (code, tty) = stderr_on_a_terminal(&args, &[]);
    assert_eq!(code, Some(0), "{tty}");
    assert!(tty.contains("\x1b["), "no colour on a terminal: {tty:?}");
    // no-color.org: present and not empty disables colour; empty does not.
    let (code, tty) = stderr_on_a_terminal(&args, &[("NO_COLOR", "1")]);
    assert_eq!(code, Some(0), "{tty}");
    assert!(tty.contains("simulating in one process"), "{tty:?}");
    assert!(!tty.contains('\x1b'), "colour despite NO_COLOR=1: {tty:?}");
    let (_, tty) = stderr_on_a_terminal(&args, &[("NO_COLOR", "")]);
    assert!(
        tty.contains("\x1b["),
        "NO_COLOR= (empty) must not disable colour"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------------
// -q and the summary
// ---------------------------------------------------------------------------------------------

#[test]
fn quiet_silences_the_log_and_keeps_the_result_in_one_line() {
    let dir = tempdir("msg-quiet");
    let out = dir.join("out");
    let o = ptbc_in(&dir, &["simulate", "-q", "--out", s(&out)]);
    o.assert_ok();
    assert_eq!(o.stderr, "", "-q: nothing on stderr");
    let sum = summary(&out);
    let f = |k: &str| sum[k].as_f64().expect("a number");
    assert_eq!(
        o.stdout,
        format!(
            "paper-example-1: completed; E_yhat(T-) = {:.6e}, E_y(T-) = {:.6e}; results in {}\n",
            f("e_yhat_t_minus"),
            f("e_y_t_minus"),
            out.display()
        )
    );

    // --json wins over -q: summary.json in full.
    let o = ptbc_in(
        &dir,
        &["simulate", "-q", "--json", "--no-plots", "--out", s(&out)],
    );
    o.assert_ok();
    let printed: serde_json::Value = serde_json::from_str(&o.stdout).expect("JSON on stdout");
    assert_eq!(printed["e_yhat_t_minus"], sum["e_yhat_t_minus"]);

    // Without -q: the log on stderr, the full summary on stdout, "stays below" in words.
    let o = ptbc_in(&dir, &["simulate", "--no-plots", "--out", s(&out)]);
    o.assert_ok();
    assert!(o.stderr.contains(" INFO "), "{}", o.stderr);
    let first = f("first_below_1e3");
    assert!(sum["stays_below_1e3_from"].is_null());
    let line = format!(
        "  E_y < 1e-3·E_y(0)   first at t = {first}, but does not stay below up to t = 10\n"
    );
    assert!(o.stdout.contains(&line), "lacks {line:?}:\n{}", o.stdout);
    assert!(!o.stdout.contains("null"), "{}", o.stdout);
    assert!(o.stdout.lines().count() > 5, "{}", o.stdout);

    let o = ptbc_in(&dir, &["plot", "-q", s(&out)]);
    o.assert_ok();
    assert_eq!(
        o.stdout,
        format!(
            "5 figures (PNG and SVG) in {}\n",
            out.join("plots").display()
        )
    );
    assert_eq!(o.stderr, "");

    let cmp = dir.join("cmp");
    let o = ptbc_in(&dir, &["compare", "-q", "--no-plots", "--out", s(&cmp)]);
    o.assert_ok();
    assert_eq!(o.stderr, "");
    assert_eq!(o.stdout.lines().count(), 1, "{}", o.stdout);
    assert!(
        o.stdout
            .starts_with("paper-example-1: E_yhat(T-) prescribed 1.9760e-11, asymptotic ")
            && o.stdout
                .ends_with(&format!("; results in {}\n", cmp.display())),
        "{}",
        o.stdout
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_scenario_that_does_not_stay_below_says_so_in_words() {
    // E_y never falls below 1e-6·E_y(0) with these gains (conditions 1, 3a and 3b fail).
    let dir = tempdir("msg-weak");
    let weak = paper_with("k2 = 0.8", "k2 = 0.0").replacen("alpha = 2.97", "alpha = 1.0", 1);
    assert!(
        weak.contains("alpha = 1.0"),
        "the example changed its alpha"
    );
    let file = write(&dir, "weak.toml", &weak);
    let out = dir.join("out");
    let o = ptbc_in(&dir, &["simulate", s(&file), "--out", s(&out)]);
    o.assert_ok();
    assert!(
        o.stdout
            .contains("  E_y < 1e-6·E_y(0)   never below, up to t = 10\n"),
        "{}",
        o.stdout
    );
    // A note for every failing condition, in the summary, summary.json and the figure.
    let notes: Vec<String> = summary(&out)["notes"]
        .as_array()
        .expect("notes")
        .iter()
        .map(|n| n.as_str().expect("a string").to_string())
        .collect();
    let svg = std::fs::read_to_string(out.join("plots/consensus_error.svg"))
        .expect("the figure")
        .replace("&gt;", ">")
        .replace("&lt;", "<")
        .replace("&amp;", "&");
    for (id, text) in [
        (
            "1",
            "sufficient condition 1 fails (alpha >= (λmax(CCᵀ) + λmin(CCᵀ)) / (2·λ2(L)): 1 >= 2.2192 is false)",
        ),
        (
            "3a",
            "sufficient condition 3a fails (k1 > (2 + ρ²) / λmin(CCᵀ): 3.4 > 28.125 is false)",
        ),
        (
            "3b",
            "sufficient condition 3b fails (k2 > 0: 0 > 0 is false)",
        ),
    ] {
        let note = format!(
            "{text}; convergence is not guaranteed by Theorem 1, the run shows what happens"
        );
        assert!(
            notes.contains(&note),
            "summary.json lacks {note:?}: {notes:?}"
        );
        assert!(
            o.stdout.contains(&format!("  note: {note}\n")),
            "the summary lacks the note of {id}:\n{}",
            o.stdout
        );
        let drawn = text.replace('ᵀ', "^T");
        assert!(svg.contains(&drawn), "the figure lacks {drawn:?}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------------
// Bad input
// ---------------------------------------------------------------------------------------------

#[test]
fn toml_syntax_errors_keep_the_source_line_and_the_caret() {
    let dir = tempdir("msg-toml");
    let text = paper_with("k1 = 3.4", "k1 = = 3.4");
    let line = text
        .lines()
        .position(|l| l == "k1 = = 3.4")
        .expect("the edited line")
        + 1;
    let file = write(&dir, "syntax.toml", &text);
    for cmd in ["check", "simulate", "run", "compare"] {
        let o = ptbc_in(&dir, &[cmd, s(&file)]);
        o.assert_refused(&format!(
            "error: scenario {}: TOML parse error at line {line}, column 6",
            file.display()
        ));
        let lines: Vec<&str> = o.stderr.lines().collect();
        let w = line.to_string().len();
        assert_eq!(
            lines[1..],
            [
                format!("{} |", " ".repeat(w)),
                format!("{line} | k1 = = 3.4"),
                format!("{} |      ^", " ".repeat(w)),
                "extra `=`, expected nothing".to_string(),
            ],
            "{}",
            o.stderr
        );
    }
    assert!(!dir.join("results").exists(), "nothing is written");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn disturb_errors_name_the_flag_and_the_value_typed() {
    let dir = tempdir("msg-disturb");
    for (typed, first) in [
        (
            "99",
            "error: --disturb 99: agent 99 is out of range: agents are numbered 1..=10",
        ),
        (
            "3@12.0",
            "error: --disturb 3@12.0: the onset 12 is outside the run [t0, t_end) = [0, 10)",
        ),
        (
            "3=1,2",
            "error: --disturb 3=1,2: `1,2` has 2 entries but the exosystem state d has 4 components",
        ),
        (
            "3=1e300,0,0,0",
            "error: --disturb 3=1e300,0,0,0: d1: 1e300 is beyond the supported magnitude 1e9",
        ),
    ] {
        for cmd in ["check", "simulate", "run", "compare"] {
            let o = ptbc_in(&dir, &[cmd, "--disturb", "5@1", "--disturb", typed]);
            o.assert_refused(first);
        }
    }
    // The last --disturb of an agent is the one that counts, and the one named.
    let o = ptbc_in(&dir, &["check", "--disturb", "3@1", "--disturb", "3@-1.50"]);
    o.assert_refused(
        "error: --disturb 3@-1.50: the onset -1.5 is outside the run [t0, t_end) = [0, 10)",
    );
    // An error in the file's own entry still names the file's key.
    let file = write(
        &dir,
        "own.toml",
        &format!("{PAPER_EXAMPLE}\n[[disturbance.agents]]\nid = 4\nonset = 11.0\n"),
    );
    let o = ptbc_in(&dir, &["check", s(&file), "--disturb", "3@1"]);
    o.assert_refused(&format!(
        "error: scenario {}: disturbance.agents[0].onset: 11 is outside the run [t0, t_end) = [0, 10)",
        file.display()
    ));
    assert!(!dir.join("results").exists(), "nothing is written");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn plot_says_what_is_wrong_with_its_directory_and_redraws_a_compare_run() {
    let dir = tempdir("msg-plot");
    let missing = dir.join("missing");
    ptbc_in(&dir, &["plot", s(&missing)])
        .assert_refused(&format!("error: {}: no such directory", missing.display()));
    let file = write(&dir, "a.toml", PAPER_EXAMPLE);
    ptbc_in(&dir, &["plot", s(&file)]).assert_refused(&format!(
        "error: {}: not a directory (give the results directory of a run)",
        file.display()
    ));
    let empty = dir.join("empty");
    std::fs::create_dir(&empty).unwrap();
    ptbc_in(&dir, &["plot", s(&empty)]).assert_refused(&format!(
        "error: {}: not a results directory: it has no metrics.csv and no trajectory.csv",
        empty.display()
    ));

    let run = dir.join("run");
    ptbc_in(&dir, &["simulate", "-q", "--no-plots", "--out", s(&run)]).assert_ok();
    let part = dir.join("part");
    std::fs::create_dir(&part).unwrap();
    std::fs::copy(run.join("metrics.csv"), part.join("metrics.csv")).unwrap();
    ptbc_in(&dir, &["plot", s(&part)]).assert_refused(&format!(
        "error: {}: no scenario.toml and no summary.json, so the scenario's T is unknown",
        part.display()
    ));
    std::fs::copy(run.join("scenario.toml"), part.join("scenario.toml")).unwrap();
    let o = ptbc_in(&dir, &["plot", s(&part)]);
    o.assert_ok();
    assert_eq!(
        o.first_line(),
        format!(
            "warning: figure not drawn: yhat: {} has no trajectory.csv",
            part.display()
        )
    );
    assert_eq!(o.stderr.lines().count(), 4, "{}", o.stderr);
    assert!(part.join("plots/consensus_error.png").is_file());

    // A compare run: both halves and the comparison, the same bytes as `ptbc compare` drew.
    let cmp = dir.join("cmp");
    ptbc_in(&dir, &["compare", "-q", "--no-plots", "--out", s(&cmp)]).assert_ok();
    let drawn = std::fs::read(cmp.join("compare.png")).expect("compare.png");
    std::fs::remove_file(cmp.join("compare.png")).unwrap();
    let o = ptbc_in(&dir, &["plot", s(&cmp)]);
    o.assert_ok();
    assert_eq!(o.stdout.lines().count(), 22, "{}", o.stdout);
    assert_eq!(
        std::fs::read(cmp.join("compare.png")).expect("compare.png redrawn"),
        drawn
    );
    for half in ["prescribed", "asymptotic"] {
        assert!(cmp.join(half).join("plots/yhat.png").is_file(), "{half}");
    }
    std::fs::remove_dir_all(cmp.join("asymptotic")).unwrap();
    ptbc_in(&dir, &["plot", s(&cmp)]).assert_refused(&format!(
        "error: {} holds compare.json of `ptbc compare`, but {}: no such directory",
        cmp.display(),
        cmp.join("asymptotic").display()
    ));
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------------
// Results of another scenario (part 6)
// ---------------------------------------------------------------------------------------------

fn bytes(dir: &Path) -> Vec<(String, Vec<u8>)> {
    ["scenario.toml", "metrics.csv", "summary.json"]
        .iter()
        .map(|f| {
            (
                f.to_string(),
                std::fs::read(dir.join(f)).expect("a result file"),
            )
        })
        .collect()
}

#[test]
fn results_of_another_scenario_are_never_replaced_without_force() {
    let cwd = tempdir("msg-overwrite");
    let default = Path::new("results/paper-example-1");
    ptbc_in(&cwd, &["simulate", "-q", "--no-plots"]).assert_ok();
    let before = bytes(&cwd.join(default));
    // An edited copy keeps the example's name: by default its results go to results/<stem>.
    write(&cwd, "my.toml", &paper_with("k1 = 3.4", "k1 = 3.5"));
    let o = ptbc_in(&cwd, &["simulate", "my.toml", "-q", "--no-plots"]);
    o.assert_ok();
    assert!(
        o.stdout.ends_with("; results in results/my\n"),
        "{}",
        o.stdout
    );

    let refused = |what: &str, at: &str| {
        format!(
            "error: {what}: it holds the results of a different scenario (its scenario.toml differs from this run's at {at}); give another --out, or --force to replace them"
        )
    };
    for cmd in ["simulate", "run"] {
        ptbc_in(&cwd, &[cmd, "my.toml", "--out", "results/paper-example-1"])
            .assert_refused(&refused("--out results/paper-example-1", "protocol.k1"));
    }
    // The default directory of the example with a --disturb is the example's own.
    ptbc_in(&cwd, &["simulate", "--disturb", "3@1"]).assert_refused(&refused(
        "results/paper-example-1 (the default --out)",
        "disturbance.agents[2].onset",
    ));
    assert_eq!(
        bytes(&cwd.join(default)),
        before,
        "the results were touched"
    );
    // The same scenario again, from the embedded text or a copy of it: allowed.
    write(&cwd, "copy.toml", PAPER_EXAMPLE);
    for args in [
        vec!["simulate", "-q", "--no-plots"],
        vec![
            "simulate",
            "copy.toml",
            "-q",
            "--no-plots",
            "--out",
            "results/paper-example-1",
        ],
    ] {
        ptbc_in(&cwd, &args).assert_ok();
    }
    // Results of an earlier ptbc, whose scenario.toml did not state a key this one writes with
    // its default (`solver.tolerance`): the same scenario, allowed. A changed value of that
    // key is still another scenario.
    let earlier = cwd.join(default).join("scenario.toml");
    let text = std::fs::read_to_string(&earlier).expect("scenario.toml");
    let line = text
        .lines()
        .find(|l| l.starts_with("tolerance = "))
        .expect("a tolerance line")
        .to_owned();
    std::fs::write(&earlier, text.replace(&format!("{line}\n"), "")).expect("edit");
    ptbc_in(&cwd, &["simulate", "-q", "--no-plots"]).assert_ok();
    std::fs::write(&earlier, text.replace(&line, "tolerance = 1e-6")).expect("edit");
    ptbc_in(&cwd, &["simulate", "-q", "--no-plots"]).assert_refused(&refused(
        "results/paper-example-1 (the default --out)",
        "solver.tolerance",
    ));
    // --force replaces them.
    ptbc_in(
        &cwd,
        &[
            "simulate",
            "my.toml",
            "-q",
            "--no-plots",
            "--out",
            "results/paper-example-1",
            "--force",
        ],
    )
    .assert_ok();
    let now = std::fs::read_to_string(cwd.join(default).join("scenario.toml")).unwrap();
    assert!(now.contains("k1 = 3.5"), "{now}");

    // Results without their scenario.toml are of an unknown scenario.
    let torn = cwd.join("torn");
    std::fs::create_dir(&torn).unwrap();
    std::fs::copy(cwd.join("results/my/metrics.csv"), torn.join("metrics.csv")).unwrap();
    ptbc_in(&cwd, &["simulate", "--out", "torn"]).assert_refused(
        "error: --out torn: it holds results (metrics.csv) without a readable scenario.toml, of an unknown scenario; give another --out, or --force to replace them",
    );

    // compare: its own kind of directory, checked half by half.
    ptbc_in(&cwd, &["compare", "-q", "--no-plots"]).assert_ok();
    assert!(
        cwd.join("results/paper-example-1-compare/compare.json")
            .is_file()
    );
    ptbc_in(&cwd, &["compare", "my.toml", "--out", "results/paper-example-1-compare"])
        .assert_refused(
            "error: --out results/paper-example-1-compare: prescribed/ holds the results of a different scenario (its scenario.toml differs from this run's at protocol.k1); give another --out, or --force to replace them",
        );
    ptbc_in(&cwd, &["compare", "my.toml", "--out", "results/my"]).assert_refused(
        "error: --out results/my: it holds the results of a single run (`ptbc run` or `ptbc simulate`), not of `ptbc compare`; give another --out, or --force to replace them",
    );
    ptbc_in(&cwd, &["simulate", "--out", "results/paper-example-1-compare"]).assert_refused(
        "error: --out results/paper-example-1-compare: it holds the results of `ptbc compare`; give another --out, or --force to replace them",
    );
    let o = ptbc_in(&cwd, &["compare", "my.toml", "-q", "--no-plots"]);
    o.assert_ok();
    assert!(
        o.stdout.ends_with("; results in results/my-compare\n"),
        "{}",
        o.stdout
    );
    let _ = std::fs::remove_dir_all(&cwd);
}

/// Stdout closed before the command writes to it (`ptbc … | head` whose reader has gone): no
/// panic, nothing about it on stderr, and the command's own exit code, 0 for a success.
#[test]
fn a_closed_stdout_ends_the_output_quietly() {
    let dir = tempdir("broken-pipe");
    let path = |name: &str| dir.join(name).to_string_lossy().into_owned();
    let (run, sim, cmp, swp) = (path("run"), path("sim"), path("cmp"), path("swp"));
    let cases: Vec<Vec<&str>> = vec![
        vec!["example"],
        vec!["--help"],
        vec!["check"],
        vec!["check", "--json"],
        vec!["simulate", "--out", &sim],
        vec!["plot", &sim],
        vec!["run", "--out", &run, "--no-plots"],
        vec!["run", "--out", &run, "--no-plots", "--json"],
        vec!["compare", "--out", &cmp, "--no-plots"],
        vec!["clean", "--dry-run"],
        vec![
            "sweep",
            "--set",
            "protocol.T=2,3",
            "--out",
            &swp,
            "--no-plots",
        ],
    ];
    for args in cases {
        let (reader, writer) = std::io::pipe().expect("pipe");
        drop(reader);
        let mut child = Command::new(bin("ptbc"))
            .args(&args)
            .stdin(Stdio::null())
            .stdout(writer)
            .stderr(Stdio::piped())
            .spawn()
            .expect("spawn ptbc");
        let mut stderr = child.stderr.take().expect("stderr");
        let err = std::thread::spawn(move || {
            let mut s = String::new();
            let _ = stderr.read_to_string(&mut s);
            s
        });
        let deadline = std::time::Instant::now() + T;
        let status = loop {
            if let Some(s) = child.try_wait().expect("try_wait") {
                break s;
            }
            if std::time::Instant::now() > deadline {
                let _ = child.kill();
                panic!("ptbc {args:?} did not end within {T:?} with stdout closed");
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let stderr = err.join().expect("stderr reader");
        assert_eq!(status.code(), Some(0), "ptbc {args:?}: {status}\n{stderr}");
        for bad in ["panicked", "Broken pipe", "broken pipe", "failed printing"] {
            assert!(
                !stderr.contains(bad),
                "ptbc {args:?} said {bad:?}:\n{stderr}"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
