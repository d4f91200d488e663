use super::*;
use crate::scenario::SplitMix64;

fn timing(t0: f64, t_end: f64) -> LinkTiming {
    LinkTiming {
        t0,
        t_end,
        skipped: None,
    }
}

fn sampled(sender: usize, receiver: usize, ts: f64, delay: f64, loss: f64) -> DirectedLink {
    DirectedLink {
        sender,
        receiver,
        edge: 0,
        sample_period: ts,
        delay,
        loss,
        active: None,
    }
}

fn edge(a: usize, b: usize, forward: (f64, f64), backward: (f64, f64)) -> EdgeLinks {
    EdgeLinks {
        between: [a, b],
        forward: Direction {
            delay: forward.0,
            loss: forward.1,
        },
        backward: Direction {
            delay: backward.0,
            loss: backward.1,
        },
        active: None,
    }
}

// --- loss decisions ---------------------------------------------------------------------------

#[test]
fn hash_reference_values() {
    // The test vectors of docs/model.md §10.4 (tools/reference.py checks the same ones).
    let cases: [(u64, u64, u64, u64, u64, f64); 6] = [
        (0, 1, 2, 0, 9177511572909541326, 0.4975138992679691),
        (1, 1, 2, 0, 1499397190221386047, 0.08128248455283438),
        (1, 2, 1, 0, 1155881950921884847, 0.06266048611631447),
        (2025, 3, 8, 17, 165908300743085371, 0.008993907004951507),
        (2025, 8, 3, 17, 7826194875478786538, 0.4242588743144511),
        (
            u64::MAX,
            10,
            9,
            123456789,
            13042895193262646571,
            0.7070567652018052,
        ),
    ];
    for (seed, i, j, k, h, u) in cases {
        assert_eq!(loss_hash(seed, i, j, k), h, "hash({seed}, {i}, {j}, {k})");
        assert_eq!(loss_uniform(seed, i, j, k), u, "u({seed}, {i}, {j}, {k})");
    }
}

#[test]
fn the_hash_starts_from_splitmix64s_first_output() {
    for seed in [0, 1, 2025, u64::MAX] {
        let first = SplitMix64::new(seed).next_u64();
        assert_eq!(mix64(seed.wrapping_add(GAMMA)), first);
    }
}

/// Count of drops among `trials` decisions, and the 4σ band of a binomial(trials, p).
fn band(trials: u64, p: f64) -> (f64, f64) {
    let mean = trials as f64 * p;
    (mean, 4.0 * (mean * (1.0 - p)).sqrt())
}

#[test]
fn loss_rate_matches_the_probability_within_four_sigma() {
    let p = 0.2;
    // Along one link's sample counter, and across links and seeds.
    let along: u64 = (0..100_000).filter(|&k| dropped(7, 3, 8, k, p)).count() as u64;
    let across: u64 = (0..100_000u64)
        .filter(|&x| dropped(x / 1000, 1 + x % 10, 1 + (x / 10) % 100, x % 7, p))
        .count() as u64;
    let (mean, width) = band(100_000, p);
    for count in [along, across] {
        assert!(
            (count as f64 - mean).abs() <= width,
            "{count} drops, expected {mean} ± {width}"
        );
    }
}

#[test]
fn consecutive_decisions_are_independent() {
    // P(sample k and k + 1 both dropped) = p² for independent decisions.
    let p = 0.5;
    let trials = 100_000u64;
    let both = (0..trials)
        .filter(|&k| dropped(11, 2, 1, k, p) && dropped(11, 2, 1, k + 1, p))
        .count() as f64;
    let (mean, width) = band(trials, p * p);
    assert!(
        (both - mean).abs() <= width,
        "{both} pairs, expected {mean} ± {width}"
    );
}

#[test]
fn the_uniform_numbers_pass_a_chi_square_test() {
    let bins = 100;
    let draws = 100_000u64;
    let mut count = vec![0u64; bins];
    for k in 0..draws {
        let u = loss_uniform(2025, 5, 6, k);
        assert!((0.0..1.0).contains(&u));
        count[(u * bins as f64) as usize] += 1;
    }
    let expected = draws as f64 / bins as f64;
    let chi2: f64 = count
        .iter()
        .map(|&c| (c as f64 - expected).powi(2) / expected)
        .sum();
    // 99 degrees of freedom: mean 99, standard deviation 14.
    assert!(chi2 < 99.0 + 5.0 * 14.0, "chi² = {chi2}");
}

