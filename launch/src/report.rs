//! What `ptbc` prints for a person: the conditions table, the run summary, a progress line.

use ptbc_numerics::conditions::{conditions, range_text};
use ptbc_numerics::{Clock, Scenario, Status, Summary};
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;
use std::time::Instant;

fn opt(v: Option<f64>) -> String {
    v.map_or_else(|| "never".to_string(), |x| format!("{x:.6e}"))
}

/// When E_y first fell below a threshold and from when on it stayed below, in words (summary.json
/// holds `null` for "never" and for "does not stay below").
fn below_text(s: &Summary, first: Option<f64>, stays: Option<f64>) -> String {
    let end = s
        .t_reached
        .map_or_else(|| "the end of the run".to_string(), |t| format!("t = {t}"));
    match (first, stays) {
        (None, _) => format!("never below, up to {end}"),
        (Some(f), Some(from)) => format!("first at t = {f}, below from t = {from} on"),
        (Some(f), None) if s.status == Status::Completed => {
            format!("first at t = {f}, but does not stay below up to {end}")
        }
        (Some(f), None) => {
            format!(
                "first at t = {f}; the run ended at {end}, so whether it stays below is unknown"
            )
        }
    }
}

/// `completed`, `failed`, `interrupted`: the words of summary.json.
pub fn status_str(s: Status) -> &'static str {
    match s {
        Status::Completed => "completed",
        Status::Failed => "failed",
        Status::Interrupted => "interrupted",
    }
}

pub fn check_text(s: &Scenario, clock: &Clock) -> String {
    let sp = &s.spectra;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "scenario {}: {} agents, n = {}, m = {}, l = {}, protocol {}, scheme {}",
        s.name,
        s.n_agents(),
        s.n(),
        s.m(),
        s.l(),
        s.protocol.kind.as_str(),
        s.solver.scheme.as_str()
    );
    let _ = writeln!(o, "\nspectra");
    let _ = writeln!(
        o,
        "  λ2(L) = {:.6}   λmax(L) = {:.6}",
        sp.laplacian_2, sp.laplacian_max
    );
    let _ = writeln!(
        o,
        "  λmin(CCᵀ) = {:.6}   λmax(CCᵀ) = {:.6}   λmax(CᵀC) = {:.6}",
        sp.cct_min, sp.cct_max, sp.ctc_max
    );
    let _ = writeln!(
        o,
        "  λmin(KKᵀ) = {:.6}   λmax(KᵀK) = {:.6}   ‖Q‖₂ = {:.6}",
        sp.kkt_min, sp.ktk_max, sp.q_norm
    );
    let _ = writeln!(o, "  g0 = {:.6}", sp.g0);
    let _ = writeln!(
        o,
        "  ρ = {:.9} ({}; box {:?} .. {:?})",
        sp.rho.value,
        if sp.rho.exact {
            "exact"
        } else {
            sp.rho.method.as_str()
        },
        sp.rho.box_lo,
        sp.rho.box_hi
    );
    let _ = writeln!(
        o,
        "  ρ proven in {} ({})",
        range_text(sp.rho.lower, sp.rho.upper),
        sp.rho.bound_method
    );
    let _ = writeln!(
        o,
        "\nschedule: {} grid points, {} steps; fastest mode bounded by Λ = {:.4}·c(t) + {:.4} 1/s",
        clock.len(),
        clock.steps(),
        clock.stiffness_a,
        clock.stiffness_b
    );
    let _ = writeln!(
        o,
        "\nTheorem 1 sufficient conditions (sufficient, not necessary)"
    );
    for c in conditions(s) {
        let _ = writeln!(
            o,
            "  [{}] {:<5} {}   {} {} {}   {}",
            match &c.proof {
                Some(p) if !p.decided => "??",
                _ if c.holds => "ok",
                _ => "!!",
            },
            c.id,
            c.statement,
            fmt_num(c.lhs),
            c.relation,
            fmt_num(c.rhs),
            c.status()
        );
        if let Some(n) = &c.note {
            let _ = writeln!(o, "                {n}");
        }
    }
    if conditions(s).iter().any(|c| !c.holds && !c.undecided()) {
        let _ = writeln!(
            o,
            "\nwarning: some sufficient conditions fail; the run is still allowed and shows what the mathematics gives"
        );
    } else if conditions(s).iter().any(|c| c.undecided()) {
        let _ = writeln!(
            o,
            "\nwarning: a sufficient condition is undecided (ρ's proven bounds straddle its threshold); the run is still allowed and shows what the mathematics gives"
        );
    }
    o
}

fn fmt_num(v: f64) -> String {
    if v == 0.0 || (1e-3..1e6).contains(&v.abs()) {
        format!("{v:.6}")
    } else {
        format!("{v:.6e}")
    }
}

