//! Criterion benches of the numerics hot path, on the paper example: one evaluation of f(x)
//! (the compiled expressions), one RK4 step of one agent (the step function every agent
//! process runs), and one grid point of the whole in-process network.
//!
//! Run with `cargo bench -p ptbc-numerics --bench step`.

use criterion::{BatchSize, Criterion, criterion_group, criterion_main};
use ptbc_numerics::simulate::Network;
use ptbc_numerics::{Clock, ClockEntry, Scenario, StepKind};
use std::hint::black_box;

/// The paper example's network advanced to its first step after t = 1 (gains and disturbances
/// in their steady regime), and that step. Every iteration starts from a copy of this state:
/// stepping the same state over and over drifts it into subnormal numbers, which measured
/// three times slower than a real run.
fn paper_at_t1() -> (Scenario, Network, ClockEntry) {
    let scenario = Scenario::paper_example().expect("the embedded scenario is valid");
    let clock = Clock::new(&scenario).expect("the embedded scenario has a clock");
    let mut net = Network::new(&scenario).expect("the paper example's agents");
    for point in clock.cursor() {
        let entry = point.entry;
        if entry.kind == StepKind::Step && entry.t > 1.0 {
            return (scenario, net, entry);
        }
        net.advance(&entry).expect("the paper example stays finite");
    }
    panic!("the paper example has steps after t = 1");
}

fn expression(c: &mut Criterion) {
    let (scenario, net, _) = paper_at_t1();
    let f = &scenario.dynamics;
    let x: Vec<f64> = net.agents()[0].state()[..3].to_vec();
    let mut out = [0.0; 3];
    let mut scratch = vec![0.0; f.scratch_len()];
    c.bench_function("f(x) of the paper, 3 components", |b| {
        b.iter(|| {
            f.eval_into(black_box(&x), &mut out, &mut scratch);
            black_box(out)
        })
    });
}

fn agent_step(c: &mut Criterion) {
    let (_, net, entry) = paper_at_t1();
    let agent = net.agents()[0].clone();
    c.bench_function("one agent, one RK4 step (4 stages)", |b| {
        b.iter_batched_ref(
            || agent.clone(),
            |a| {
                a.begin(black_box(&entry));
                for stage in 0..4 {
                    a.evaluate(&entry, stage).expect("one step stays finite");
                }
            },
            BatchSize::SmallInput,
        )
    });
}

fn network_step(c: &mut Criterion) {
    let (_, net, entry) = paper_at_t1();
    c.bench_function("10 agents in process, one RK4 step", |b| {
        b.iter_batched_ref(
            || net.clone(),
            |n| n.advance(black_box(&entry)).expect("one step stays finite"),
            BatchSize::SmallInput,
        )
    });
}

criterion_group!(benches, expression, agent_step, network_step);
criterion_main!(benches);