#[test]
fn decisions_are_deterministic_and_depend_on_seed_and_direction() {
    let set =
        |seed, i, j| -> Vec<u64> { (0..1000).filter(|&k| dropped(seed, i, j, k, 0.2)).collect() };
    assert_eq!(set(1, 2, 3), set(1, 2, 3));
    assert_ne!(set(1, 2, 3), set(2, 2, 3));
    assert_ne!(set(1, 2, 3), set(1, 3, 2));
    // Seeds whose low bits cancel against the ids must not give the same sets (the seed is mixed
    // before the ids enter).
    assert_ne!(set(1, 1, 2), set(2, 2, 2));
    assert!((0..10_000).all(|k| !dropped(1, 1, 2, k, 0.0)));
    let almost = 1.0 - f64::EPSILON;
    assert!((0..10_000).all(|k| dropped(1, 1, 2, k, almost)));
}

#[test]
fn a_link_uses_one_based_ids_in_the_hash() {
    let l = sampled(2, 7, 1e-3, 0.0, 0.3);
    for k in 0..200 {
        assert_eq!(l.dropped(99, k), dropped(99, 8, 3, k, 0.3));
    }
}

// --- instants ---------------------------------------------------------------------------------

#[test]
fn sampling_instants_are_products_not_sums() {
    let tm = timing(0.0, 10.0);
    let mut summed = 0.0;
    for _ in 0..1000 {
        summed += 1e-3;
    }
    assert_ne!(summed, 1.0, "the sum drifts");
    assert_eq!(tm.sample_instant(1e-3, 1000), 1.0);
    let tm = timing(0.25, 10.0);
    for k in [0, 1, 7, 999, 4321] {
        assert_eq!(tm.sample_instant(1e-3, k), 0.25 + k as f64 * 1e-3);
    }
}

#[test]
fn sample_at_finds_every_instant_and_nothing_else() {
    for (t0, ts) in [(0.0, 1e-3), (0.3, 7e-4), (-2.0, 1.0 / 3.0), (1e3, 1e-3)] {
        let tm = timing(t0, t0 + 7.0);
        let count = tm.sample_count(ts);
        assert_eq!(
            count,
            ((7.0 / ts) as u64..=(7.0 / ts) as u64 + 1)
                .find(|&c| tm.sample_instant(ts, c) > tm.t_end)
                .unwrap()
        );
        for k in 0..count {
            let t = tm.sample_instant(ts, k);
            assert_eq!(tm.sample_at(ts, t), Some(k), "t0 {t0}, Ts {ts}, k {k}");
            let next = f64::from_bits(t.to_bits() + 1);
            assert_eq!(tm.sample_at(ts, next), None);
            assert_eq!(tm.sample_at(ts, t + 0.5 * ts), None);
            assert_eq!(tm.samples_by(ts, t), k + 1);
        }
        assert_eq!(tm.sample_at(ts, tm.sample_instant(ts, count)), None);
        assert_eq!(
            tm.sample_at(0.0, t0),
            None,
            "a continuous sender never samples"
        );
        assert_eq!(tm.samples_by(ts, t0 - 1.0), 0);
    }
}

#[test]
fn latest_arrival_is_the_last_instant_at_or_before_t() {
    let tm = timing(0.0, 2.0);
    let (ts, d) = (1e-3, 2.5e-3);
    assert_eq!(tm.latest_arrival(ts, d, 0.0), None);
    assert_eq!(tm.latest_arrival(ts, d, 2.4e-3), None);
    for k in 0..1990 {
        let a = tm.arrival_instant(ts, d, k);
        assert_eq!(a, k as f64 * ts + d);
        assert_eq!(tm.latest_arrival(ts, d, a), Some(k));
        let before = f64::from_bits(a.to_bits() - 1);
        assert_eq!(tm.latest_arrival(ts, d, before), k.checked_sub(1));
    }
}

fn skipped_timing() -> LinkTiming {
    // A prescribed-time run: T = 3, τ_max = 25, so (T⁻, T) is about 4.2e-11 s long.
    LinkTiming {
        t0: 0.0,
        t_end: 4.0,
        skipped: Some(Skipped::prescribed(0.0, 3.0, 25.0)),
    }
}

