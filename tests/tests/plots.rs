//! The figures: for the paper's example every plot file exists and is a valid PNG and SVG of a
//! sane size with its axis labels; `ptbc plot DIR` redraws them byte for byte from the result
//! files alone (also in a copy holding nothing else, and after a torn write); `ptbc compare`
//! writes its files, and its table, read from metrics.csv exactly, shows the asymptotic
//! protocol's E at T− at least 1e6 times the prescribed one's.

use ptbc_tests::{ptbc, ptbc_ok, tempdir};
use std::path::Path;
use std::time::Duration;

const FIGURES: [&str; 5] = [
    "yhat",
    "observer_error",
    "disturbance_error",
    "consensus_error",
    "control",
];
const RESULT_FILES: [&str; 5] = [
    "metrics.csv",
    "trajectory.csv",
    "summary.json",
    "initial_conditions.json",
    "scenario.toml",
];
const T: Duration = Duration::from_secs(120);

fn path(p: &Path) -> &str {
    p.to_str().expect("a UTF-8 temporary path")
}

/// `ptbc simulate --out DIR -q EXTRA...`, which must succeed.
fn simulate(dir: &Path, extra: &[&str]) {
    let mut args = vec!["simulate", "--out", path(dir), "-q"];
    args.extend_from_slice(extra);
    ptbc_ok(&args, T);
}

