//! Validation of `[protocol]`: the prescribed time and the gains.

use super::checks::check_finite;
use super::error::{ScenarioErrorKind, invalid};
use super::file::ProtocolSection;
use super::model::Protocol;

/// The protocol of `[protocol]`: T > 0, h > 2, k1 > 0, α > 0, k2 ≥ 0 (Theorem 1).
pub(super) fn validate_protocol(p: &ProtocolSection) -> Result<Protocol, ScenarioErrorKind> {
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
    Ok(Protocol {
        kind: p.kind,
        t_prescribed: p.t_prescribed,
        t0: p.t0,
        h: p.h,
        k1: p.k1,
        k2: p.k2,
        alpha: p.alpha,
    })
}
