//! Timing of ρ's estimate and proven bounds (docs/model.md §5) for n = 16 and n = 64: wall time
//! of `rho::estimate_rho` over the box [-10, 10]ⁿ, min / median / max of 7 runs. Not a test
//! assertion: the README records what it printed.
//!
//! Run with `cargo bench -p ptbc-numerics --bench rho`.

use ptbc_numerics::expr::Dynamics;
use ptbc_numerics::rho::estimate_rho;
use std::time::Instant;

/// Two families: one sine of the next component per row (the magnitude bound is exact), and a
/// coupled one with four entries a row whose bound does not meet the sample.
fn dynamics(n: usize, coupled: bool) -> Dynamics {
    let f: Vec<String> = (0..n)
        .map(|i| {
            let v = |k: usize| (i + k) % n + 1;
            if coupled {
                format!(
                    "0.3*sin(x{} + 0.5*x{}) + 0.2*cos(x{})*x{}/10",
                    v(0),
                    v(1),
                    v(3),
                    v(5)
                )
            } else {
                format!("{:.1}*sin(x{})", 0.5 + 0.1 * i as f64, v(1))
            }
        })
        .collect();
    Dynamics::compile(&f).expect("the benchmark's expressions parse")
}

fn main() {
    for n in [16, 64] {
        for coupled in [false, true] {
            let d = dynamics(n, coupled);
            let (lo, hi) = (vec![-10.0; n], vec![10.0; n]);
            let mut times = Vec::new();
            let mut last = None;
            for _ in 0..7 {
                let t = Instant::now();
                last = Some(estimate_rho(&d, &lo, &hi).expect("the Jacobian compiles"));
                times.push(t.elapsed().as_secs_f64());
            }
            times.sort_by(f64::total_cmp);
            let r = last.expect("seven runs");
            println!(
                "n = {n:>2} {:<8} ρ in [{:.6}, {:.6}]  min {:.3} s  median {:.3} s  max {:.3} s",
                if coupled { "coupled" } else { "chain" },
                r.lower,
                r.upper.unwrap_or(f64::INFINITY),
                times[0],
                times[3],
                times[6]
            );
        }
    }
}