fn crc32(bytes: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in bytes {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    !c
}

/// Checks the PNG signature, that IHDR comes first and every chunk's CRC, IDAT and IEND;
/// returns (width, height).
fn check_png(path: &Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(
        &b[..8],
        b"\x89PNG\r\n\x1a\n",
        "{}: PNG signature",
        path.display()
    );
    let mut i = 8;
    let mut chunks = Vec::new();
    let mut size = (0, 0);
    while i + 12 <= b.len() {
        let n = u32::from_be_bytes(b[i..i + 4].try_into().unwrap()) as usize;
        let kind = &b[i + 4..i + 8];
        assert!(i + 12 + n <= b.len(), "{}: chunk overruns", path.display());
        let data = &b[i + 8..i + 8 + n];
        let crc = u32::from_be_bytes(b[i + 8 + n..i + 12 + n].try_into().unwrap());
        assert_eq!(
            crc32(&b[i + 4..i + 8 + n]),
            crc,
            "{}: CRC of {}",
            path.display(),
            String::from_utf8_lossy(kind)
        );
        if kind == b"IHDR" {
            assert_eq!(n, 13);
            size = (
                u32::from_be_bytes(data[0..4].try_into().unwrap()),
                u32::from_be_bytes(data[4..8].try_into().unwrap()),
            );
            assert_eq!(data[8], 8, "bit depth");
            assert_eq!(data[9], 2, "colour type RGB");
        }
        chunks.push(String::from_utf8_lossy(kind).to_string());
        i += 12 + n;
    }
    assert_eq!(i, b.len(), "{}: trailing bytes", path.display());
    assert_eq!(chunks.first().map(String::as_str), Some("IHDR"));
    assert_eq!(chunks.last().map(String::as_str), Some("IEND"));
    assert!(chunks.iter().any(|c| c == "IDAT"));
    size
}

/// A small well-formedness check: one `<svg>` root, every tag closed in order, quoted
/// attributes; returns the text content.
fn check_svg(path: &Path) -> String {
    let s = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut stack: Vec<String> = Vec::new();
    let mut text = String::new();
    let mut roots = 0;
    let mut rest = s.as_str();
    while let Some(open) = rest.find('<') {
        if stack.is_empty() {
            assert!(
                rest[..open].trim().is_empty(),
                "{}: text outside the root",
                path.display()
            );
        } else {
            text.push_str(&rest[..open]);
            text.push(' ');
        }
        let close = rest[open..].find('>').expect("unclosed tag") + open;
        let tag = &rest[open + 1..close];
        rest = &rest[close + 1..];
        if tag.starts_with('?') || tag.starts_with('!') {
            continue;
        }
        if let Some(name) = tag.strip_prefix('/') {
            assert_eq!(
                stack.pop().as_deref(),
                Some(name.trim()),
                "{}: mismatched </{name}>",
                path.display()
            );
            continue;
        }
        let name: String = tag
            .chars()
            .take_while(|c| !c.is_whitespace() && *c != '/')
            .collect();
        assert!(!name.is_empty(), "{}: empty tag", path.display());
        assert_eq!(
            tag.matches('"').count() % 2,
            0,
            "{}: unbalanced quotes in <{name}>",
            path.display()
        );
        if stack.is_empty() {
            roots += 1;
            assert_eq!(name, "svg", "{}: root element", path.display());
            assert!(tag.contains("xmlns=\"http://www.w3.org/2000/svg\""));
        }
        if !tag.ends_with('/') {
            stack.push(name);
        }
    }
    assert!(rest.trim().is_empty(), "{}: trailing text", path.display());
    assert!(stack.is_empty(), "{}: unclosed {stack:?}", path.display());
    assert_eq!(roots, 1);
    text
}

/// Checks the PNG and the SVG of every figure in DIR/plots; the SVGs' texts.
fn checked_figures(dir: &Path) -> Vec<(&'static str, String)> {
    FIGURES
        .iter()
        .map(|&f| {
            check_png(&dir.join("plots").join(format!("{f}.png")));
            (f, check_svg(&dir.join("plots").join(format!("{f}.svg"))))
        })
        .collect()
}

fn plot_bytes(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v = Vec::new();
    for f in FIGURES {
        for ext in ["png", "svg"] {
            let name = format!("{f}.{ext}");
            let bytes = std::fs::read(dir.join("plots").join(&name))
                .unwrap_or_else(|e| panic!("{}/plots/{name}: {e}", dir.display()));
            v.push((name, bytes));
        }
    }
    v
}

fn assert_same_plots(a: &[(String, Vec<u8>)], b: &[(String, Vec<u8>)], what: &str) {
    for ((n, x), (_, y)) in a.iter().zip(b) {
        assert!(x == y, "{n} differs: {what}");
    }
}

#[test]
fn paper_example_plots_are_valid_and_redrawn_byte_for_byte() {
    let dir = tempdir("plots-paper");
    simulate(&dir, &[]);
    for f in FIGURES {
        let png = dir.join("plots").join(format!("{f}.png"));
        let (w, h) = check_png(&png);
        assert_eq!(w, 1200, "{f}.png width");
        assert!((400..=3000).contains(&h), "{f}.png height {h}");
        let len = std::fs::metadata(&png).unwrap().len();
        assert!(
            (20_000..=3_000_000).contains(&len),
            "{f}.png is {len} bytes"
        );

        let svg = dir.join("plots").join(format!("{f}.svg"));
        let text = check_svg(&svg);
        let len = std::fs::metadata(&svg).unwrap().len();
        assert!(
            (20_000..=5_000_000).contains(&len),
            "{f}.svg is {len} bytes"
        );
        for label in ["t [s]", "paper-example-1", "prescribed"] {
            assert!(text.contains(label), "{f}.svg lacks {label:?}");
        }
        let head = std::fs::read_to_string(&svg).unwrap();
        assert!(head.contains("width=\"1200\""), "{f}.svg size");
    }
    let svg = |f: &str| check_svg(&dir.join("plots").join(format!("{f}.svg")));
    assert!(svg("yhat").contains("ŷᵢ₁(t) [output units]"));
    assert!(svg("yhat").contains("ŷᵢ₂(t) [output units]"));
    assert!(svg("yhat").contains("V₁: agents 1–4"));
    assert!(svg("yhat").contains("V₂: agents 5–10"));
    assert!(svg("yhat").contains("prescribed time T = 3 s"));
    assert!(svg("observer_error").contains("yᵢ₁ − ŷᵢ₁ [output units]"));
    assert!(svg("disturbance_error").contains("ωᵢ₃ − ω̂ᵢ₃ [x units/s]"));
    assert!(svg("control").contains("uᵢ₃(t) [x units/s]"));
    let e = svg("consensus_error");
    assert!(e.contains("E(t) [output units], log"));
    assert!(e.contains("10⁻¹⁰"), "the log axis reaches the fall at T");
    // E on ŷ is exactly 0 at t = 0 (x̂(0) = 0): left out of the log axis, and said so.
    assert!(e.contains("(1 zero value not drawn)"));
    assert!(e.contains("E = 1.98×10⁻¹¹"), "E at T− is stated");

    // Redrawn from the result files: same bytes.
    let first = plot_bytes(&dir);
    std::fs::remove_dir_all(dir.join("plots")).unwrap();
    ptbc_ok(&["plot", path(&dir)], T);
    assert_same_plots(&first, &plot_bytes(&dir), "ptbc plot after simulate");

    // From a directory holding only the result files.
    let copy = tempdir("plots-copy");
    for f in RESULT_FILES {
        std::fs::copy(dir.join(f), copy.join(f)).unwrap();
    }
    let out = ptbc_ok(&["plot", path(&copy)], T);
    let listed = String::from_utf8_lossy(&out.stdout);
    assert_eq!(listed.lines().count(), 10, "{listed}");
    assert_same_plots(&first, &plot_bytes(&copy), "ptbc plot of a copy");
}

/// An SVG's text with XML's entities undone.
fn svg_text(path: &Path) -> String {
    check_svg(path)
        .replace("&gt;", ">")
        .replace("&lt;", "<")
        .replace("&amp;", "&")
}

#[test]
fn the_slope_near_t_is_fitted_and_onsets_are_marked() {
    let dir = tempdir("plots-onsets");
    simulate(
        &dir,
        &[
            "--no-disturbance",
            "--disturb",
            "3@1.0",
            "--disturb",
            "7@2=1,0,0,1",
        ],
    );
    let plots = dir.join("plots");
    let marked = "disturbance onsets: agent 3 at 1 s; agent 7 at 2 s";
    for f in [
        "yhat",
        "observer_error",
        "disturbance_error",
        "consensus_error",
    ] {
        let text = svg_text(&plots.join(format!("{f}.svg")));
        assert!(text.contains(marked), "{f}.svg lacks {marked:?}");
    }
    // The slope is the data's, with its range, not an assumed 1.
    let e = svg_text(&plots.join("consensus_error.svg"));
    assert!(!e.contains("slope 1"), "the old reference line");
    assert!(
        e.contains("slope of log E against log(T − t), least squares over the last 3 decades before T (T − t from 4.17×10⁻¹¹ to 4.16×10⁻⁸ s"),
        "the fitted range is stated"
    );
    let fitted = e
        .split("E ∝ (T − t)^")
        .nth(1)
        .and_then(|r| r.get(..4))
        .and_then(|v| v.parse::<f64>().ok())
        .expect("the fitted slope in the legend");
    // The paper's claim near T, measured: E falls like T − t.
    assert!((fitted - 1.0).abs() < 0.05, "slope {fitted}");
    // Without onsets after t0 (the paper example) nothing is marked.
    let paper = tempdir("plots-no-onsets");
    simulate(&paper, &["--no-plots"]);
    ptbc_ok(&["plot", path(&paper)], T);
    let text = svg_text(&paper.join("plots/yhat.svg"));
    assert!(
        !text.contains("disturbance onset"),
        "an onset at t0 is not marked"
    );
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_dir_all(&paper);
}

#[test]
fn the_network_run_draws_the_same_figures_as_the_reference() {
    // `ptbc run` equals `ptbc simulate` bit for bit in metrics.csv and trajectory.csv; the
    // figures, drawn from those files, must then be the same bytes too.
    let net = tempdir("plots-net");
    ptbc_ok(&["run", "--out", path(&net), "-q"], T);
    let reference = tempdir("plots-ref");
    simulate(&reference, &[]);
    assert_same_plots(
        &plot_bytes(&reference),
        &plot_bytes(&net),
        "ptbc run vs ptbc simulate",
    );
}

#[test]
fn no_plots_flag_and_bad_directory() {
    let dir = tempdir("plots-none");
    simulate(&dir, &["--no-plots"]);
    assert!(dir.join("metrics.csv").is_file());
    assert!(!dir.join("plots").exists());
    let empty = tempdir("plots-empty");
    let out = ptbc(&["plot", path(&empty)], T);
    assert_eq!(out.status.code(), Some(2), "not a results directory");
}

#[test]
fn a_torn_run_is_plotted_from_what_exists() {
    let dir = tempdir("plots-torn-src");
    simulate(&dir, &["--no-plots"]);
    // As if the run had been killed at t ≈ 2.9: no summary, a half-written last line.
    let torn = tempdir("plots-torn");
    for f in ["scenario.toml", "initial_conditions.json"] {
        std::fs::copy(dir.join(f), torn.join(f)).unwrap();
    }
    for f in ["metrics.csv", "trajectory.csv"] {
        let text = std::fs::read_to_string(dir.join(f)).unwrap();
        let cut = text.find("\n2.9").expect("a row near 2.9") + 8;
        std::fs::write(torn.join(f), &text[..cut]).unwrap();
    }
    ptbc_ok(&["plot", path(&torn)], T);
    for (f, text) in checked_figures(&torn) {
        assert!(
            text.contains("no summary.json"),
            "{f}: says the run did not finish"
        );
        assert!(text.contains("skipped"), "{f}: says lines were skipped");
    }
}

#[test]
fn other_shapes_of_scenario_are_plotted() {
    // N = 5, n = 2, m = 1, l = 2, asymptotic, groups from signed edges.
    let dir = tempdir("plots-small");
    let scenario = dir.join("small.toml");
    std::fs::write(
        &scenario,
        r#"name = "small-n2-m1"
[network]
agents = 5
edges = [ { between = [1, 2] }, { between = [2, 3], sign = -1 }, { between = [3, 4] }, { between = [4, 5] }, { between = [5, 1], sign = -1 } ]
[dynamics]
f = ["0.3*sin(x2)", "0.2*cos(x1)"]
C = [[1.0, 0.5]]
[exosystem]
Q = [[-0.5, 0.0], [0.0, -1.0]]
K = [[1.0, 0.0], [0.0, 1.0]]
[protocol]
kind = "asymptotic"
T = 1.5
h = 3.0
k1 = 3.0
k2 = 1.0
alpha = 3.0
[solver]
t_end = 4.0
"#,
    )
    .unwrap();
    let out = dir.join("out");
    simulate(&out, &[path(&scenario)]);
    for (_, text) in checked_figures(&out) {
        assert!(text.contains("small-n2-m1"));
        assert!(text.contains("asymptotic protocol"));
    }
    let yhat = check_svg(&out.join("plots/yhat.svg"));
    assert!(yhat.contains("ŷᵢ₁(t)") && !yhat.contains("ŷᵢ₂(t)"), "m = 1");
    assert!(
        yhat.contains("Fig. 3"),
        "the asymptotic protocol is the paper's Fig. 3"
    );
    let u = check_svg(&out.join("plots/control.svg"));
    assert!(u.contains("uᵢ₂(t)") && !u.contains("uᵢ₃(t)"), "n = 2");
}

fn metrics_at(dir: &Path, t: f64) -> [f64; 6] {
    *ptbc_tests::metrics(dir)
        .iter()
        .find(|r| r[0] == t)
        .unwrap_or_else(|| panic!("{}: no grid point at t = {t}", dir.display()))
}

#[test]
fn compare_writes_its_files_and_the_asymptotic_error_is_far_larger_at_t_minus() {
    let dir = tempdir("compare");
    let out = ptbc_ok(&["compare", "--out", path(&dir), "--json", "-q"], T);
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON on stdout");
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("compare.json")).unwrap()).unwrap();
    assert_eq!(doc, file, "stdout is compare.json");
    let (w, _) = check_png(&dir.join("compare.png"));
    assert_eq!(w, 1200);
    let text = check_svg(&dir.join("compare.svg"));
    assert!(text.contains("prescribed-time vs asymptotic"));
    assert!(text.contains("t [s]"));
    for p in ["prescribed", "asymptotic"] {
        assert!(dir.join(p).join("metrics.csv").is_file());
        assert!(dir.join(p).join("plots/consensus_error.png").is_file());
        assert_eq!(doc[p]["status"], "completed");
    }
    // Same initial values.
    ptbc_tests::assert_same_file(
        &dir.join("prescribed"),
        &dir.join("asymptotic"),
        "initial_conditions.json",
    );

    let p = &doc["prescribed"];
    let a = &doc["asymptotic"];
    let f = |v: &serde_json::Value| v.as_f64().expect("a number");
    let (ep, ea) = (f(&p["e_yhat_t_minus"]), f(&a["e_yhat_t_minus"]));
    assert!(ep > 0.0 && ep < 1e-9, "prescribed E(T−) = {ep}");
    assert!(ea >= 1e6 * ep, "asymptotic {ea} vs prescribed {ep}");
    assert_eq!(f(&doc["ratio_e_yhat_t_minus"]), ea / ep);

    // Every number is a metrics.csv value, exactly.
    for (name, v) in [("prescribed", p), ("asymptotic", a)] {
        let d = dir.join(name);
        assert_eq!(f(&v["e_yhat_at_1"]), metrics_at(&d, 1.0)[1], "{name} E(1)");
        assert_eq!(f(&v["e_yhat_at_2"]), metrics_at(&d, 2.0)[1], "{name} E(2)");
        let tm = f(&v["t_minus"]);
        assert_eq!(f(&v["e_yhat_t_minus"]), metrics_at(&d, tm)[1]);
        assert_eq!(tm, f(&ptbc_tests::summary(&d)["t_minus"]));
        let rows = ptbc_tests::metrics(&d);
        let last = rows.last().unwrap();
        assert_eq!(f(&v["t_end"]), last[0]);
        assert_eq!(f(&v["e_yhat_t_end"]), last[1]);
        let e0 = rows[0][2];
        assert_eq!(f(&v["e_y0"]), e0);
        for (key, rel) in [("first_below_1e2", 1e-2), ("first_below_1e3", 1e-3)] {
            let want = rows.iter().find(|r| r[2] < rel * e0).map(|r| r[0]);
            assert_eq!(v[key].as_f64(), want, "{name} {key}");
        }
        let max_after = rows
            .iter()
            .filter(|r| r[0] >= 3.0)
            .map(|r| r[1])
            .fold(f64::NEG_INFINITY, f64::max);
        assert_eq!(f(&v["e_yhat_max_after_t"]), max_after);
    }
    // The paper's claim in numbers: the prescribed protocol gets below 1e-3·E_y(0) before T,
    // the asymptotic one not by t_end.
    assert!(f(&p["first_below_1e3"]) < 3.0);
    assert!(a["first_below_1e3"].is_null());

    // The human table.
    let out = ptbc_ok(&["compare", "--out", path(&dir), "--no-plots"], T);
    let table = String::from_utf8_lossy(&out.stdout);
    for row in [
        "E_yhat(t = 1)",
        "E_yhat(t = 2)",
        "E_yhat(T−)",
        "E_yhat(t_end)",
        "first at t",
        "max E_yhat",
    ] {
        assert!(table.contains(row), "table lacks {row:?}:\n{table}");
    }
}