#[test]
fn instants_in_the_skipped_interval_take_effect_at_t_star() {
    let tm = skipped_timing();
    let s = tm.skipped.unwrap();
    assert_eq!(s.t_star, 3.0);
    assert!(s.t_star - s.t_minus > 4e-11 && s.t_star - s.t_minus < 4.3e-11);
    let inside = s.t_minus + 0.5 * (s.t_star - s.t_minus);
    assert_eq!(tm.effective(inside), 3.0);
    assert_eq!(
        tm.effective(s.t_minus),
        s.t_minus,
        "T⁻ itself is a grid point"
    );
    assert_eq!(tm.effective(3.0), 3.0);
    assert_eq!(tm.effective(1.0), 1.0);
    // A sender whose sample 1 falls in the gap: its instant is T, and `sample_at(T)` finds it.
    let ts = inside;
    assert_eq!(tm.sample_instant(ts, 1), 3.0);
    assert_eq!(tm.sample_at(ts, 3.0), Some(1));
    assert_eq!(tm.sample_at(ts, inside), None, "never a grid point");
    // An arrival in the gap arrives at T; at T⁻ it has not arrived.
    let d = inside - 2.0;
    assert_eq!(tm.arrival_instant(1.0, d, 2), 3.0);
    assert_eq!(tm.latest_arrival(1.0, d, s.t_minus), Some(1));
    assert_eq!(tm.latest_arrival(1.0, d, 3.0), Some(2));
    // A switch bound in the gap switches at T.
    let a = ActiveIntervals::new(vec![[1.0, inside]]).unwrap();
    assert!(a.is_active(&tm, s.t_minus));
    assert!(!a.is_active(&tm, 3.0));
    assert_eq!(a.switch_instants(&tm).collect::<Vec<_>>(), [1.0, 3.0]);
}

#[test]
fn the_smallest_period_keeps_one_sample_per_instant_at_t_star() {
    let tm = skipped_timing();
    let s = tm.skipped.unwrap();
    let min = tm.min_sample_period();
    assert_eq!(min, 4.0 * (s.t_star - s.t_minus));
    assert_eq!(timing(0.0, 10.0).min_sample_period(), 1e-11);
    // Any offset of a sender at the smallest period: at most one sample lands on T.
    for shift in 0..50 {
        let t0 = -(shift as f64) * min / 50.0;
        let tm = LinkTiming { t0, ..tm };
        let near = ((3.0 - t0) / min) as u64;
        let at_t: Vec<u64> = (near - 3..near + 3)
            .filter(|&k| tm.sample_instant(min, k) == 3.0)
            .collect();
        assert!(at_t.len() <= 1, "{at_t:?}");
    }
}

fn model(tm: LinkTiming, seed: u64, periods: Vec<f64>, edges: Vec<EdgeLinks>) -> LinkModel {
    LinkModel::new(tm, seed, periods, edges).unwrap()
}

#[test]
fn delay_zero_arrives_at_the_sampling_instant() {
    let m = model(
        timing(0.0, 1.0),
        1,
        vec![1e-2, 0.0],
        vec![edge(0, 1, (0.0, 0.0), (0.0, 0.0))],
    );
    let l = m.link(0, 1).unwrap();
    for k in 0..m.timing().sample_count(1e-2) {
        let t = m.timing().sample_instant(1e-2, k);
        assert_eq!(l.arrival_instant(m.timing(), k), t);
        assert_eq!(l.latest_arrival(m.timing(), t), Some(k));
    }
    // Only the sampling instants: 0, 0.01, ..., 1.0.
    let instants = m.instants();
    assert_eq!(instants.len(), 101);
    assert_eq!(instants[100], 1.0);
}

