//! The clock against its pinned digests, and walks of its cursor against each other.

use super::*;
use crate::scenario::{
    PAPER_EXAMPLE, ProtocolKind, ScenarioFile, Scheme, apply_disturbance_overrides,
};

fn paper() -> ScenarioFile {
    toml::from_str(PAPER_EXAMPLE).unwrap()
}

/// The clocks under test: (name, scenario file).
fn variants() -> Vec<(&'static str, ScenarioFile)> {
    let mut sigma0 = paper();
    apply_disturbance_overrides(&mut sigma0, true, &[]);
    let mut late = paper();
    let overrides: Vec<_> = ["3@1.0=1,2,3,0", "5@4.5", "7@3.0", "9@1.7"]
        .iter()
        .map(|s| s.parse().unwrap())
        .collect();
    apply_disturbance_overrides(&mut late, true, &overrides);
    late.solver.checkpoints = vec![0.5, 1.0, 1.7000000001, 2.5, 4.5, 6.25, 9.99];
    let mut asym = paper();
    asym.protocol.kind = ProtocolKind::Asymptotic;
    let mut asym_late = late.clone();
    asym_late.protocol.kind = ProtocolKind::Asymptotic;
    let early = |t_end: f64| {
        let mut f = late.clone();
        f.solver.t_end = t_end;
        f.solver.checkpoints.retain(|&t| t <= t_end);
        f.disturbance
            .agents
            .retain(|a| a.onset.is_none_or(|t| t < t_end));
        f
    };
    let (short, at_t) = (early(2.5), early(3.0));
    let mut fixed = late.clone();
    fixed.solver.dtau = Some(0.01);
    fixed.solver.dt = Some(0.003);
    let mut euler = paper();
    euler.solver.scheme = Scheme::Euler;
    euler.solver.step_scale = Some(0.5);
    vec![
        ("paper", paper()),
        ("sigma0", sigma0),
        ("late", late),
        ("asymptotic", asym),
        ("asymptotic-late", asym_late),
        ("t_end-before-T", short),
        ("t_end-at-T", at_t),
        ("fixed-steps", fixed),
        ("euler", euler),
    ]
}

