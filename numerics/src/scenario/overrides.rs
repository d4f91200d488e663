//! Command-line changes to a scenario's disturbances (`--disturb`, `--no-disturbance`), applied to
//! the file before validation so their values are checked like the file's own.

use super::file::{DisturbanceAgent, ScenarioFile};

/// A `--disturb AGENT[@ONSET][=d1,d2,...]` request from the command line.
#[derive(Debug, Clone, PartialEq)]
pub struct DisturbanceOverride {
    /// 1-based.
    pub agent: usize,
    /// σ_i switches to 1 here; default t0.
    pub onset: Option<f64>,
    /// Exosystem state d_i at the onset; default the file's or the drawn one.
    pub d0: Option<Vec<f64>>,
}

impl std::str::FromStr for DisturbanceOverride {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let (head, d0) = match s.split_once('=') {
            Some((h, v)) => (h, Some(v)),
            None => (s, None),
        };
        let (agent, onset) = match head.split_once('@') {
            Some((a, t)) => (a, Some(t)),
            None => (head, None),
        };
        let agent: usize = agent.trim().parse().map_err(|_| {
            format!("`{s}`: the agent must be a positive integer (AGENT[@ONSET][=d1,d2,...])")
        })?;
        if agent == 0 {
            return Err(format!("`{s}`: agents are numbered from 1"));
        }
        let onset = onset
            .map(|t| {
                t.trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| format!("`{s}`: the onset `{t}` is not a finite number"))
            })
            .transpose()?;
        let d0 = d0
            .map(|v| {
                v.split(',')
                    .map(|x| {
                        x.trim()
                            .parse::<f64>()
                            .ok()
                            .filter(|v| v.is_finite())
                            .ok_or_else(|| {
                                format!(
                                    "`{s}`: `{x}` in the exosystem state is not a finite number"
                                )
                            })
                    })
                    .collect::<Result<Vec<f64>, String>>()
            })
            .transpose()?;
        Ok(Self { agent, onset, d0 })
    }
}

impl std::fmt::Display for DisturbanceOverride {
    /// The `--disturb` text this parses from (f64 `Display` round-trips exactly).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.agent)?;
        if let Some(t) = self.onset {
            write!(f, "@{t}")?;
        }
        if let Some(d) = &self.d0 {
            let parts: Vec<String> = d.iter().map(|v| v.to_string()).collect();
            write!(f, "={}", parts.join(","))?;
        }
        Ok(())
    }
}

/// Applies `--no-disturbance` and `--disturb` to a scenario file before validation, so their
/// values are validated like the file's own (agent range, onset range, length of d0).
pub fn apply_disturbance_overrides(
    file: &mut ScenarioFile,
    no_disturbance: bool,
    overrides: &[DisturbanceOverride],
) {
    if no_disturbance {
        file.disturbance.enabled = false;
        file.disturbance.agents.clear();
    }
    for o in overrides {
        file.disturbance.agents.retain(|a| a.id != o.agent);
        if o.d0.is_some() {
            for a in &mut file.initial.agents {
                if a.id == o.agent {
                    a.d0 = None;
                }
            }
        }
        file.disturbance.agents.push(DisturbanceAgent {
            id: o.agent,
            sigma: Some(true),
            onset: o.onset,
            d0: o.d0.clone(),
        });
    }
}
