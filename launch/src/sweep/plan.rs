//! From the command line to the runs of a sweep: `--set KEY=V1,V2,...` / `KEY=lo:hi:count` and
//! `--seeds A..B` into a [`SweepPlan`], and every combination validated into its scenario and
//! clock before the first run starts (a bad key, value or combination is exit 2 naming it).

use crate::error::BadInput;
use anyhow::Result;
use ptbc_numerics::scenario::{
    KeyPath, ScenarioDoc, Setting, linspace, read_document, split_values,
};
use ptbc_numerics::sweep::{SEED_KEY, SweepAxis, SweepPlan};
use ptbc_numerics::{Clock, Scenario};
use std::path::Path;

/// One run of the sweep, validated.
pub struct Run {
    pub settings: Vec<Setting>,
    pub scenario: Scenario,
    pub clock: Clock,
}

/// A sweep ready to go.
pub struct Prepared {
    pub doc: ScenarioDoc,
    pub base: Scenario,
    pub plan: SweepPlan,
    pub runs: Vec<Run>,
}

/// Reads the scenario, types every value and validates every combination.
pub fn prepare(
    scenario: Option<&Path>,
    sets: &[String],
    seeds: Option<&str>,
    flag: &str,
) -> Result<Prepared> {
    let doc = read_document(scenario)?;
    let base = Scenario::from_file(doc.file()?).map_err(|kind| ptbc_numerics::ScenarioError {
        origin: doc.origin.clone(),
        kind,
    })?;
    let mut axes: Vec<SweepAxis> = Vec::new();
    for arg in sets {
        let axis = parse_axis(&doc, arg, flag)?;
        if axes.iter().any(|a| a.key == axis.key) {
            return Err(BadInput(format!(
                "{flag} {arg}: {} is swept twice; give all its values in one {flag}",
                axis.key.as_str()
            ))
            .into());
        }
        axes.push(axis);
    }
    let seeds = seeds.map(parse_seeds).transpose()?;
    if seeds.is_some()
        && let Some(a) = axes.iter().find(|a| a.key.as_str() == SEED_KEY)
    {
        return Err(BadInput(format!(
            "{flag} {}=...: the seed is swept by --seeds already; give one of the two",
            a.key.as_str()
        ))
        .into());
    }
    let plan = SweepPlan { axes, seeds };
    let start = std::time::Instant::now();
    let runs = (0..plan.len())
        .map(|row| validate_row(&doc, &plan, row, flag, &base))
        .collect::<Result<Vec<_>>>()?;
    tracing::info!(
        "{} combinations validated in {:.2} s",
        runs.len(),
        start.elapsed().as_secs_f64()
    );
    Ok(Prepared {
        doc,
        base,
        plan,
        runs,
    })
}

/// `KEY=V1,V2,...` or `KEY=lo:hi:count`, each value typed for the key.
fn parse_axis(doc: &ScenarioDoc, arg: &str, flag: &str) -> Result<SweepAxis> {
    let bad = |why: String| BadInput(format!("{flag} {arg}: {why}"));
    let (key, values) = arg
        .split_once('=')
        .ok_or_else(|| bad("expected KEY=V1,V2,... or KEY=lo:hi:count".into()))?;
    let key = KeyPath::parse(key.trim()).map_err(bad)?;
    let texts = match linspace(values) {
        Some(r) => r.map_err(bad)?,
        None => split_values(values),
    };
    if texts.iter().any(String::is_empty) {
        return Err(bad("an empty value".into()).into());
    }
    let values = texts
        .iter()
        .map(|t| {
            doc.setting(&key, t)
                .map_err(|e| BadInput(format!("{flag} {e}")))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(SweepAxis { key, values })
}

/// `A..B` (both included) or `A`.
fn parse_seeds(text: &str) -> Result<(u64, u64)> {
    let bad = |why: &str| BadInput(format!("--seeds {text}: {why}"));
    let num = |s: &str| {
        s.trim()
            .parse::<u64>()
            .ok()
            .filter(|&v| i64::try_from(v).is_ok())
            .ok_or_else(|| bad("seeds are whole numbers from 0 to 2^63 − 1 (A..B, both included)"))
    };
    let (a, b) = match text.split_once("..") {
        Some((a, b)) => (num(a)?, num(b.trim_start_matches('='))?),
        None => {
            let a = num(text)?;
            (a, a)
        }
    };
    if a > b {
        return Err(bad("the first seed is above the last").into());
    }
    if b - a >= 10_000_000 {
        return Err(bad("more than 10 million seeds").into());
    }
    Ok((a, b))
}

/// The scenario and clock of run `row`; exit 2 naming the setting the problem is in.
fn validate_row(
    doc: &ScenarioDoc,
    plan: &SweepPlan,
    row: usize,
    flag: &str,
    base: &Scenario,
) -> Result<Run> {
    let settings = plan.combination(row);
    let combo = || {
        settings
            .iter()
            .map(|s| format!("{}={}", s.key.as_str(), s.text))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let file = doc
        .file_with(&settings)
        .map_err(|e| BadInput(format!("{flag} {e} (combination {})", combo())))?;
    let scenario = Scenario::from_file_sharing(file, base).map_err(|kind| {
        let culprit = kind_field(&kind).and_then(|field| {
            settings.iter().find(|s| {
                field == s.key.as_str()
                    || field.starts_with(&format!("{}.", s.key.as_str()))
                    || field.starts_with(&format!("{}[", s.key.as_str()))
            })
        });
        match culprit {
            Some(s) => BadInput(format!(
                "{flag} {}={}: {kind} (combination {})",
                s.key.as_str(),
                s.text,
                combo()
            )),
            None => BadInput(format!("combination {}: {kind}", combo())),
        }
    })?;
    let clock =
        Clock::new(&scenario).map_err(|e| BadInput(format!("combination {}: {e}", combo())))?;
    Ok(Run {
        settings,
        scenario,
        clock,
    })
}

fn kind_field(kind: &ptbc_numerics::scenario::ScenarioErrorKind) -> Option<&str> {
    match kind {
        ptbc_numerics::scenario::ScenarioErrorKind::Invalid { field, .. } => Some(field),
        _ => None,
    }
}