pub fn check_json(s: &Scenario, clock: &Clock) -> String {
    let v = serde_json::json!({
        "scenario": s.name,
        "agents": s.n_agents(),
        "spectra": s.spectra,
        "conditions": conditions(s),
        "grid_points": clock.len(),
        "steps": clock.steps(),
    });
    serde_json::to_string_pretty(&v).unwrap_or_default()
}

/// What `ptbc run` and `ptbc simulate` print on stdout: the summary, or with `quiet` its one
/// line (scenario, status, E at T−, results directory).
pub fn summary_text(s: &Summary, out: &Path, quiet: bool) -> String {
    if quiet {
        return format!(
            "{}: {}{}; E_yhat(T-) = {}, E_y(T-) = {}; results in {}\n",
            s.scenario,
            status_str(s.status),
            s.reason
                .as_ref()
                .map(|r| format!(" ({r})"))
                .unwrap_or_default(),
            opt(s.consensus.e_yhat_t_minus),
            opt(s.consensus.e_y_t_minus),
            out.display()
        );
    }
    let mut o = String::new();
    let _ = writeln!(
        o,
        "{} — {:?}{}",
        s.scenario,
        s.status,
        s.reason
            .as_ref()
            .map(|r| format!(": {r}"))
            .unwrap_or_default()
    );
    let _ = writeln!(
        o,
        "  {} agents, protocol {}, scheme {} (order {}), {} steps, {:.3} s wall ({})",
        s.agents, s.protocol, s.scheme, s.scheme_order, s.steps, s.wall_time_s, s.execution.mode
    );
    let _ = writeln!(o, "  E_y(0)              = {}", opt(s.consensus.e_y0));
    let _ = writeln!(
        o,
        "  E_yhat(T-), E_y(T-) = {}, {}   (T- = {})",
        opt(s.consensus.e_yhat_t_minus),
        opt(s.consensus.e_y_t_minus),
        s.t_minus
    );
    let _ = writeln!(
        o,
        "  max after T         = E_yhat {}, E_y {}",
        opt(s.consensus.e_yhat_max_after_t),
        opt(s.consensus.e_y_max_after_t)
    );
    let _ = writeln!(
        o,
        "  E_y < 1e-3·E_y(0)   {}",
        below_text(s, s.consensus.first_below_1e3, s.stays_below_1e3_from)
    );
    let _ = writeln!(
        o,
        "  E_y < 1e-6·E_y(0)   {}",
        below_text(s, s.consensus.first_below_1e6, s.stays_below_1e6_from)
    );
    let _ = writeln!(o, "  max ‖u‖             = {}", opt(s.control_max));
    let failing: Vec<&str> = s
        .conditions
        .iter()
        .filter(|c| !c.holds && !c.undecided())
        .map(|c| c.id.as_str())
        .collect();
    let undecided: Vec<&str> = s
        .conditions
        .iter()
        .filter(|c| c.undecided())
        .map(|c| c.id.as_str())
        .collect();
    if !undecided.is_empty() {
        let _ = writeln!(
            o,
            "  conditions undecided: {} (see `ptbc check`)",
            undecided.join(", ")
        );
    }
    if !failing.is_empty() {
        let _ = writeln!(
            o,
            "  conditions failing  : {} (see `ptbc check`)",
            failing.join(", ")
        );
    }
    for n in &s.notes {
        let _ = writeln!(o, "  note: {n}");
    }
    let _ = writeln!(o, "  results in {}", out.display());
    o
}

/// A one-line progress display on a terminal; nothing otherwise (the log has the milestones).
pub struct Progress {
    tty: bool,
    total: usize,
    start: Instant,
    last: Option<Instant>,
}

impl Progress {
    pub fn new(tty: bool, total: usize) -> Self {
        Self {
            tty,
            total,
            start: Instant::now(),
            last: None,
        }
    }

    pub fn update(&mut self, point: usize, t: f64) {
        if !self.tty {
            return;
        }
        let now = Instant::now();
        if self
            .last
            .is_some_and(|l| now.duration_since(l).as_millis() < 100)
        {
            return;
        }
        self.last = Some(now);
        let rate = point as f64 / now.duration_since(self.start).as_secs_f64().max(1e-9);
        let pct = 100.0 * point as f64 / self.total.max(1) as f64;
        let width = 30;
        let filled = ((pct / 100.0) * width as f64) as usize;
        eprint!(
            "\r  [{}{}] {pct:5.1}%  t = {t:<10.6} {rate:>9.0} steps/s",
            "#".repeat(filled),
            " ".repeat(width - filled)
        );
        let _ = std::io::stderr().flush();
    }

    pub fn finish(&mut self) {
        if self.tty && self.last.is_some() {
            eprintln!();
        }
    }
}
