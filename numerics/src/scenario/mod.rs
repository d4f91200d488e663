//! Scenario files: the TOML format (every key of docs/model.md §1–§7 and the solver), its validation
//! into a [`Scenario`] the rest of the system can trust, and the seeded initial-condition draw.
//!
//! Validation happens once, before anything runs; every error names the key and, where there is
//! one, the agent (1-based) or edge. The submodules are private; everything public is re-exported
//! here, so `ptbc_numerics::scenario::X` is the one path of every item.
//!
//! - `file`: the serde structures of the format and their defaults;
//! - `read`: reading files and text, and the loading entry points of [`Scenario`];
//! - `validate`: the order of validation, and the spectra check at its end;
//! - `network`, `plant`, `protocol`, `solver`, `initial`, `disturbance`, `links`: one section
//!   each (`plant` also the agents' own f);
//! - `checks`, `limits`, `error`: what the sections share;
//! - `model`: the validated types;
//! - `overrides`: `--disturb` and `--no-disturbance`;
//! - `set`: any key by its dotted path (`ptbc sweep --set`, `ptbc compare --vary`).

mod checks;
mod disturbance;
mod error;
mod file;
mod initial;
mod limits;
mod links;
mod model;
mod network;
mod overrides;
mod plant;
mod protocol;
mod read;
mod set;
mod solver;
mod validate;

pub use error::{ScenarioError, ScenarioErrorKind};
pub use file::{
    AfterT, DisturbanceAgent, DisturbanceSection, DynamicsAgent, DynamicsSection, EdgeSpec,
    ExosystemSection, InitialAgent, InitialSection, LinkAgent, LinkEdge, LinksSection,
    NetworkSection, ProtocolKind, ProtocolSection, ScenarioFile, Scheme, SolverSection,
};
pub use limits::{
    MAX_AGENTS, MAX_DIMENSION, MAX_MAGNITUDE, MAX_NAME_LEN, MAX_SCENARIO_BYTES, MAX_STEPS_LIMIT,
};
pub use model::{AgentSetup, Protocol, Scenario, Solver, StepChoice, StepStop, pre_t_gap};
pub use overrides::{DisturbanceOverride, apply_disturbance_overrides};
pub use protocol::min_resolvable_t;
pub use read::{PAPER_EXAMPLE, read_document, read_file};
pub use set::{KeyPath, ScenarioDoc, SetError, Setting, linspace, split_values, value_text};

/// The generator of the initial-value draw, at the path it had before it moved to
/// [`crate::rng`].
pub use crate::rng::SplitMix64;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_example_loads() {
        let s = Scenario::paper_example().unwrap();
        assert_eq!(s.n_agents(), 10);
        assert_eq!((s.n(), s.m(), s.l()), (3, 2, 4));
        assert_eq!(s.graph.signs()[..5], [1, 1, 1, 1, -1]);
        for a in &s.agents {
            assert!(a.x0.iter().chain(&a.d0).all(|v| (-10.0..10.0).contains(v)));
            assert_eq!(a.onset, Some(0.0));
        }
    }

    #[test]
    fn resolved_scenario_round_trips_exactly() {
        let s = Scenario::paper_example().unwrap();
        let text = s.resolved_toml();
        let again = Scenario::from_toml_str(&text, "resolved").unwrap();
        assert_eq!(s.agents, again.agents);
        assert_eq!(s.resolved, again.resolved);
    }

    #[test]
    fn resolved_scenario_with_its_spectra() {
        let s = Scenario::paper_example().unwrap();
        let again = Scenario::from_resolved_toml(&s.resolved_toml(), "resolved", s.spectra.clone())
            .unwrap();
        assert_eq!(s.agents, again.agents);
        assert_eq!(s.resolved, again.resolved);
        assert_eq!(s.resolved_toml(), again.resolved_toml());
        assert_eq!(format!("{:?}", s.spectra), format!("{:?}", again.spectra));
        let e = Scenario::from_resolved_toml("name = 1", "x", s.spectra.clone()).unwrap_err();
        assert!(e.to_string().contains('x'), "{e}");
    }

    #[test]
    fn variants_share_the_spectra_only_where_they_are_the_same() {
        let base = Scenario::paper_example().unwrap();
        let (file, _) = read_file(None).unwrap();
        let mut seeded = file.clone();
        seeded.initial.seed = 77;
        let shared = Scenario::from_file_sharing(seeded.clone(), &base).unwrap();
        let fresh = Scenario::from_file(seeded).unwrap();
        assert_eq!(shared.resolved_toml(), fresh.resolved_toml());
        assert_eq!(
            format!("{:?}", shared.spectra),
            format!("{:?}", fresh.spectra)
        );
        let mut wide = file;
        wide.initial.x_range = [-20.0, 20.0];
        let shared = Scenario::from_file_sharing(wide.clone(), &base).unwrap();
        let fresh = Scenario::from_file(wide).unwrap();
        assert_eq!(shared.spectra.rho.box_hi, vec![20.0; 3]);
        assert_eq!(
            format!("{:?}", shared.spectra),
            format!("{:?}", fresh.spectra)
        );
    }
}
