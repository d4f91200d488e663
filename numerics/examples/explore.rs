use ptbc_numerics::*;
fn main() {
    let args: Vec<String> = std::env::args().collect();
    let scale: f64 = args.get(1).map(|s| s.parse().unwrap()).unwrap_or(1.0);
    let mut file: scenario::ScenarioFile = toml::from_str(scenario::PAPER_EXAMPLE).unwrap();
    file.solver.step_scale = scale;
    if let Some(sf) = args.get(2) {
        file.solver.stability_fraction = sf.parse().unwrap();
    }
    if let Some(sf) = args.get(3) {
        file.solver.start_fraction = sf.parse().unwrap();
    }
    if let Some(k) = args.get(4) {
        if k == "asym" {
            file.protocol.kind = scenario::ProtocolKind::Asymptotic;
        }
        if k == "euler" {
            file.solver.scheme = scenario::Scheme::Euler;
        }
        if k == "nocos" {
            file.dynamics.f[1] = "0".into();
        }
    }
    let s = Scenario::from_file(file).unwrap();
    let t = std::time::Instant::now();
    let clock = Clock::new(&s).unwrap();
    println!(
        "A={} B={} points={} steps={} build={:?}",
        clock.stiffness_a,
        clock.stiffness_b,
        clock.len(),
        clock.steps(),
        t.elapsed()
    );
    let mut rows = Vec::new();
    let t = std::time::Instant::now();
    simulate::run_grid(&s, &clock, |e, _, tel| {
        rows.push(results::metrics_row(
            e.t,
            TelemetryLayout { n: 3, m: 2 },
            s.graph.signs(),
            tel,
        ));
        Ok(())
    })
    .unwrap();
    println!("sim {:?}", t.elapsed());
    let cps = [0.0, 0.3, 1.0, 2.0, 2.9, 2.99, 2.999];
    for r in &rows {
        if cps.contains(&r.t)
            || r.t == clock.entries()[clock.t_minus_index()].t
            || [3.0, 3.5, 5.0, 10.0].contains(&r.t)
        {
            println!(
                "t={:<22} Eyhat={:.15e} Ey={:.15e} obs={:.6e} dist={:.6e} u={:.6e}",
                r.t, r.e_yhat, r.e_y, r.observer_error, r.disturbance_error, r.control_max
            );
        }
    }
}
