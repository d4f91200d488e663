//! Bad input to the real `ptbc` binary: every file of tests/scenarios/bad/, generated files (empty,
//! binary, 100 MB, a device), and bad command lines must end with exit code 2 and one paragraph
//! on stderr that names the problem — never a panic — and nothing written to --out. The one
//! exception to "one line" is toml's own message, which keeps its source line and caret.
//!
//! Also a property test of the library: random mutations of the paper example's TOML never make
//! parsing, validation or the clock panic.

use proptest::prelude::*;
use ptbc_numerics::scenario::{PAPER_EXAMPLE, ScenarioErrorKind};
use ptbc_numerics::{Clock, Scenario};
use ptbc_tests::{bin, tempdir};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const EXIT_BAD_INPUT: i32 = 2;
const TIMEOUT: Duration = Duration::from_secs(60);

// ---------------------------------------------------------------------------------------------
// Running ptbc
// ---------------------------------------------------------------------------------------------

struct Outcome {
    what: String,
    code: Option<i32>,
    stdout: String,
    stderr: String,
}

/// Runs `ptbc ARGS` with a deadline, reading both pipes while it runs (a child blocked on a full
/// pipe would otherwise look like a hang). RUST_BACKTRACE=1 so that a panic could not hide.
fn ptbc(args: &[&str]) -> Outcome {
    let mut child = Command::new(bin("ptbc"))
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .env_remove("RUST_LOG")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn ptbc");
    let drain = |mut pipe: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut buf = Vec::new();
            let _ = pipe.read_to_end(&mut buf);
            String::from_utf8_lossy(&buf).into_owned()
        })
    };
    let out = drain(Box::new(child.stdout.take().expect("stdout")));
    let err = drain(Box::new(child.stderr.take().expect("stderr")));
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().expect("try_wait") {
            break status;
        }
        if start.elapsed() > TIMEOUT {
            let _ = child.kill();
            let _ = child.wait();
            panic!(
                "ptbc {args:?} did not finish within {TIMEOUT:?}; stderr so far: {}",
                err.join().unwrap_or_default()
            );
        }
        std::thread::sleep(Duration::from_millis(5));
    };
    Outcome {
        what: format!("ptbc {}", args.join(" ")),
        code: status.code(),
        stdout: out.join().expect("stdout reader"),
        stderr: err.join().expect("stderr reader"),
    }
}

/// What is wrong with a bad-input outcome, if anything: exit code 2, nothing on stdout, and on
/// stderr one line `error: …` containing `expect`, with no trace of a panic.
fn bad_input_problems(o: &Outcome, expect: &str) -> Vec<String> {
    let mut problems = Vec::new();
    if o.code != Some(EXIT_BAD_INPUT) {
        problems.push(format!("exit code {:?}, expected {EXIT_BAD_INPUT}", o.code));
    }
    for trace in [
        "panicked",
        "RUST_BACKTRACE",
        "stack backtrace",
        "overflowed its stack",
        "fatal runtime error",
        "memory allocation",
    ] {
        if o.stderr.contains(trace) {
            problems.push(format!("stderr shows {trace:?}"));
        }
    }
    let lines: Vec<&str> = o.stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    if lines
        .first()
        .is_some_and(|l| l.contains(": TOML parse error at line "))
    {
        // toml's own message keeps its excerpt: the source line, a caret under the problem,
        // what is wrong; nothing else.
        let caret = lines
            .iter()
            .any(|l| l.trim_start().starts_with('|') && l.trim_end().ends_with('^'));
        if !caret || !(4..=6).contains(&lines.len()) || lines.len() != o.stderr.lines().count() {
            problems.push(format!(
                "a TOML parse error of {} lines, expected the position, the source line with a caret under it and the problem",
                o.stderr.lines().count()
            ));
        }
    } else if lines.len() != 1 || o.stderr.trim_end().contains('\n') {
        problems.push(format!(
            "stderr is {} lines, expected one paragraph on one line",
            o.stderr.trim_end().lines().count()
        ));
    }
    if !o.stderr.starts_with("error: ") {
        problems.push("stderr does not start with `error: `".into());
    }
    if !o.stderr.contains(expect) {
        problems.push(format!("stderr lacks {expect:?}"));
    }
    if o.stderr.len() > 4096 {
        problems.push(format!("stderr is {} bytes long", o.stderr.len()));
    }
    if !o.stdout.is_empty() {
        problems.push("stdout is not empty".into());
    }
    problems
}

