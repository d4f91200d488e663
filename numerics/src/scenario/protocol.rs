//! Validation of `[protocol]`: the prescribed time and the gains.

use super::checks::check_finite;
use super::error::{ScenarioErrorKind, invalid};
use super::file::{AfterT, ProtocolKind, ProtocolSection, default_tau_max};
use super::model::Protocol;

/// The protocol of `[protocol]`: T > 0, h > 2, k1 > 0, α > 0, k2 ≥ 0 (Theorem 1), and a T the
/// clock resolves with `[solver].tau_max` (`tau_max`).
pub(super) fn validate_protocol(
    p: &ProtocolSection,
    tau_max: f64,
) -> Result<Protocol, ScenarioErrorKind> {
    for (name, v) in [
        ("protocol.T", p.t_prescribed),
        ("protocol.t0", p.t0),
        ("protocol.h", p.h),
        ("protocol.k1", p.k1),
        ("protocol.k2", p.k2),
        ("protocol.alpha", p.alpha),
    ] {
        check_finite(name, v)?;
    }
    if p.t_prescribed <= 0.0 {
        return Err(invalid(
            "protocol.T",
            format!(
                "{} ≤ 0: the prescribed time must be positive",
                p.t_prescribed
            ),
        ));
    }
    if p.h <= 2.0 {
        return Err(invalid(
            "protocol.h",
            format!(
                "{} ≤ 2: the exponent of μ(t) must exceed 2 (Theorem 1)",
                p.h
            ),
        ));
    }
    for (name, v) in [("protocol.k1", p.k1), ("protocol.alpha", p.alpha)] {
        if v <= 0.0 {
            return Err(invalid(name, format!("{v} ≤ 0: the gain must be positive")));
        }
    }
    if p.k2 < 0.0 {
        return Err(invalid(
            "protocol.k2",
            format!("{} < 0: the gain must not be negative", p.k2),
        ));
    }
    check_t_resolvable(p, tau_max)?;
    let after_t = after_t(p)?;
    Ok(Protocol {
        kind: p.kind,
        t_prescribed: p.t_prescribed,
        t0: p.t0,
        h: p.h,
        k1: p.k1,
        k2: p.k2,
        alpha: p.alpha,
        after_t,
    })
}

/// `protocol.after_T`: `hold_k1` (also when absent) or `repeat`, the latter only for the
/// prescribed protocol.
fn after_t(p: &ProtocolSection) -> Result<AfterT, ScenarioErrorKind> {
    let after_t = match p.after_t.as_deref() {
        None => AfterT::HoldK1,
        Some(v) if v == AfterT::HoldK1.as_str() => AfterT::HoldK1,
        Some(v) if v == AfterT::Repeat.as_str() => AfterT::Repeat,
        Some(v) => {
            return Err(invalid(
                "protocol.after_T",
                format!(
                    "{v:?} is not one of \"hold_k1\" (μ = 1 after T), \"repeat\" (a new window of length T at every t0 + kT)"
                ),
            ));
        }
    };
    if after_t == AfterT::Repeat && p.kind != ProtocolKind::Prescribed {
        return Err(invalid(
            "protocol.after_T",
            format!(
                "\"repeat\" needs kind = \"prescribed\": the {} protocol has no prescribed-time window to repeat",
                p.kind.as_str()
            ),
        ));
    }
    Ok(after_t)
}

/// Below this the last gap before T, ε = T·e^(−τ_max), loses double precision: near T the
/// steps are fractions of ε and the gain c is about k2·h/ε, so ε stays 2^52 times above the
/// smallest normal double (below it the grid collapses and the run shows nothing of the
/// protocol).
const MIN_PRE_T_GAP: f64 = f64::MIN_POSITIVE * 4_503_599_627_370_496.0;

/// The smallest T the clock resolves under the prescribed protocol: ε ≥ `MIN_PRE_T_GAP`, and
/// T spans at least 128 units in the last place of t0 (or no grid lies between t0 and T).
pub fn min_resolvable_t(t0: f64, tau_max: f64) -> f64 {
    (MIN_PRE_T_GAP * tau_max.exp()).max(128.0 * f64::EPSILON * t0.abs())
}

/// `v` to three significant digits, rounded up (a limit the user can copy).
fn three_digits_up(v: f64) -> String {
    let exp = v.log10().floor();
    let mantissa = (v / 10f64.powf(exp) * 100.0).ceil() / 100.0;
    format!("{mantissa}e{exp}")
}

/// Refuses a prescribed time the clock cannot resolve ([`min_resolvable_t`]).
fn check_t_resolvable(p: &ProtocolSection, tau_max: f64) -> Result<(), ScenarioErrorKind> {
    if p.kind != ProtocolKind::Prescribed {
        return Ok(());
    }
    // A bad τ_max is reported by the solver section; the limit is then that of the default.
    let tau_max = if tau_max.is_finite() && tau_max > 0.0 {
        tau_max
    } else {
        default_tau_max()
    };
    // A τ_max that no T satisfies is the solver section's to report.
    if (-tau_max).exp() <= 64.0 * f64::EPSILON {
        return Ok(());
    }
    let t_min = min_resolvable_t(p.t0, tau_max);
    if p.t_prescribed >= t_min {
        return Ok(());
    }
    let why = if MIN_PRE_T_GAP * tau_max.exp() >= t_min {
        format!(
            "with solver.tau_max = {tau_max} the last step before T ends ε = T·e^(−τ_max) before \
             it, and below ε = {} steps and gains lose double precision",
            three_digits_up(MIN_PRE_T_GAP)
        )
    } else {
        format!("T must span 128 units in the last place of t0 = {}", p.t0)
    };
    let mut t = String::new();
    crate::results::push_f64(&mut t, p.t_prescribed);
    Err(invalid(
        "protocol.T",
        format!(
            "{t} is below what the clock can resolve: T must be at least {} ({why})",
            three_digits_up(t_min)
        ),
    ))
}