/// FNV-1a over every bit of every entry and its recording flag, and the two indices.
fn digest(
    items: impl Iterator<Item = (ClockEntry, bool)>,
    t_minus: usize,
    t_star: usize,
) -> (usize, u64) {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |v: u64| {
        for b in v.to_le_bytes() {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    };
    let mut n = 0;
    for (e, rec) in items {
        eat(e.index);
        eat(e.kind as u64);
        eat(e.t.to_bits());
        eat(e.h.to_bits());
        for v in e.c.iter().chain(&e.g) {
            eat(v.to_bits());
        }
        eat(u64::from(rec));
        n += 1;
    }
    eat(t_minus as u64);
    eat(t_star as u64);
    (n, h)
}

/// Length and digest of every variant's entries, recorded from the clock as it was before it
/// became a cursor (it materialized its grid and sorted it; commit 9727d6f): the grid must not
/// move by one bit.
const PINNED: [(&str, usize, u64); 9] = [
    ("paper", 9680, 0x113b4f5faf732248),
    ("sigma0", 1621, 0x01fcb122ce22df65),
    ("late", 9966, 0x59a4ad1f433826dd),
    ("asymptotic", 1146, 0xda1edd15ddad8eeb),
    ("asymptotic-late", 1432, 0x04237ae35595fa52),
    ("t_end-before-T", 1531, 0x256deab1fdf9486d),
    ("t_end-at-T", 7367, 0x1ba5ffcfb2d22ff9),
    ("fixed-steps", 4841, 0xdf58e9baa05fce24),
    ("euler", 26823, 0xbdc1d4ace3349b7d),
];

fn clock(f: ScenarioFile) -> Clock {
    Clock::new(&Scenario::from_file(f).unwrap()).unwrap()
}

#[test]
fn the_cursor_matches_the_pinned_digests() {
    let variants = variants();
    assert_eq!(variants.len(), PINNED.len());
    for ((name, f), (pinned_name, len, hash)) in variants.into_iter().zip(PINNED) {
        assert_eq!(name, pinned_name);
        let c = clock(f);
        let d = digest(
            c.cursor().map(|p| (p.entry, p.recorded)),
            c.t_minus_index(),
            c.t_star_index(),
        );
        assert_eq!(d, (len, hash), "{name}");
        assert_eq!(c.len(), len, "{name}");
    }
}

#[test]
fn every_walk_sees_the_same_grid() {
    for (name, f) in variants() {
        let c = clock(f);
        let cursor = c.cursor();
        assert_eq!(cursor.len(), c.len(), "{name}");
        let walked: Vec<GridPoint> = cursor.collect();
        assert_eq!(walked.len(), c.len(), "{name}");
        let steps = walked
            .iter()
            .filter(|p| p.entry.kind == StepKind::Step)
            .count();
        assert_eq!(steps, c.steps(), "{name}");
        assert_eq!(walked[c.t_minus_index()].entry.t, c.t_minus(), "{name}");
        // A second walk sees the same grid, bit for bit: the same floats, not merely equal
        // ones (0.0 and -0.0, NaN).
        for (k, (p, q)) in walked.iter().zip(c.cursor()).enumerate() {
            assert_eq!(
                digest([(p.entry, p.recorded)].into_iter(), 0, 0),
                digest([(q.entry, q.recorded)].into_iter(), 0, 0),
                "{name}: point {k}"
            );
        }
    }
}

#[test]
fn a_cursor_knows_how_many_points_remain() {
    let c = clock(paper());
    let mut cursor = c.cursor();
    assert_eq!(cursor.size_hint(), (c.len(), Some(c.len())));
    let first = cursor.next().unwrap();
    assert_eq!(first.entry.index, 0);
    assert!(first.recorded);
    assert_eq!(cursor.len(), c.len() - 1);
    let last = cursor.by_ref().last().unwrap();
    assert_eq!(last.entry.kind, StepKind::Final);
    assert_eq!(last.entry.index as usize, c.len() - 1);
    assert_eq!(cursor.len(), 0);
    assert!(cursor.next().is_none());
}

/// A scenario file with `[links]` parsed from TOML text appended to the paper example.
fn with_links(extra: &str) -> Scenario {
    let text = format!("{PAPER_EXAMPLE}\n{extra}");
    Scenario::from_toml_str(&text, "links").unwrap()
}

/// Every link instant is a grid point, no step straddles one, and the grid still reaches T⁻, T
/// and t_end; the natural points between instants are those of the grid without links (the
/// ramp does not restart at link instants).
fn check_lands_on_link_instants(s: &Scenario) -> Vec<f64> {
    let clock = Clock::new(s).unwrap();
    let times: Vec<f64> = clock.cursor().map(|p| p.entry.t).collect();
    assert_eq!(times.len(), clock.len());
    let instants = s.links.instants();
    assert!(!instants.is_empty());
    for &t in &instants {
        assert!(
            times.binary_search_by(|x| x.total_cmp(&t)).is_ok(),
            "{t} is not a grid point"
        );
    }
    assert!(
        times.windows(2).all(|w| w[0] < w[1]),
        "grid not strictly increasing"
    );
    assert_eq!(*times.last().unwrap(), s.solver.t_end);
    times
}

#[test]
fn the_clock_lands_on_sampling_arrival_and_switch_instants() {
    let s = with_links(
        "[links]\nsample_period = 1e-2\n[[links.edges]]\nbetween = [2, 3]\ndelay = 5e-3\nloss = 0.3\n\
         active = [[0.0, 1.0], [1.5, 10.0]]\n",
    );
    let times = check_lands_on_link_instants(&s);
    for t in [1.0, 1.5, 0.01, 2.99] {
        assert!(times.contains(&t), "{t}");
    }
    // Without links the same scenario has the same natural points: every point of the plain
    // grid that is not within 1e-9 of a link instant is still there.
    let plain = Scenario::paper_example().unwrap();
    let plain_times: Vec<f64> = Clock::new(&plain)
        .unwrap()
        .cursor()
        .map(|p| p.entry.t)
        .collect();
    let instants = s.links.instants();
    let near = |t: f64| {
        let k = instants.partition_point(|&x| x < t);
        [k.wrapping_sub(1), k]
            .iter()
            .filter_map(|&k| instants.get(k))
            .any(|&x| (x - t).abs() <= 1e-9 * t.abs().max(1.0))
    };
    let missing = plain_times
        .iter()
        .filter(|&&t| !near(t) && times.binary_search_by(|x| x.total_cmp(&t)).is_err())
        .count();
    assert_eq!(missing, 0);
    assert_eq!(
        Clock::new(&s).unwrap().len(),
        Clock::new(&s).unwrap().cursor().count()
    );
}

#[test]
fn link_instants_one_ulp_apart_are_two_grid_points() {
    // 3 × 0.1 = 0.30000000000000004, one ulp above 0.3 = 1 × 0.3: both are sampling instants.
    let s =
        with_links("[links]\nsample_period = 0.1\n[[links.agents]]\nid = 2\nsample_period = 0.3\n");
    let times = check_lands_on_link_instants(&s);
    let (a, b): (f64, f64) = (0.3, 3.0 * 0.1);
    assert!(a < b && b == f64::from_bits(a.to_bits() + 1));
    assert!(times.contains(&a) && times.contains(&b));
}

#[test]
fn link_instants_count_in_the_step_budget() {
    let mut s = with_links("[links]\nsample_period = 1e-4\n");
    s.solver.max_steps = 50_000;
    assert!(matches!(
        Clock::new(&s),
        Err(ClockError::TooManySteps { .. })
    ));
}

#[test]
fn an_instant_in_the_skipped_interval_lands_on_t() {
    // Samples every T/3 = 1 s land on 3.0 = t0 + T itself; with a period of (T − ε/2)/3 the
    // third would fall in (T⁻, T) and moves to T.
    let eps = 3.0 * (-25.0f64).exp();
    let ts = (3.0 - 0.5 * eps) / 3.0;
    let s = with_links(&format!("[links]\nsample_period = {ts:e}\n"));
    let times = check_lands_on_link_instants(&s);
    assert!(times.contains(&3.0));
    let skipped = s.links.timing().skipped.unwrap();
    assert!(3.0 * ts > skipped.t_minus && 3.0 * ts < 3.0);
    assert!(!times.iter().any(|&t| t > skipped.t_minus && t < 3.0));
}