fn describe(o: &Outcome, problems: &[String]) -> String {
    let shown: String = o.stderr.chars().take(1500).collect();
    format!(
        "{}: {}\n    stderr: {}",
        o.what,
        problems.join("; "),
        shown.trim_end().replace('\n', "\n            ")
    )
}

fn assert_bad_input(o: &Outcome, expect: &str) {
    let problems = bad_input_problems(o, expect);
    assert!(problems.is_empty(), "{}", describe(o, &problems));
}

/// Nothing may exist at `out` (ptbc must refuse before it creates anything).
fn assert_not_written(out: &Path, what: &str) -> Option<String> {
    out.exists().then(|| {
        let entries: Vec<String> = std::fs::read_dir(out)
            .map(|d| {
                d.filter_map(|e| e.ok())
                    .map(|e| e.file_name().to_string_lossy().into_owned())
                    .collect()
            })
            .unwrap_or_default();
        format!(
            "{what}: {} was created (holding {entries:?})",
            out.display()
        )
    })
}

/// `ptbc check FILE` and `ptbc simulate FILE --out DIR` both refuse FILE naming `expect`, and
/// DIR is never created. Returns the problems found.
fn refuse_both(file: &Path, expect: &str, scratch: &Path) -> Vec<String> {
    let file_s = file.to_string_lossy().into_owned();
    let stem = file
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "input".into());
    let out = scratch.join(format!("out-{stem}"));
    let out_s = out.to_string_lossy().into_owned();
    let mut failures = Vec::new();
    for args in [
        vec!["check", file_s.as_str()],
        vec!["simulate", file_s.as_str(), "--out", out_s.as_str()],
    ] {
        let o = ptbc(&args);
        let problems = bad_input_problems(&o, expect);
        if !problems.is_empty() {
            failures.push(describe(&o, &problems));
        }
        if let Some(p) = assert_not_written(&out, &o.what) {
            failures.push(p);
        }
    }
    failures
}

// ---------------------------------------------------------------------------------------------
// The corpus
// ---------------------------------------------------------------------------------------------

fn corpus_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("scenarios/bad")
}

/// (file, expected substring) for every file of the corpus; each file starts with
/// `# expect: SUBSTRING` and then a comment line saying what is wrong.
fn corpus() -> Vec<(PathBuf, String)> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(corpus_dir())
        .expect("tests/scenarios/bad exists")
        .map(|e| e.expect("directory entry").path())
        .filter(|p| p.extension().is_some_and(|e| e == "toml"))
        .collect();
    files.sort();
    files
        .into_iter()
        .map(|path| {
            let text = std::fs::read_to_string(&path).expect("corpus files are text");
            let mut lines = text.lines();
            let expect = lines
                .next()
                .and_then(|l| l.strip_prefix("# expect: "))
                .unwrap_or_else(|| {
                    panic!("{}: the first line must be `# expect: …`", path.display())
                })
                .to_string();
            assert!(
                lines
                    .next()
                    .is_some_and(|l| l.starts_with("# ") && l.len() > 4),
                "{}: the second line must be a comment saying what is wrong",
                path.display()
            );
            assert!(
                !expect.trim().is_empty(),
                "{}: empty expectation",
                path.display()
            );
            (path, expect)
        })
        .collect()
}