#[test]
fn a_delay_that_is_a_multiple_of_the_period() {
    let (ts, d) = (1e-3, 5e-3);
    let m = model(
        timing(0.0, 0.2),
        1,
        vec![ts, 0.0],
        vec![edge(0, 1, (d, 0.0), (0.0, 0.0))],
    );
    let tm = *m.timing();
    let l = m.link(0, 1).unwrap();
    let instants = m.instants();
    let mut coincide = 0;
    for k in 0..tm.sample_count(ts) {
        let a = l.arrival_instant(&tm, k);
        if a > tm.t_end {
            break;
        }
        // Equal to the later sampling instant, or a few ulps off it; either way a grid instant,
        // and the sample arrives there and not one instant earlier.
        let later = tm.sample_instant(ts, k + 5);
        assert!(
            (a - later).abs() <= 4.0 * f64::EPSILON * later,
            "{a} vs {later}"
        );
        coincide += usize::from(a == later);
        assert!(instants.binary_search_by(|x| x.total_cmp(&a)).is_ok());
        assert_eq!(l.latest_arrival(&tm, a), Some(k));
        assert_eq!(
            l.latest_arrival(&tm, a.min(later).next_down()),
            k.checked_sub(1)
        );
    }
    assert!(coincide > 0, "some arrivals coincide exactly with a sample");
    assert_eq!(
        instants.len(),
        tm.sample_count(ts) as usize + (tm.sample_count(ts) as usize - 5) - coincide
    );
}

#[test]
fn instants_are_sorted_unique_within_the_run_and_skip_dropped_arrivals() {
    let tm = skipped_timing();
    let mut with_switch = edge(1, 2, (0.0, 0.0), (3e-2, 0.5));
    with_switch.active = Some(ActiveIntervals::new(vec![[-1.0, 1.0], [1.5, 3.5]]).unwrap());
    let m = model(
        tm,
        2025,
        vec![0.0, 1e-2, 7e-3],
        vec![edge(0, 1, (0.0, 0.0), (4.3e-2, 0.9)), with_switch],
    );
    let instants = m.instants();
    assert!(instants.windows(2).all(|w| w[0] < w[1]));
    assert!(instants.iter().all(|&t| (0.0..=4.0).contains(&t)));
    assert!(instants.iter().all(|&t| tm.effective(t) == t));
    assert!(m.instant_count_bound() >= instants.len() as f64);
    for t in [1.0, 1.5, 3.5, 0.0, 4.0] {
        assert!(instants.contains(&t), "{t}");
    }
    // Every delivered arrival is an instant; a sample dropped on its only link is not.
    let l = m.link(1, 0).unwrap();
    let other = m.link(2, 1).unwrap();
    let others: Vec<f64> = (0..tm.sample_count(7e-3))
        .filter(|&k| !other.dropped(2025, k))
        .map(|k| other.arrival_instant(&tm, k))
        .collect();
    let (mut delivered, mut dropped_only) = (0, 0);
    for k in 0..tm.sample_count(1e-2) {
        let a = l.arrival_instant(&tm, k);
        let shared = tm.sample_at(1e-2, a).is_some()
            || tm.sample_at(7e-3, a).is_some()
            || others.contains(&a);
        if a > tm.t_end || shared {
            continue;
        }
        let present = instants.binary_search_by(|x| x.total_cmp(&a)).is_ok();
        assert_eq!(present, !l.dropped(2025, k), "sample {k} at {a}");
        delivered += usize::from(present);
        dropped_only += usize::from(!present);
    }
    assert!(
        delivered > 10 && dropped_only > 100,
        "{delivered} {dropped_only}"
    );
}

// --- switching edges --------------------------------------------------------------------------

#[test]
fn active_intervals_are_validated() {
    use IntervalError::*;
    let err = |v: Vec<[f64; 2]>| ActiveIntervals::new(v).unwrap_err();
    assert_eq!(err(vec![]), Empty);
    assert!(matches!(
        err(vec![[f64::NAN, 1.0]]),
        NotFinite { index: 1, .. }
    ));
    assert!(matches!(
        err(vec![[0.0, 1.0], [2.0, f64::NAN]]),
        NotFinite { index: 2, .. }
    ));
    assert!(matches!(
        err(vec![[f64::NEG_INFINITY, 1.0]]),
        NotFinite { .. }
    ));
    assert!(matches!(err(vec![[1.0, 1.0]]), Reversed { index: 1, .. }));
    assert!(matches!(err(vec![[2.0, 1.0]]), Reversed { .. }));
    assert!(matches!(
        err(vec![[0.0, 1.0], [0.5, 2.0]]),
        Overlapping { index: 2, .. }
    ));
    assert!(matches!(
        err(vec![[0.0, 1.0], [1.0, 2.0]]),
        Overlapping { .. }
    ));
    assert!(matches!(
        err(vec![[2.0, 3.0], [0.0, 1.0]]),
        Overlapping { .. }
    ));
    assert!(ActiveIntervals::new(vec![[0.0, 1.0], [1.5, f64::INFINITY]]).is_ok());
    let msg = err(vec![[0.0, 1.0], [0.5, 2.0]]).to_string();
    assert!(msg.contains("interval 2"), "{msg}");
}