#[test]
fn compare_adds_the_checkpoints_a_scenario_lacks() {
    let dir = tempdir("compare-checkpoints");
    let scenario = dir.join("s.toml");
    let text = ptbc(&["example"], T).stdout;
    let text = String::from_utf8(text)
        .unwrap()
        .replace(
            "checkpoints = [1.0, 2.0, 2.9, 2.99, 2.999, 3.5, 5.0]",
            "checkpoints = [2.9]",
        )
        .replace("t_end = 10.0", "t_end = 4.0");
    assert!(text.contains("checkpoints = [2.9]"));
    std::fs::write(&scenario, text).unwrap();
    let out_dir = dir.join("out");
    let out = ptbc_ok(
        &[
            "compare",
            path(&scenario),
            "--out",
            path(&out_dir),
            "--json",
            "--no-plots",
            "-q",
        ],
        T,
    );
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(doc["checkpoints_added"], serde_json::json!([1.0, 2.0]));
    for p in ["prescribed", "asymptotic"] {
        let d = out_dir.join(p);
        assert_eq!(doc[p]["e_yhat_at_1"].as_f64(), Some(metrics_at(&d, 1.0)[1]));
        assert_eq!(doc[p]["e_yhat_at_2"].as_f64(), Some(metrics_at(&d, 2.0)[1]));
        assert!(!d.join("plots").exists(), "--no-plots");
    }
    assert!(
        out_dir.join("compare.png").is_file(),
        "the comparison is drawn"
    );
}