#[test]
fn the_corpus_is_large_and_each_file_has_one_problem_stated() {
    let files = corpus();
    assert!(
        files.len() >= 30,
        "only {} files in tests/scenarios/bad",
        files.len()
    );
    // Stripped of its header, no file is valid: each is refused by the library too, with the
    // message the file expects.
    for (path, expect) in &files {
        let text = std::fs::read_to_string(path).unwrap();
        match Scenario::from_toml_str(&text, "corpus") {
            Ok(s) => {
                let err = Clock::new(&s)
                    .err()
                    .unwrap_or_else(|| panic!("{} is a valid scenario", path.display()));
                assert!(
                    err.to_string().contains(expect.as_str()),
                    "{}: {err}",
                    path.display()
                );
            }
            Err(e) => assert!(
                e.to_string().contains(expect.as_str()),
                "{}: {e}",
                path.display()
            ),
        }
    }
}

#[test]
fn every_corpus_file_is_refused_by_check_and_simulate() {
    let scratch = tempdir("bad-corpus");
    let files = corpus();
    let mut failures = Vec::new();
    // Two workers: the files are independent and each run is short.
    let (a, b): (Vec<_>, Vec<_>) = files.iter().enumerate().partition(|(i, _)| i % 2 == 0);
    std::thread::scope(|s| {
        let handles: Vec<_> = [a, b]
            .into_iter()
            .map(|part| {
                let scratch = &scratch;
                s.spawn(move || {
                    part.into_iter()
                        .flat_map(|(_, (path, expect))| refuse_both(path, expect, scratch))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        for h in handles {
            failures.extend(h.join().expect("worker"));
        }
    });
    let _ = std::fs::remove_dir_all(&scratch);
    assert!(
        failures.is_empty(),
        "{} of {} corpus runs misbehaved:\n{}",
        failures.len(),
        2 * files.len(),
        failures.join("\n")
    );
}

// ---------------------------------------------------------------------------------------------
// Generated files (not in git)
// ---------------------------------------------------------------------------------------------

fn refuse_generated(name: &str, contents: &[u8], expect: &str) {
    let dir = tempdir(&format!("bad-{name}"));
    let file = dir.join(name);
    std::fs::write(&file, contents).expect("write the generated file");
    let failures = refuse_both(&file, expect, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn an_empty_file_is_refused() {
    refuse_generated("empty.toml", b"", "missing field `name`");
}

#[test]
fn binary_garbage_is_refused() {
    // Seeded bytes with a PNG-like header: not UTF-8.
    let mut rng = ptbc_numerics::rng::SplitMix64::new(0xBAD);
    let mut bytes = vec![0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A, 0xFF, 0xFE];
    bytes.extend((0..4096).map(|_| (rng.next_u64() >> 56) as u8));
    refuse_generated("garbage.toml", &bytes, "not valid UTF-8 text (byte 0)");
}

#[test]
fn nul_bytes_and_control_characters_are_refused() {
    let mut text = PAPER_EXAMPLE.as_bytes().to_vec();
    let at = text.len() / 2;
    text.splice(at..at, [0u8, 1, 2, 0x1b, b'[', b'2', b'J', 0]);
    refuse_generated("nul.toml", &text, "TOML parse error");
}

#[test]
fn a_truncated_utf8_sequence_is_refused() {
    let mut text = PAPER_EXAMPLE.as_bytes().to_vec();
    text.extend([0xE2, 0x82]);
    refuse_generated(
        "truncated-utf8.toml",
        &text,
        &format!("not valid UTF-8 text (byte {})", PAPER_EXAMPLE.len()),
    );
}

#[test]
fn a_100_mb_file_is_refused_without_reading_it() {
    let dir = tempdir("bad-huge");
    let file = dir.join("huge.toml");
    {
        use std::io::Write;
        let mut w = std::io::BufWriter::new(std::fs::File::create(&file).expect("create"));
        w.write_all(PAPER_EXAMPLE.as_bytes()).unwrap();
        let line = format!("# {}\n", "x".repeat(1021));
        for _ in 0..100 * 1024 {
            w.write_all(line.as_bytes()).unwrap();
        }
        w.flush().unwrap();
    }
    let size = std::fs::metadata(&file).unwrap().len();
    assert!(size > 100 * 1024 * 1024);
    let start = Instant::now();
    let failures = refuse_both(&file, &format!("the file is {size} bytes"), &dir);
    let took = start.elapsed();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    assert!(took < Duration::from_secs(10), "refusing took {took:?}");
}

#[test]
fn a_device_that_never_ends_is_refused() {
    let zero = Path::new("/dev/zero");
    if !zero.exists() {
        return;
    }
    let dir = tempdir("bad-dev-zero");
    let failures = refuse_both(zero, "more than 16777216 bytes", &dir);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn a_missing_file_and_a_directory_are_refused() {
    let dir = tempdir("bad-paths");
    let missing = dir.join("no-such-scenario.toml");
    let mut failures = refuse_both(&missing, "cannot read the file", &dir);
    failures.extend(refuse_both(&dir, "cannot read the file", &dir));
    let _ = std::fs::remove_dir_all(&dir);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

// ---------------------------------------------------------------------------------------------
// Bad command lines
// ---------------------------------------------------------------------------------------------

/// clap's own errors (unknown flags, values its parser refuses) put a usage hint after the
/// message; the message itself is the first paragraph and must name the problem.
fn assert_clap_error(o: &Outcome, expect: &str) {
    assert_eq!(o.code, Some(EXIT_BAD_INPUT), "{}: {}", o.what, o.stderr);
    let first = o.stderr.split("\n\n").next().unwrap_or_default();
    assert!(
        first.starts_with("error: ") && first.contains(expect),
        "{}: the first paragraph lacks {expect:?}: {}",
        o.what,
        o.stderr
    );
    for trace in ["panicked", "RUST_BACKTRACE", "stack backtrace"] {
        assert!(!o.stderr.contains(trace), "{}: {}", o.what, o.stderr);
    }
    assert!(o.stdout.is_empty(), "{}: stdout {}", o.what, o.stdout);
}

#[test]
fn unknown_flags_and_subcommands_are_refused() {
    for (args, expect) in [
        (vec!["simulate", "--bogus"], "'--bogus'"),
        (vec!["check", "--frobnicate=3"], "'--frobnicate'"),
        (vec!["simulate", "--out"], "--out"),
        (vec!["frobnicate"], "'frobnicate'"),
        (vec!["check", "a.toml", "b.toml"], "'b.toml'"),
    ] {
        assert_clap_error(&ptbc(&args), expect);
    }
}

#[test]
fn bad_disturb_values_are_refused_and_nothing_is_written() {
    let dir = tempdir("bad-disturb");
    let out = dir.join("out");
    let out_s = out.to_string_lossy().into_owned();
    // Values clap parses but the scenario refuses: one line naming the flag and the value as
    // typed (not the scenario entry it became), exit 2.
    for (disturb, expect) in [
        (
            "99",
            "--disturb 99: agent 99 is out of range: agents are numbered 1..=10",
        ),
        ("11@1.0", "--disturb 11@1.0: agent 11 is out of range"),
        (
            "3=1,2",
            "--disturb 3=1,2: `1,2` has 2 entries but the exosystem state d has 4 components",
        ),
        (
            "3=1,2,3,4,5",
            "--disturb 3=1,2,3,4,5: `1,2,3,4,5` has 5 entries",
        ),
        ("3@12", "--disturb 3@12: the onset 12 is outside the run"),
        (
            "3@-1.0",
            "--disturb 3@-1.0: the onset -1 is outside the run",
        ),
    ] {
        for cmd in ["simulate", "check"] {
            let args: Vec<&str> = if cmd == "simulate" {
                vec![cmd, "--disturb", disturb, "--out", &out_s]
            } else {
                vec![cmd, "--disturb", disturb]
            };
            let o = ptbc(&args);
            assert_bad_input(&o, expect);
            assert!(
                !o.stderr.contains("disturbance.agents"),
                "{}: {}",
                o.what,
                o.stderr
            );
            assert!(!out.exists(), "{}: {} was created", o.what, out.display());
        }
    }
    // Values clap's parser refuses with our message.
    for (disturb, expect) in [
        ("x", "`x`: the agent must be a positive integer"),
        ("0", "`0`: agents are numbered from 1"),
        ("3@soon", "the onset `soon` is not a finite number"),
        ("3@nan", "is not a finite number"),
        (
            "3=1,x,2,3",
            "`x` in the exosystem state is not a finite number",
        ),
        ("3=", "in the exosystem state is not a finite number"),
    ] {
        let o = ptbc(&["simulate", "--disturb", disturb, "--out", &out_s]);
        assert_clap_error(&o, expect);
        assert!(!out.exists(), "{}: {} was created", o.what, out.display());
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_unwritable_out_is_refused_before_anything_is_written() {
    let dir = tempdir("bad-out");
    let file = dir.join("a-regular-file");
    std::fs::write(&file, b"keep me\n").unwrap();
    let under = file.join("results");
    let under_s = under.to_string_lossy().into_owned();
    let file_s = file.to_string_lossy().into_owned();
    let deeper = file.join("a/b/c");
    let deeper_s = deeper.to_string_lossy().into_owned();

    let o = ptbc(&["simulate", "--out", &under_s]);
    assert_bad_input(&o, &format!("--out {under_s}"));
    let o = ptbc(&["simulate", "--out", &deeper_s]);
    assert_bad_input(&o, "cannot create the directory");
    let o = ptbc(&["simulate", "--out", &file_s]);
    assert_bad_input(&o, "exists and is not a directory");
    assert_eq!(
        std::fs::read(&file).unwrap(),
        b"keep me\n",
        "the file was touched"
    );
    let listing: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        listing.len(),
        1,
        "something was written beside it: {listing:?}"
    );
    // A bad scenario with a bad --out: the scenario is the first problem named.
    let bad = corpus_dir().join("h-two.toml");
    let o = ptbc(&["simulate", &bad.to_string_lossy(), "--out", &under_s]);
    assert_bad_input(&o, "protocol.h");
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------------------------
// Property test: mutations of the paper example never panic
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone)]
enum Mutation {
    /// XOR one byte (the text may stop being UTF-8; it is then read lossily).
    FlipByte {
        at: usize,
        xor: u8,
    },
    DeleteLine(usize),
    DuplicateLine(usize),
    SwapLines(usize, usize),
    /// Replace the n-th number of the text: an integer by `int`, any other number by `float`
    /// (mostly; sometimes the other way round, a type error).
    Number {
        nth: usize,
        int: String,
        float: String,
        swap: bool,
    },
    InsertLine {
        at: usize,
        line: String,
    },
    Truncate(usize),
}

fn integers_strategy() -> impl Strategy<Value = String> {
    prop_oneof![
        4 => (0u32..24).prop_map(|v| v.to_string()),
        1 => prop::sample::select(vec![
            "-1", "2000", "2001", "1000000", "10000000", "100000000", "100000001",
            "4294967296", "9223372036854775807", "18446744073709551615", "18446744073709551616",
        ])
        .prop_map(str::to_string),
        1 => any::<i64>().prop_map(|v| v.to_string()),
    ]
}

fn floats_strategy() -> impl Strategy<Value = String> {
    prop_oneof![
        prop::sample::select(vec![
            "nan",
            "inf",
            "-inf",
            "+inf",
            "0",
            "-0.0",
            "-1",
            "1",
            "2",
            "3.0",
            "2.9999999999",
            "1e9",
            "1e10",
            "-1e9",
            "1e308",
            "-1e308",
            "1.7976931348623157e308",
            "1e-308",
            "5e-324",
            "4294967296",
            "9223372036854775807",
            "18446744073709551615",
            "18446744073709551616",
            "1000000",
            "2001",
            "0.5",
            "1e-12",
            "64",
            "65",
        ])
        .prop_map(str::to_string),
        any::<f64>().prop_map(|v| format!("{v:?}")),
        any::<i64>().prop_map(|v| v.to_string()),
        (0u32..40).prop_map(|v| v.to_string()),
    ]
}

fn lines_strategy() -> impl Strategy<Value = String> {
    prop::sample::select(vec![
        "[network]",
        "[solver]",
        "[protocol]",
        "agents = 3",
        "groups = [[1], [2]]",
        "edges = []",
        "x = [",
        "sign = -1",
        "[[disturbance.agents]]",
        "[[initial.agents]]",
        "id = 1",
        "id = 11",
        "onset = 2.9999999999999",
        "d0 = [1, 2]",
        "x0 = [1e300, 0, 0]",
        "kind = \"asymptotic\"",
        "scheme = \"euler\"",
        "dt = 1e-9",
        "dtau = 1e-300",
        "tau_max = 40",
        "step_scale = 1e9",
        "record_interval = 1e-300",
        "enabled = false",
        "max_steps = 1",
        "t0 = 1e8",
        "f = [\"x1^x2^x3\", \"exp(exp(x1))\", \"1/(x1 - x1)\"]",
        "f = [\"((((((((x1))))))))\", \"-----x2\", \"sin sin x3\"]",
        "C = [[1e9, 1e9, 1e9]]",
        "K = [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]]",
        "name = \"../../x\"",
        "\u{0}",
        "\"\"\"",
        "{ between = [1, 1] },",
    ])
    .prop_map(str::to_string)
}

fn mutation_strategy() -> impl Strategy<Value = Mutation> {
    // Numbers weigh most: they keep the text valid TOML and so reach validation and the clock;
    // the others mostly test the parser.
    prop_oneof![
        6 => (any::<usize>(), integers_strategy(), floats_strategy(), prop::bool::weighted(0.1))
            .prop_map(|(nth, int, float, swap)| Mutation::Number { nth, int, float, swap }),
        2 => (any::<usize>(), lines_strategy()).prop_map(|(at, line)| Mutation::InsertLine { at, line }),
        1 => (any::<usize>(), 1u8..=255).prop_map(|(at, xor)| Mutation::FlipByte { at, xor }),
        1 => any::<usize>().prop_map(Mutation::DeleteLine),
        1 => any::<usize>().prop_map(Mutation::DuplicateLine),
        1 => (any::<usize>(), any::<usize>()).prop_map(|(a, b)| Mutation::SwapLines(a, b)),
        1 => any::<usize>().prop_map(Mutation::Truncate),
    ]
}

/// Byte ranges of the numbers in `text` (digits with an optional sign, fraction and exponent).
fn number_spans(text: &str) -> Vec<(usize, usize)> {
    let b = text.as_bytes();
    let mut spans = Vec::new();
    let mut i = 0;
    while i < b.len() {
        let starts_number = b[i].is_ascii_digit()
            || (matches!(b[i], b'-' | b'+') && b.get(i + 1).is_some_and(u8::is_ascii_digit));
        let in_word = i > 0 && (b[i - 1].is_ascii_alphanumeric() || b[i - 1] == b'_');
        if starts_number && !in_word {
            let start = i;
            i += 1;
            while i < b.len()
                && (b[i].is_ascii_digit()
                    || b[i] == b'.'
                    || b[i] == b'e'
                    || b[i] == b'E'
                    || (matches!(b[i], b'-' | b'+') && matches!(b[i - 1], b'e' | b'E')))
            {
                i += 1;
            }
            spans.push((start, i));
        } else {
            i += 1;
        }
    }
    spans
}

fn mutate(text: &str, mutations: &[Mutation]) -> String {
    let mut text = text.to_string();
    for m in mutations {
        let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
        let line_count = lines.len().max(1);
        text = match m {
            Mutation::FlipByte { at, xor } => {
                let mut bytes = text.into_bytes();
                if !bytes.is_empty() {
                    let k = at % bytes.len();
                    bytes[k] ^= xor;
                }
                String::from_utf8_lossy(&bytes).into_owned()
            }
            Mutation::DeleteLine(k) => {
                if !lines.is_empty() {
                    lines.remove(k % line_count);
                }
                lines.join("\n")
            }
            Mutation::DuplicateLine(k) => {
                if !lines.is_empty() {
                    let line = lines[k % line_count].clone();
                    lines.insert(k % line_count, line);
                }
                lines.join("\n")
            }
            Mutation::SwapLines(a, b) => {
                if !lines.is_empty() {
                    lines.swap(a % line_count, b % line_count);
                }
                lines.join("\n")
            }
            Mutation::Number {
                nth,
                int,
                float,
                swap,
            } => {
                let spans = number_spans(&text);
                if spans.is_empty() {
                    text
                } else {
                    let (s, e) = spans[nth % spans.len()];
                    let integer = text[s..e].bytes().all(|b| b.is_ascii_digit() || b == b'-');
                    let with = if integer != *swap { int } else { float };
                    format!("{}{with}{}", &text[..s], &text[e..])
                }
            }
            Mutation::InsertLine { at, line } => {
                lines.insert(at % (lines.len() + 1), line.clone());
                lines.join("\n")
            }
            Mutation::Truncate(at) => {
                let mut k = at % (text.len() + 1);
                while !text.is_char_boundary(k) {
                    k -= 1;
                }
                text[..k].to_string()
            }
        };
    }
    text
}

/// Parses, validates and (when valid) builds the clock; `Err` describes a broken promise
/// (a multi-line or empty error message, or a toml error without its source line and caret). Panics propagate to the caller.
fn load_and_clock(text: &str) -> Result<(), String> {
    match Scenario::from_toml_str(text, "mutant.toml") {
        Ok(mut s) => {
            // Keep each case cheap: a schedule within budget is built in full.
            s.solver.max_steps = s.solver.max_steps.min(2_000_000);
            if let Err(e) = Clock::new(&s) {
                let m = e.to_string();
                if m.is_empty() || m.contains('\n') {
                    return Err(format!("clock error not one line: {m:?}"));
                }
            }
            Ok(())
        }
        Err(e) => {
            let m = e.to_string();
            if !m.starts_with("scenario mutant.toml: ") {
                return Err(format!("scenario error without its origin: {m:?}"));
            }
            if matches!(e.kind, ScenarioErrorKind::Syntax(_)) {
                // toml's excerpt: the position, the source line, a caret under it, the problem.
                let lines: Vec<&str> = m.lines().collect();
                let caret = lines
                    .iter()
                    .any(|l| l.trim_start().starts_with('|') && l.trim_end().ends_with('^'));
                if !lines[0].contains(": TOML parse error at line ")
                    || !caret
                    || lines
                        .iter()
                        .any(|l| l.trim().is_empty() || l.chars().count() > 200)
                {
                    return Err(format!("TOML error without its excerpt: {m:?}"));
                }
            } else if m.contains('\n') {
                return Err(format!("scenario error not one line: {m:?}"));
            }
            Ok(())
        }
    }
}

#[test]
fn number_spans_find_the_numbers() {
    let t = "k1 = 3.4\nx = [-1e-3, 2]\nx2 = 1E+5 # x10";
    let found: Vec<&str> = number_spans(t).iter().map(|&(s, e)| &t[s..e]).collect();
    assert_eq!(found, ["3.4", "-1e-3", "2", "1E+5"]);
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 500,
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn mutated_scenarios_never_panic(mutations in prop::collection::vec(mutation_strategy(), 1..=3)) {
        let text = mutate(PAPER_EXAMPLE, &mutations);
        let outcome = std::panic::catch_unwind(|| load_and_clock(&text));
        match outcome {
            Ok(result) => prop_assert!(result.is_ok(), "{}\n--- text ---\n{text}", result.unwrap_err()),
            Err(panic) => {
                let what = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                prop_assert!(false, "panicked: {what}\n--- mutations ---\n{mutations:?}\n--- text ---\n{text}");
            }
        }
    }
}