#[test]
fn activity_is_right_continuous() {
    let tm = timing(0.0, 10.0);
    let a = ActiveIntervals::new(vec![[0.0, 1.0], [1.5, f64::INFINITY]]).unwrap();
    assert!(a.is_active(&tm, 0.0));
    assert!(a.is_active(&tm, 1.0f64.next_down()));
    assert!(!a.is_active(&tm, 1.0));
    assert!(!a.is_active(&tm, 1.4));
    assert!(a.is_active(&tm, 1.5));
    assert!(a.is_active(&tm, 10.0));
    assert_eq!(
        a.switch_instants(&tm).collect::<Vec<_>>(),
        [0.0, 1.0, 1.5],
        "inf is no instant"
    );
}

#[test]
fn epochs_cover_the_run_and_change_at_every_switch() {
    let tm = timing(0.0, 10.0);
    let mut e12 = edge(0, 1, (0.0, 0.0), (0.0, 0.0));
    e12.active = Some(ActiveIntervals::new(vec![[0.0, 1.0], [1.5, 10.0]]).unwrap());
    let mut e23 = edge(1, 2, (0.0, 0.0), (0.0, 0.0));
    e23.active = Some(ActiveIntervals::new(vec![[1.0, 20.0]]).unwrap());
    let e13 = edge(0, 2, (0.0, 0.0), (0.0, 0.0));
    let m = model(tm, 1, vec![0.0; 3], vec![e12, e23, e13]);
    assert!(!m.is_continuous());
    let epochs = m.epochs();
    let want = [
        (0.0, 1.0, vec![true, false, true]),
        (1.0, 1.5, vec![false, true, true]),
        (1.5, 10.0, vec![true, true, true]),
    ];
    assert_eq!(epochs.len(), want.len());
    for (e, (start, end, active)) in epochs.iter().zip(want) {
        assert_eq!((e.start, e.end, &e.active), (start, end, &active));
    }
    // The end at 10 = t_end starts no epoch of its own; switch instants are grid instants.
    assert_eq!(m.instants(), [0.0, 1.0, 1.5, 10.0]);
    assert_eq!(m.switch_instants(), [0.0, 1.0, 1.5, 10.0]);
    let plain = model(
        tm,
        1,
        vec![0.0; 2],
        vec![edge(0, 1, (0.0, 0.0), (0.0, 0.0))],
    );
    assert!(plain.is_continuous());
    assert_eq!(plain.instants(), Vec::<f64>::new());
    assert_eq!(
        plain.epochs(),
        [Epoch {
            start: 0.0,
            end: 10.0,
            active: vec![true]
        }]
    );
}

// --- settings ---------------------------------------------------------------------------------

#[test]
fn bad_settings_are_refused_with_the_link_or_agent_named() {
    let tm = timing(0.0, 10.0);
    let new = |periods: Vec<f64>, edges: Vec<EdgeLinks>| {
        LinkModel::new(tm, 1, periods, edges).unwrap_err()
    };
    let ok = || vec![edge(0, 1, (0.0, 0.0), (0.0, 0.0))];
    let e = new(vec![1e-3, 0.0], vec![edge(0, 1, (0.0, 0.0), (1e-3, 0.0))]);
    assert!(
        matches!(
            e,
            LinkError::NeedsSampling {
                sender: 2,
                receiver: 1,
                what: "delay",
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("link 2 → 1"), "{e}");
    let e = new(vec![0.0, 0.0], vec![edge(0, 1, (0.0, 0.1), (0.0, 0.0))]);
    assert!(
        matches!(e, LinkError::NeedsSampling { what: "loss", .. }),
        "{e}"
    );
    for loss in [1.0, 1.5, -0.1, f64::NAN] {
        let e = new(vec![1e-3, 1e-3], vec![edge(0, 1, (0.0, loss), (0.0, 0.0))]);
        assert!(
            matches!(
                e,
                LinkError::BadLoss {
                    sender: 1,
                    receiver: 2,
                    ..
                }
            ),
            "{e}"
        );
    }
    for delay in [-1e-3, f64::NAN, f64::INFINITY] {
        let e = new(vec![1e-3, 1e-3], vec![edge(0, 1, (0.0, 0.0), (delay, 0.0))]);
        assert!(
            matches!(
                e,
                LinkError::BadDelay {
                    sender: 2,
                    receiver: 1,
                    ..
                }
            ),
            "{e}"
        );
    }
    for ts in [-1e-3, f64::NAN, f64::INFINITY] {
        let e = new(vec![0.0, ts], ok());
        assert!(matches!(e, LinkError::BadPeriod { agent: 2, .. }), "{e}");
    }
    let e = new(vec![1e-13, 0.0], ok());
    assert!(
        matches!(e, LinkError::PeriodTooSmall { agent: 1, .. }),
        "{e}"
    );
    let e = new(vec![0.0, 0.0], vec![edge(0, 2, (0.0, 0.0), (0.0, 0.0))]);
    assert!(
        matches!(e, LinkError::AgentOutOfRange { agent: 3, .. }),
        "{e}"
    );
    let e = new(vec![0.0, 0.0], vec![edge(1, 1, (0.0, 0.0), (0.0, 0.0))]);
    assert!(matches!(e, LinkError::SelfLoop { .. }), "{e}");
    let e = new(
        vec![0.0, 0.0],
        vec![
            edge(0, 1, (0.0, 0.0), (0.0, 0.0)),
            edge(1, 0, (0.0, 0.0), (0.0, 0.0)),
        ],
    );
    assert!(matches!(e, LinkError::DuplicateEdge { a: 2, b: 1 }), "{e}");
    let e = LinkModel::new(timing(0.0, f64::NAN), 1, vec![0.0; 2], ok()).unwrap_err();
    assert!(matches!(e, LinkError::Timing { .. }), "{e}");
}

#[test]
fn directed_links_round_trip_and_revalidate_their_intervals() {
    let mut l = sampled(0, 1, 1e-3, 2e-3, 0.25);
    // (JSON has no inf; the agent configuration travels as bincode, which has.)
    l.active = Some(ActiveIntervals::new(vec![[0.0, 1.0], [2.0, 3.0]]).unwrap());
    let json = serde_json::to_string(&l).unwrap();
    let back: DirectedLink = serde_json::from_str(&json).unwrap();
    assert_eq!(back, l);
    let bad = json.replace("[2.0,", "[0.5,");
    assert!(serde_json::from_str::<DirectedLink>(&bad).is_err(), "{bad}");
}

// --- held values ------------------------------------------------------------------------------

/// x̂_j(t) of a made-up sender, n = 2.
fn xhat(j: usize, t: f64) -> [f64; 2] {
    [j as f64 + t, (t * (j + 1) as f64).sin()]
}

/// A network of three agents on a path 1–2–3 with sampled, delayed, lossy and continuous links,
/// and a run that crosses a skipped interval.
fn path_model(seed: u64) -> LinkModel {
    let tm = LinkTiming {
        t0: 0.5,
        t_end: 1.0,
        skipped: Some(Skipped {
            t_minus: 0.79992,
            t_star: 0.8,
        }),
    };
    let mut e23 = edge(1, 2, (1e-3, 0.0), (0.0, 0.0));
    e23.active = Some(ActiveIntervals::new(vec![[0.6, 0.7]]).unwrap());
    model(
        tm,
        seed,
        vec![7e-4, 2.5e-3, 0.0],
        vec![edge(0, 1, (3e-3, 0.3), (0.0, 0.2)), e23],
    )
}

/// The grid a clock would build: the link instants and some points of its own, none in the
/// skipped interval.
fn grid(m: &LinkModel) -> Vec<f64> {
    let tm = m.timing();
    let s = tm.skipped.unwrap();
    let mut g = m.instants();
    g.extend(
        (0..1400)
            .map(|k| tm.t0 + k as f64 * 3.7e-4)
            .filter(|&t| t <= tm.t_end && !(t > s.t_minus && t < s.t_star)),
    );
    g.extend([s.t_minus, s.t_star, tm.t_end]);
    g.sort_by(f64::total_cmp);
    g.dedup();
    g
}

fn receivers(m: &LinkModel) -> Vec<(Vec<usize>, HeldLinks)> {
    let neighbours = [vec![1], vec![0, 2], vec![1]];
    neighbours
        .into_iter()
        .enumerate()
        .map(|(i, senders)| {
            let links = m.incoming(i, &senders).unwrap();
            let initial: Vec<f64> = senders.iter().flat_map(|&j| xhat(j, 0.5)).collect();
            let held = HeldLinks::new(*m.timing(), m.seed(), i, links, &initial, 2).unwrap();
            (senders, held)
        })
        .collect()
}

/// The held value by brute force: the latest sample not dropped whose arrival is ≤ t.
fn expected(m: &LinkModel, l: &DirectedLink, t: f64) -> [f64; 2] {
    let tm = m.timing();
    (0..tm.sample_count(l.sample_period))
        .rfind(|&k| !l.dropped(m.seed(), k) && l.arrival_instant(tm, k) <= t)
        .map_or(xhat(l.sender, tm.t0), |k| {
            xhat(l.sender, tm.sample_instant(l.sample_period, k))
        })
}

#[test]
fn held_values_follow_the_zero_order_hold_of_arrived_samples() {
    let m = path_model(2025);
    let mut rx = receivers(&m);
    let (mut changes, mut active_seen) = (0, [false; 2]);
    for &t in &grid(&m) {
        // Senders publish at their sampling instants; every receiver takes every sample.
        for j in 0..3 {
            if let Some(k) = m.sample_at(j, t) {
                for (senders, held) in rx.iter_mut() {
                    if let Some(slot) = senders.iter().position(|&s| s == j) {
                        held.push(slot, k, &xhat(j, t)).unwrap();
                    }
                }
            }
        }
        for (senders, held) in rx.iter_mut() {
            held.advance_to(t).unwrap();
            for slot in 0..senders.len() {
                let l = held.link(slot).clone();
                assert!(held.in_flight(slot) <= l.in_flight_bound());
                if !l.is_sampled() {
                    assert_eq!(held.held(slot), None);
                    continue;
                }
                let want = expected(&m, &l, t);
                assert_eq!(
                    held.held(slot).unwrap(),
                    want,
                    "{} → {} at {t}",
                    l.sender,
                    l.receiver
                );
                changes += usize::from(want != xhat(l.sender, 0.5));
                if l.active.is_some() {
                    active_seen[usize::from(held.is_active(slot, t))] = true;
                }
            }
        }
    }
    assert!(changes > 1000 && active_seen == [true, true]);
    // The receivers saw exactly what the model counts.
    let t_end = m.timing().t_end;
    for (senders, held) in &rx {
        for slot in 0..senders.len() {
            let l = held.link(slot);
            let c = l.counts(m.timing(), m.seed(), t_end);
            let h = held.counts(slot);
            assert_eq!(
                (h.received, h.dropped, h.delivered),
                (c.sent, c.dropped, c.delivered)
            );
            assert_eq!(c.sent, c.delivered + c.dropped + c.in_flight);
            if l.is_sampled() && l.loss > 0.0 {
                assert!(c.dropped > 0, "{l:?}");
            }
        }
    }
    assert_eq!(
        m.counts(t_end)[0],
        m.link(0, 1).unwrap().counts(m.timing(), 2025, t_end)
    );
}

#[test]
fn a_receiver_waits_only_for_samples_that_have_arrived() {
    let m = path_model(1);
    let tm = *m.timing();
    let l = m.link(0, 1).unwrap().clone();
    let mut held = HeldLinks::new(tm, 1, 1, vec![l.clone()], &xhat(0, 0.5), 2).unwrap();
    // Before the first arrival (t0 + 3 ms) nothing is needed: the receiver runs ahead.
    assert_eq!(held.required_sample(0, 0.5), None);
    assert_eq!(held.required_sample(0, 0.5029), None);
    held.advance_to(0.5).unwrap();
    let t = 0.6;
    let k = held.required_sample(0, t).unwrap();
    assert!(!l.dropped(1, k) && l.arrival_instant(&tm, k) <= t);
    assert!(l.arrival_instant(&tm, k + 1) > t || l.dropped(1, k + 1));
    // The sender has taken samples up to t − d and no further.
    assert!(tm.sample_instant(l.sample_period, k) <= t - l.delay + 1e-12);
    let e = held.advance_to(t).unwrap_err();
    assert!(
        matches!(
            e,
            LinkError::MissingSample {
                sender: 1,
                receiver: 2,
                ..
            }
        ),
        "{e}"
    );
    for i in 0..=k {
        held.push(0, i, &xhat(0, tm.sample_instant(l.sample_period, i)))
            .unwrap();
    }
    assert_eq!(held.required_sample(0, t), None);
    // The clock skipped every arrival between 0.5 and 0.6: that is refused.
    let e = held.advance_to(t).unwrap_err();
    assert!(matches!(e, LinkError::MissedInstant { .. }), "{e}");
}

#[test]
fn held_links_refuse_bad_pushes() {
    let tm = timing(0.0, 1.0);
    let l = sampled(0, 1, 1e-2, 0.0, 0.0);
    let mut held = HeldLinks::new(tm, 1, 1, vec![l.clone()], &[0.0, 0.0], 2).unwrap();
    let e = held.push(0, 1, &[1.0, 2.0]).unwrap_err();
    assert!(
        matches!(
            e,
            LinkError::OutOfOrder {
                want: 0,
                got: 1,
                ..
            }
        ),
        "{e}"
    );
    let e = held.push(0, 0, &[1.0]).unwrap_err();
    assert!(
        matches!(
            e,
            LinkError::SampleShape {
                got: 1,
                want: 2,
                ..
            }
        ),
        "{e}"
    );
    held.push(0, 0, &[1.0, 2.0]).unwrap();
    held.advance_to(0.0).unwrap();
    assert_eq!(held.held(0).unwrap(), [1.0, 2.0]);
    let e = held.advance_to(-1.0).unwrap_err();
    assert!(matches!(e, LinkError::TimeWentBack { .. }), "{e}");
    let e = held.advance_to(f64::NAN).unwrap_err();
    assert!(matches!(e, LinkError::TimeWentBack { .. }), "{e}");
    let continuous = sampled(0, 1, 0.0, 0.0, 0.0);
    let mut one = HeldLinks::new(tm, 1, 1, vec![continuous], &[0.0], 1).unwrap();
    let e = one.push(0, 0, &[1.0]).unwrap_err();
    assert!(matches!(e, LinkError::Continuous { .. }), "{e}");
    let e = HeldLinks::new(tm, 1, 1, vec![l.clone()], &[0.0], 2).unwrap_err();
    assert!(matches!(e, LinkError::InitialShape { .. }), "{e}");
    let e = HeldLinks::new(tm, 1, 0, vec![l], &[0.0, 0.0], 2).unwrap_err();
    assert!(
        matches!(
            e,
            LinkError::NotALink {
                sender: 1,
                receiver: 1
            }
        ),
        "{e}"
    );
    let m = model(
        tm,
        1,
        vec![0.0, 0.0],
        vec![edge(0, 1, (0.0, 0.0), (0.0, 0.0))],
    );
    assert!(matches!(
        m.incoming(0, &[1, 0]),
        Err(LinkError::NotALink {
            sender: 1,
            receiver: 1
        })
    ));
}

#[test]
fn a_dropped_first_sample_leaves_the_initial_value_held() {
    let tm = timing(0.0, 1.0);
    // Find a seed that drops sample 0 but not sample 1 on 1 → 2 at loss 0.5.
    let seed = (0..)
        .find(|&s| dropped(s, 2, 1, 0, 0.5) && !dropped(s, 2, 1, 1, 0.5))
        .unwrap();
    let l = sampled(0, 1, 0.1, 0.05, 0.5);
    let mut held = HeldLinks::new(tm, seed, 1, vec![l], &[7.0], 1).unwrap();
    held.push(0, 0, &[8.0]).unwrap();
    for t in [0.0, 0.05] {
        held.advance_to(t).unwrap();
        assert_eq!(held.held(0).unwrap(), [7.0]);
    }
    held.push(0, 1, &[9.0]).unwrap();
    held.advance_to(0.1).unwrap();
    assert_eq!(held.held(0).unwrap(), [7.0]);
    held.advance_to(0.15000000000000002).unwrap();
    assert_eq!(held.held(0).unwrap(), [9.0]);
    assert_eq!(
        held.counts(0),
        HeldCounts {
            received: 2,
            dropped: 1,
            delivered: 1
        }
    );
}
