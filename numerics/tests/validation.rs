//! One test per validation rule of a scenario: each builds a bad scenario (the paper's example
//! with one thing wrong, or a small TOML text) and checks that it is refused with a message that
//! names the key, and the agent or edge where there is one.

use ptbc_numerics::clock::ClockError;
use ptbc_numerics::expr::ExprError;
use ptbc_numerics::graph::GraphError;
use ptbc_numerics::scenario::{
    DisturbanceAgent, DisturbanceOverride, EdgeSpec, InitialAgent, MAX_AGENTS, MAX_DIMENSION,
    MAX_STEPS_LIMIT, PAPER_EXAMPLE, ScenarioErrorKind, ScenarioFile, apply_disturbance_overrides,
};
use ptbc_numerics::{Clock, Scenario};

// ---------------------------------------------------------------------------------------------
// Helpers
// ---------------------------------------------------------------------------------------------

fn paper() -> ScenarioFile {
    toml::from_str(PAPER_EXAMPLE).expect("the paper example parses")
}

/// The paper's example with `old` (which must occur exactly once) replaced by `new`.
fn paper_text_with(old: &str, new: &str) -> String {
    assert_eq!(
        PAPER_EXAMPLE.matches(old).count(),
        1,
        "`{old}` must occur once in the paper example"
    );
    PAPER_EXAMPLE.replace(old, new)
}

/// Every message a user reads is one line and names its problem.
fn assert_message(message: &str, needles: &[&str]) {
    assert!(
        !message.contains('\n'),
        "the message spans several lines: {message}"
    );
    for needle in needles {
        assert!(
            message.contains(needle),
            "the message lacks {needle:?}: {message}"
        );
    }
}

/// toml's own messages (syntax, types, unknown or missing keys) keep its excerpt: the position
/// on the first line, then the source line with a caret under the problem, then what is wrong.
fn assert_toml_message(message: &str, needles: &[&str]) {
    let lines: Vec<&str> = message.lines().collect();
    assert!(
        lines[0].starts_with("scenario bad.toml: TOML parse error at line "),
        "the first line does not give the position: {message}"
    );
    assert!(
        lines.len() >= 4
            && lines[1..]
                .iter()
                .any(|l| l.trim_start().starts_with('|') && l.trim_end().ends_with('^')),
        "no caret line under the source line: {message}"
    );
    for needle in needles {
        assert!(
            message.contains(needle),
            "the message lacks {needle:?}: {message}"
        );
    }
}

fn refused(file: ScenarioFile) -> ScenarioErrorKind {
    match Scenario::from_file(file) {
        Ok(_) => panic!("the scenario was accepted"),
        Err(e) => e,
    }
}

/// The file is refused by an `Invalid` error on `field`, whose message holds every needle.
fn refused_at(file: ScenarioFile, field: &str, needles: &[&str]) {
    let kind = refused(file);
    let message = kind.to_string();
    match &kind {
        ScenarioErrorKind::Invalid { field: f, .. } => {
            assert_eq!(f, field, "wrong field in: {message}")
        }
        other => panic!("expected an Invalid error on {field}, got: {other}"),
    }
    assert!(message.starts_with(field), "{message}");
    assert_message(&message, needles);
}

/// The text is refused (syntax or validation); returns the whole message, origin included.
fn refused_text(text: &str) -> String {
    match Scenario::from_toml_str(text, "bad.toml") {
        Ok(_) => panic!("the scenario was accepted:\n{text}"),
        Err(e) => {
            let message = e.to_string();
            assert!(message.starts_with("scenario bad.toml: "), "{message}");
            message
        }
    }
}

fn edge(i: usize, j: usize) -> EdgeSpec {
    EdgeSpec {
        between: [i, j],
        weight: 1.0,
        sign: None,
    }
}

/// Index of the edge i–j in the paper example.
fn paper_edge(file: &ScenarioFile, i: usize, j: usize) -> usize {
    file.network
        .edges
        .iter()
        .position(|e| e.between == [i, j])
        .expect("edge in the paper example")
}

#[test]
fn the_base_scenario_is_valid() {
    let s = Scenario::from_file(paper()).expect("the paper example is valid");
    Clock::new(&s).expect("and has a clock");
}

// ---------------------------------------------------------------------------------------------
// Matrices
// ---------------------------------------------------------------------------------------------

#[test]
fn c_needs_n_columns() {
    let mut f = paper();
    f.dynamics.c = vec![vec![1.4, 0.0], vec![0.0, 0.8]];
    refused_at(
        f,
        "dynamics.C",
        &["has 2 columns but needs 3", "dynamics.f"],
    );
}

#[test]
fn k_needs_n_rows() {
    let mut f = paper();
    f.exosystem.k.pop();
    refused_at(f, "exosystem.K", &["has 2 rows but needs 3"]);
}

#[test]
fn k_needs_l_columns() {
    let mut f = paper();
    for row in &mut f.exosystem.k {
        row.pop();
    }
    refused_at(
        f,
        "exosystem.K",
        &["has 3 columns but needs 4", "exosystem.Q"],
    );
}

#[test]
fn q_must_be_square() {
    let mut f = paper();
    for row in &mut f.exosystem.q {
        row.pop();
    }
    refused_at(f, "exosystem.Q", &["4×3", "square"]);
    let mut f = paper();
    f.exosystem.q.pop();
    refused_at(f, "exosystem.Q", &["3×4", "square"]);
}

#[test]
fn ragged_rows_are_refused() {
    let mut f = paper();
    f.dynamics.c[1].pop();
    refused_at(f, "dynamics.C[1]", &["has 2 entries but row 0 has 3"]);
    let mut f = paper();
    f.exosystem.q[2].push(0.0);
    refused_at(f, "exosystem.Q[2]", &["has 5 entries but row 0 has 4"]);
    let mut f = paper();
    f.exosystem.k[0].clear();
    refused_at(f, "exosystem.K[0]", &["the row is empty"]);
}

#[test]
fn empty_matrices_are_refused() {
    let mut f = paper();
    f.dynamics.c.clear();
    refused_at(f, "dynamics.C", &["no rows"]);
    let mut f = paper();
    f.exosystem.q.clear();
    refused_at(f, "exosystem.Q", &["no rows"]);
}

#[test]
fn dimensions_beyond_the_limit_are_refused() {
    let big = MAX_DIMENSION + 1;
    let mut f = paper();
    f.dynamics.f = vec!["0".into(); big];
    f.dynamics.c = vec![vec![1.0; big]];
    f.exosystem.k = vec![vec![1.0; 4]; big];
    refused_at(
        f,
        "dynamics.f",
        &[&format!("{big} components"), "limited to"],
    );

    let mut f = paper();
    f.dynamics.c = vec![vec![1.0, 0.0, 0.0]; big];
    refused_at(f, "dynamics.C", &[&format!("has {big} rows"), "limited to"]);

    let mut f = paper();
    f.exosystem.q = vec![vec![0.0; big]; big];
    refused_at(
        f,
        "exosystem.Q",
        &[&format!("has {big} rows"), "limited to"],
    );
}

#[test]
fn k_without_full_row_rank_is_refused_when_a_disturbance_acts() {
    let mut f = paper();
    f.exosystem.k[2] = vec![0.0; 4];
    refused_at(f, "exosystem.K", &["rank", "disturbance"]);
    // Without any disturbance K plays no part.
    let mut f = paper();
    f.exosystem.k[2] = vec![0.0; 4];
    f.disturbance.enabled = false;
    Scenario::from_file(f).expect("K is unused without a disturbance");
}

// ---------------------------------------------------------------------------------------------
// Numbers
// ---------------------------------------------------------------------------------------------

#[test]
fn toml_nan_and_inf_are_refused_and_named() {
    for (old, new, field) in [
        ("k1 = 3.4", "k1 = nan", "protocol.k1"),
        ("alpha = 2.97", "alpha = inf", "protocol.alpha"),
        ("T = 3.0", "T = -inf", "protocol.T"),
        ("t0 = 0.0", "t0 = nan", "protocol.t0"),
        (
            "[0.0, 0.0, -1.4, 0.0]",
            "[0.0, 0.0, -inf, 0.0]",
            "exosystem.Q[2][2]",
        ),
        ("[1.4, 0.0, 0.0]", "[1.4, nan, 0.0]", "dynamics.C[0][1]"),
        (
            "[0.0, 0.0, 1.2, 0.0],\n]",
            "[0.0, 0.0, 1.2, +inf],\n]",
            "exosystem.K[2][3]",
        ),
        (
            "{ between = [2, 3] }",
            "{ between = [2, 3], weight = nan }",
            "network.edges[1].weight",
        ),
        (
            "x_range = [-10.0, 10.0]",
            "x_range = [-10.0, inf]",
            "initial.x_range[1]",
        ),
        (
            "d_range = [-10.0, 10.0]",
            "d_range = [nan, 10.0]",
            "initial.d_range[0]",
        ),
        ("t_end = 10.0", "t_end = inf", "solver.t_end"),
        (
            "record_interval = 0.01",
            "record_interval = nan",
            "solver.record_interval",
        ),
        (
            "checkpoints = [1.0, 2.0,",
            "checkpoints = [1.0, nan,",
            "solver.checkpoints[1]",
        ),
    ] {
        let message = refused_text(&paper_text_with(old, new));
        assert_message(&message, &[field, "not a finite number"]);
    }
}

#[test]
fn non_finite_values_in_explicit_vectors_are_named() {
    let mut f = paper();
    f.initial.agents.push(InitialAgent {
        id: 4,
        x0: Some(vec![1.0, f64::NAN, 0.0]),
        ..Default::default()
    });
    refused_at(f, "initial.agents[0].x0[1]", &["not a finite number"]);
    let mut f = paper();
    f.disturbance.agents.push(DisturbanceAgent {
        id: 2,
        onset: Some(f64::INFINITY),
        ..Default::default()
    });
    refused_at(f, "disturbance.agents[0].onset", &["not a finite number"]);
}

#[test]
fn absurd_magnitudes_are_refused() {
    for (old, new, field) in [
        ("k1 = 3.4", "k1 = 1e308", "protocol.k1"),
        ("k2 = 0.8", "k2 = 1e300", "protocol.k2"),
        ("alpha = 2.97", "alpha = 1e10", "protocol.alpha"),
        ("h = 3.0", "h = 1e200", "protocol.h"),
        ("T = 3.0", "T = 1e100", "protocol.T"),
        (
            "{ between = [2, 3] }",
            "{ between = [2, 3], weight = 1e308 }",
            "network.edges[1].weight",
        ),
        ("[1.4, 0.0, 0.0]", "[1.4e300, 0.0, 0.0]", "dynamics.C[0][0]"),
        (
            "[-0.4, 0.0, 0.0, 0.0]",
            "[-1.7e308, 0.0, 0.0, 0.0]",
            "exosystem.Q[0][0]",
        ),
        (
            "x_range = [-10.0, 10.0]",
            "x_range = [-1e308, 1e308]",
            "initial.x_range[0]",
        ),
        ("t_end = 10.0", "t_end = 1e20", "solver.t_end"),
    ] {
        let message = refused_text(&paper_text_with(old, new));
        assert_message(&message, &[field, "beyond the supported magnitude"]);
    }
}

#[test]
fn gains_within_range_that_need_too_many_steps_are_refused_by_the_clock() {
    // Accepted by validation, but the step schedule would not finish.
    for (old, new) in [
        ("k1 = 3.4", "k1 = 1e8"),
        ("alpha = 2.97", "alpha = 1e9"),
        ("checkpoints = [", "max_steps = 1000\ncheckpoints = ["),
    ] {
        let text = paper_text_with(old, new);
        let s = Scenario::from_toml_str(&text, "bad.toml").expect("valid scenario");
        let err = Clock::new(&s).expect_err("too many steps");
        assert!(matches!(err, ClockError::TooManySteps { .. }), "{err}");
        assert_message(&err.to_string(), &["solver.max_steps", "steps"]);
    }
}

#[test]
fn max_steps_must_be_positive_and_bounded() {
    let mut f = paper();
    f.solver.max_steps = 0;
    refused_at(f, "solver.max_steps", &["at least one step"]);
    let mut f = paper();
    f.solver.max_steps = MAX_STEPS_LIMIT + 1;
    refused_at(
        f,
        "solver.max_steps",
        &[
            "beyond what ptbc supports",
            "grid points of one run",
            "metrics.csv",
        ],
    );
    let mut f = paper();
    f.solver.max_steps = u64::MAX;
    refused_at(f, "solver.max_steps", &["beyond what ptbc supports"]);
}

// ---------------------------------------------------------------------------------------------
// Agents and edges
// ---------------------------------------------------------------------------------------------

#[test]
fn agent_counts_out_of_range_are_refused() {
    for agents in [0, 1] {
        let mut f = paper();
        f.network.agents = agents;
        refused_at(
            f,
            "network.agents",
            &[&format!("{agents} agents"), "at least 2"],
        );
    }
    for agents in [MAX_AGENTS + 1, 10_000_000] {
        let mut f = paper();
        f.network.agents = agents;
        f.network.groups = None;
        let start = std::time::Instant::now();
        refused_at(
            f,
            "network.agents",
            &[&agents.to_string(), "beyond what ptbc supports"],
        );
        assert!(
            start.elapsed().as_secs() < 2,
            "refusing took {:?}",
            start.elapsed()
        );
    }
}

#[test]
fn edge_endpoints_out_of_range_are_named() {
    let mut f = paper();
    f.network.edges[3].between = [4, 11];
    refused_at(
        f,
        "network.edges[3].between",
        &["agent 11 is out of range", "1..=10"],
    );
    let mut f = paper();
    f.network.edges[0].between = [0, 2];
    refused_at(f, "network.edges[0].between", &["agent 0 is out of range"]);
}

#[test]
fn group_members_out_of_range_are_named() {
    let mut f = paper();
    f.network.groups.as_mut().unwrap()[1].push(11);
    refused_at(f, "network.groups[1]", &["agent 11 is out of range"]);
    let mut f = paper();
    f.network.groups.as_mut().unwrap()[0].push(0);
    refused_at(f, "network.groups[0]", &["agent 0 is out of range"]);
}

#[test]
fn initial_and_disturbance_agents_out_of_range_are_named() {
    let mut f = paper();
    f.initial.agents.push(InitialAgent {
        id: 3,
        ..Default::default()
    });
    f.initial.agents.push(InitialAgent {
        id: 12,
        x0: Some(vec![0.0; 3]),
        ..Default::default()
    });
    refused_at(
        f,
        "initial.agents[1].id",
        &["agent 12 is out of range", "1..=10"],
    );
    let mut f = paper();
    f.disturbance.agents.push(DisturbanceAgent {
        id: 0,
        ..Default::default()
    });
    refused_at(f, "disturbance.agents[0].id", &["agent 0 is out of range"]);
}

#[test]
fn agents_configured_twice_are_refused() {
    let mut f = paper();
    for _ in 0..2 {
        f.initial.agents.push(InitialAgent {
            id: 7,
            ..Default::default()
        });
    }
    refused_at(f, "initial.agents[1].id", &["agent 7", "initial.agents[0]"]);
    let mut f = paper();
    for _ in 0..2 {
        f.disturbance.agents.push(DisturbanceAgent {
            id: 5,
            ..Default::default()
        });
    }
    refused_at(
        f,
        "disturbance.agents[1].id",
        &["agent 5", "disturbance.agents[0]"],
    );
}

#[test]
fn self_loops_are_refused() {
    let mut f = paper();
    f.network.edges[5].between = [6, 6];
    refused_at(f, "network.edges[5].between", &["self-loop at agent 6"]);
}

#[test]
fn duplicate_edges_are_refused_in_either_orientation() {
    let mut f = paper();
    let first = paper_edge(&f, 2, 3);
    f.network.edges.push(edge(3, 2));
    let k = f.network.edges.len() - 1;
    refused_at(
        f,
        &format!("network.edges[{k}]"),
        &["duplicate edge 2–3", &format!("network.edges[{first}]")],
    );
    let mut f = paper();
    f.network.edges.insert(2, edge(1, 2));
    refused_at(
        f,
        "network.edges[2]",
        &["duplicate edge 1–2", "network.edges[0]"],
    );
}

#[test]
fn weights_must_be_positive() {
    for w in [-1.0, 0.0, -0.0] {
        let mut f = paper();
        f.network.edges[2].weight = w;
        refused_at(f, "network.edges[2].weight", &["≤ 0", "positive"]);
    }
}

#[test]
fn signs_must_be_plus_or_minus_one() {
    for s in [0, 2, -2, i64::MAX] {
        let mut f = paper();
        f.network.edges[4].sign = Some(s);
        refused_at(f, "network.edges[4].sign", &[&s.to_string(), "+1", "-1"]);
    }
    let message = refused_text(&paper_text_with(
        "{ between = [1, 5], sign = -1 }",
        "{ between = [1, 5], sign = \"-\" }",
    ));
    assert_toml_message(&message, &["sign", "invalid type"]);
}

#[test]
fn no_edges_is_refused() {
    let mut f = paper();
    f.network.edges.clear();
    refused_at(f, "network.edges", &["no edges", "connected"]);
}

#[test]
fn a_disconnected_graph_names_its_components() {
    let mut f = paper();
    f.network.edges.retain(|e| e.sign.is_none());
    let kind = refused(f);
    assert!(
        matches!(
            kind,
            ScenarioErrorKind::Graph(GraphError::Disconnected { .. })
        ),
        "{kind}"
    );
    assert_message(
        &kind.to_string(),
        &[
            "network.edges",
            "not connected",
            "{1, 2, 3, 4} and {5, 6, 7, 8, 9, 10}",
        ],
    );
}

#[test]
fn a_graph_of_many_components_is_summarised() {
    let mut f = paper();
    f.network.agents = 1000;
    f.network.groups = None;
    f.network.edges = vec![edge(1, 2)];
    let message = refused(f).to_string();
    assert_message(
        &message,
        &[
            "not connected",
            "{1, 2} and {3} and",
            "991 more (999 components in all)",
        ],
    );
    assert!(message.len() < 500, "{message}");

    // A large component is listed by its first agents and its size.
    let mut f = paper();
    f.network.agents = 1000;
    f.network.groups = None;
    f.network.edges = (1..500).map(|i| edge(i, i + 1)).collect();
    let message = refused(f).to_string();
    assert_message(
        &message,
        &["{1, 2, 3, 4, 5, 6, 7, 8, … (500 agents)} and {501} and"],
    );
    assert!(message.len() < 500, "{message}");
}

#[test]
fn an_unbalanced_graph_without_groups_names_an_odd_cycle() {
    let mut f = paper();
    f.network.groups = None;
    let k = paper_edge(&f, 2, 4);
    f.network.edges[k].sign = Some(-1);
    let signs: Vec<i64> = f
        .network
        .edges
        .iter()
        .map(|e| e.sign.unwrap_or(1))
        .collect();
    let edges: Vec<[usize; 2]> = f.network.edges.iter().map(|e| e.between).collect();
    let kind = refused(f);
    let ScenarioErrorKind::Graph(GraphError::Unbalanced { cycle, negative }) = &kind else {
        panic!("expected Unbalanced, got {kind}");
    };
    // The cycle is made of edges of the graph and has an odd number of negative ones.
    let mut counted = 0;
    for i in 0..cycle.len() {
        let (a, b) = (cycle[i] + 1, cycle[(i + 1) % cycle.len()] + 1);
        let e = edges
            .iter()
            .position(|e| *e == [a, b] || *e == [b, a])
            .unwrap_or_else(|| panic!("{a}–{b} of the named cycle is not an edge"));
        if signs[e] < 0 {
            counted += 1;
        }
    }
    assert_eq!(counted, *negative);
    assert_eq!(negative % 2, 1);
    let shown: Vec<String> = cycle
        .iter()
        .chain(cycle.first())
        .map(|a| (a + 1).to_string())
        .collect();
    assert_message(
        &kind.to_string(),
        &[
            "network.edges",
            "not structurally balanced",
            "odd number",
            &shown.join("–"),
            "network.groups",
        ],
    );
}

#[test]
fn signs_that_disagree_with_the_groups_name_the_edge() {
    let mut f = paper();
    f.network.edges[0].sign = Some(-1);
    let kind = refused(f);
    assert!(
        matches!(
            kind,
            ScenarioErrorKind::Graph(GraphError::SignDisagrees { edge: 0, .. })
        ),
        "{kind}"
    );
    assert_message(
        &kind.to_string(),
        &["network.edges[0] (1–2)", "sign -1", "V1", "needs sign +1"],
    );
    let mut f = paper();
    let k = paper_edge(&f, 3, 8);
    f.network.edges[k].sign = Some(1);
    assert_message(
        &refused(f).to_string(),
        &[
            &format!("network.edges[{k}] (3–8)"),
            "sign +1",
            "needs sign -1",
        ],
    );
}

#[test]
fn groups_must_be_two_lists_covering_every_agent_once() {
    let mut f = paper();
    f.network.groups.as_mut().unwrap()[1].retain(|&a| a != 9);
    refused_at(f, "network.groups", &["agent 9 is in neither group"]);
    let mut f = paper();
    f.network.groups.as_mut().unwrap()[1].push(4);
    refused_at(f, "network.groups[1]", &["agent 4 is listed twice"]);
    let mut f = paper();
    f.network.groups.as_mut().unwrap()[0].push(2);
    refused_at(f, "network.groups[0]", &["agent 2 is listed twice"]);
    let mut f = paper();
    f.network.groups.as_mut().unwrap().push(vec![]);
    refused_at(f, "network.groups", &["3 lists", "exactly two"]);
    let mut f = paper();
    f.network.groups = Some(vec![(1..=10).collect()]);
    refused_at(f, "network.groups", &["1 lists", "exactly two"]);
}

// ---------------------------------------------------------------------------------------------
// Protocol and solver
// ---------------------------------------------------------------------------------------------

#[test]
fn h_must_exceed_two() {
    for h in [2.0, 1.0, 0.0, -3.0] {
        let mut f = paper();
        f.protocol.h = h;
        refused_at(f, "protocol.h", &["≤ 2", "Theorem 1"]);
    }
}

#[test]
fn t_must_be_positive() {
    for t in [0.0, -3.0] {
        let mut f = paper();
        f.protocol.t_prescribed = t;
        refused_at(f, "protocol.T", &["≤ 0", "prescribed time"]);
    }
}

#[test]
fn gains_must_have_their_signs() {
    let mut f = paper();
    f.protocol.k1 = 0.0;
    refused_at(f, "protocol.k1", &["positive"]);
    let mut f = paper();
    f.protocol.alpha = -1.0;
    refused_at(f, "protocol.alpha", &["positive"]);
    let mut f = paper();
    f.protocol.k2 = -0.1;
    refused_at(f, "protocol.k2", &["not be negative"]);
}

#[test]
fn the_run_must_end_after_it_starts() {
    let mut f = paper();
    f.solver.t_end = -1.0;
    refused_at(f, "solver.t_end", &["t0 = 0", "must end after it starts"]);
    let mut f = paper();
    f.solver.t_end = 0.0;
    refused_at(f, "solver.t_end", &["must end after it starts"]);
    let mut f = paper();
    f.protocol.t0 = 5.0;
    f.solver.t_end = 5.0;
    f.solver.checkpoints.clear();
    refused_at(f, "solver.t_end", &["5 ≤ t0 = 5"]);
}

#[test]
fn solver_settings_out_of_range_are_named() {
    type Case = (fn(&mut ScenarioFile), &'static str, &'static str);
    let cases: [Case; 14] = [
        (|f| f.solver.tau_max = 0.0, "solver.tau_max", "≤ 0"),
        (
            |f| f.solver.post_t_step_scale = Some(0.5),
            "solver.post_T_step_scale",
            "without solver.step_scale",
        ),
        (
            |f| {
                f.solver.step_scale = Some(1.0);
                f.solver.post_t_step_scale = Some(2.6);
            },
            "solver.post_T_step_scale",
            "use at most 2.5",
        ),
        (
            |f| {
                f.protocol.after_t = Some("repeat".into());
                f.solver.step_scale = Some(1.0);
                f.solver.post_t_step_scale = Some(0.5);
            },
            "solver.post_T_step_scale",
            "no segment after T",
        ),
        (
            |f| f.solver.tau_max = 60.0,
            "solver.tau_max",
            "double precision",
        ),
        (
            |f| f.solver.step_scale = Some(-1.0),
            "solver.step_scale",
            "≤ 0",
        ),
        (
            |f| f.solver.step_scale = Some(1e9),
            "solver.step_scale",
            "stability region",
        ),
        (
            |f| f.solver.step_scale = Some(2.6),
            "solver.step_scale",
            "use at most 2.5",
        ),
        (
            |f| f.solver.stability_fraction = 1.5,
            "solver.stability_fraction",
            "(0, 1]",
        ),
        (
            |f| f.solver.start_fraction = 0.9,
            "solver.start_fraction",
            "stability_fraction",
        ),
        (|f| f.solver.dtau = Some(0.0), "solver.dtau", "positive"),
        (|f| f.solver.dt = Some(-1e-3), "solver.dt", "positive"),
        (
            |f| f.solver.record_interval = 0.0,
            "solver.record_interval",
            "≤ 0",
        ),
        (
            |f| f.initial.x_range = [5.0, -5.0],
            "initial.x_range",
            "reversed",
        ),
    ];
    for (mutate, field, needle) in cases {
        let mut f = paper();
        mutate(&mut f);
        refused_at(f, field, &[needle]);
    }
}

// ---------------------------------------------------------------------------------------------
// Expressions
// ---------------------------------------------------------------------------------------------

#[test]
fn an_expression_that_does_not_parse_names_its_component() {
    for (bad, needle) in [
        ("0.2*cos(x3", "`)`"),
        ("0.2*", "end of expression"),
        ("0.2 # x3", "`#`"),
        ("cosine(x3)", "unknown function `cosine`"),
        ("", "empty"),
    ] {
        let mut f = paper();
        f.dynamics.f[1] = bad.into();
        let kind = refused(f);
        assert!(
            matches!(
                kind,
                ScenarioErrorKind::Expr(ExprError::Parse { component: 1, .. })
            ),
            "{bad}: {kind}"
        );
        assert_message(
            &kind.to_string(),
            &["dynamics.f[1]", "does not parse", needle],
        );
    }
}

#[test]
fn an_expression_with_an_unknown_variable_names_it() {
    for (bad, variable) in [
        ("x4 + x1", "x4"),
        ("sin(y1)", "y1"),
        ("x0", "x0"),
        ("t", "t"),
    ] {
        let mut f = paper();
        f.dynamics.f[0] = bad.into();
        let kind = refused(f);
        assert!(
            matches!(&kind, ScenarioErrorKind::Expr(ExprError::UnknownVariable { component: 0, variable: v, .. }) if v == variable),
            "{bad}: {kind}"
        );
        assert_message(
            &kind.to_string(),
            &["dynamics.f[0]", &format!("`{variable}`"), "x1..x3"],
        );
    }
}

#[test]
fn no_expressions_is_refused() {
    let mut f = paper();
    f.dynamics.f.clear();
    refused_at(f, "dynamics.f", &["no components"]);
}

#[test]
fn an_overlong_expression_is_refused_before_it_can_exhaust_the_stack() {
    // Each of these overflowed the stack or ran for minutes before the length limit.
    let deep = 200_000;
    for bad in [
        format!("{}x1{}", "(".repeat(deep), ")".repeat(deep)),
        format!("{}x1", "-".repeat(deep)),
        vec!["x1"; deep].join("+"),
        format!("{}x2{}", "sin(".repeat(1000), ")".repeat(1000)),
        vec!["x2"; 1000].join("*"),
    ] {
        let mut f = paper();
        f.dynamics.f[2] = bad;
        let kind = refused(f);
        assert!(
            matches!(
                kind,
                ScenarioErrorKind::Expr(ExprError::TooLong { component: 2, .. })
            ),
            "{kind}"
        );
        let message = kind.to_string();
        assert_message(&message, &["dynamics.f[2]", "too long", "at most"]);
        assert!(message.len() < 300, "{message}");
    }
}

#[test]
fn an_expression_that_overflows_on_the_box_is_not_a_crash() {
    // ∂f/∂x is infinite over most of the initial box; the conditions check must cope.
    for bad in ["x1^1000", "exp(x1^3)", "1/(x1-x1)"] {
        let mut f = paper();
        f.dynamics.f[2] = bad.into();
        if let Ok(s) = Scenario::from_file(f) {
            let _ = Clock::new(&s);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// TOML
// ---------------------------------------------------------------------------------------------

#[test]
fn unknown_keys_are_named() {
    for (old, new, key) in [
        ("alpha = 2.97", "alpha = 2.97\ngain = 1.0", "gain"),
        (
            "name = \"paper-example-1\"",
            "name = \"x\"\nnmae = \"y\"",
            "nmae",
        ),
        (
            "{ between = [2, 3] }",
            "{ between = [2, 3], wieght = 2.0 }",
            "wieght",
        ),
        ("[solver]", "[solvr]", "solvr"),
        ("seed = 2025", "seed = 2025\nagents = []\nx0 = [1.0]", "x0"),
    ] {
        let message = refused_text(&paper_text_with(old, new));
        assert_toml_message(&message, &[&format!("unknown field `{key}`")]);
    }
}

#[test]
fn wrong_toml_types_are_refused() {
    for (old, new, needle) in [
        ("agents = 10", "agents = \"ten\"", "invalid type"),
        ("agents = 10", "agents = -10", "agents"),
        ("agents = 10", "agents = 10.5", "invalid type"),
        ("T = 3.0", "T = \"3\"", "invalid type"),
        ("{ between = [2, 3] }", "{ between = [2] }", "between"),
        ("{ between = [2, 3] }", "{ between = [2, 3, 4] }", "between"),
        ("seed = 2025", "seed = -1", "seed"),
        (
            "kind = \"prescribed\"",
            "kind = \"fast\"",
            "unknown variant `fast`",
        ),
        ("scheme = \"rk4\"", "scheme = 4", "scheme"),
        ("enabled = true", "enabled = \"yes\"", "invalid type"),
        ("f = [\"0.5*sin(x2)\",", "f = [0.5,", "invalid type"),
    ] {
        let message = refused_text(&paper_text_with(old, new));
        assert_toml_message(&message, &["TOML parse error", needle]);
    }
}

#[test]
fn syntax_errors_keep_the_source_line_and_the_caret() {
    let message = refused_text(&paper_text_with("k1 = 3.4", "k1 = = 3.4"));
    assert_toml_message(&message, &["TOML parse error at line"]);
    let lines: Vec<&str> = message.lines().collect();
    let at = lines
        .iter()
        .position(|l| l.ends_with("| k1 = = 3.4"))
        .unwrap_or_else(|| panic!("no source line: {message}"));
    // The caret stands under the second `=`.
    let col = lines[at].find("= =").expect("the source line") + 2;
    assert_eq!(lines[at + 1].find('^'), Some(col), "{message}");
    assert_eq!(lines.last(), Some(&"extra `=`, expected nothing"));
    let message = refused_text("");
    assert_toml_message(&message, &["missing field `name`"]);
    let huge = format!(
        "name = \"x\"\nv = {}{}\n",
        "[".repeat(100_000),
        "]".repeat(100_000)
    );
    let message = refused_text(&huge);
    assert_toml_message(&message, &["TOML parse error"]);
    assert!(message.len() < 2000, "{} bytes", message.len());
}

#[test]
fn names_must_be_a_usable_directory() {
    for (name, needle) in [
        ("", "must not be empty"),
        ("   ", "must not be empty"),
        ("../../etc", "path separators"),
        ("/tmp/x", "path separators"),
        ("a\\b", "path separators"),
        ("two\nlines", "control characters"),
        ("..", "not a usable"),
    ] {
        let mut f = paper();
        f.name = name.into();
        refused_at(f, "name", &[needle]);
    }
    let mut f = paper();
    f.name = "x".repeat(1000);
    refused_at(f, "name", &["1000 characters"]);
}

// ---------------------------------------------------------------------------------------------
// Initial values and disturbances
// ---------------------------------------------------------------------------------------------

#[test]
fn explicit_initial_vectors_need_the_right_length() {
    let cases: [(InitialAgent, &str, &str); 4] = [
        (
            InitialAgent {
                id: 2,
                x0: Some(vec![1.0, 2.0]),
                ..Default::default()
            },
            "initial.agents[0].x0",
            "has 2 entries but the state x has 3 components",
        ),
        (
            InitialAgent {
                id: 2,
                xhat0: Some(vec![0.0; 4]),
                ..Default::default()
            },
            "initial.agents[0].xhat0",
            "has 4 entries but the state x has 3",
        ),
        (
            InitialAgent {
                id: 2,
                d0: Some(vec![1.0; 3]),
                ..Default::default()
            },
            "initial.agents[0].d0",
            "has 3 entries but the exosystem state d has 4",
        ),
        (
            InitialAgent {
                id: 2,
                dhat0: Some(vec![]),
                ..Default::default()
            },
            "initial.agents[0].dhat0",
            "has 0 entries",
        ),
    ];
    for (agent, field, needle) in cases {
        let mut f = paper();
        f.initial.agents.push(agent);
        refused_at(f, field, &[needle]);
    }
    let mut f = paper();
    f.disturbance.agents.push(DisturbanceAgent {
        id: 6,
        d0: Some(vec![1.0; 5]),
        ..Default::default()
    });
    refused_at(f, "disturbance.agents[0].d0", &["has 5 entries", "has 4"]);
}

#[test]
fn d0_given_twice_is_refused() {
    let mut f = paper();
    f.initial.agents.push(InitialAgent {
        id: 8,
        d0: Some(vec![1.0; 4]),
        ..Default::default()
    });
    f.disturbance.agents.push(DisturbanceAgent {
        id: 8,
        onset: Some(1.0),
        d0: Some(vec![2.0; 4]),
        ..Default::default()
    });
    refused_at(
        f,
        "disturbance.agents[0].d0",
        &["agent 8", "also given in initial.agents[0].d0", "once"],
    );
}

#[test]
fn onsets_outside_the_run_are_refused() {
    for (onset, needle) in [
        (-0.5, "outside the run"),
        (10.0, "outside the run"),
        (42.0, "outside the run"),
        (3.0 - 1e-12, "last ε"),
    ] {
        let mut f = paper();
        f.disturbance.agents.push(DisturbanceAgent {
            id: 3,
            onset: Some(onset),
            ..Default::default()
        });
        refused_at(f, "disturbance.agents[0].onset", &[needle]);
    }
}

#[test]
fn onset_or_d0_without_sigma_is_refused() {
    let mut f = paper();
    f.disturbance.agents.push(DisturbanceAgent {
        id: 3,
        sigma: Some(false),
        onset: Some(1.0),
        ..Default::default()
    });
    refused_at(f, "disturbance.agents[0]", &["agent 3", "sigma = false"]);
}

#[test]
fn checkpoints_outside_the_run_are_refused() {
    for (t, needle) in [
        (0.0, "outside the run"),
        (-1.0, "outside the run"),
        (10.5, "outside the run"),
        (3.0 - 1e-12, "last ε"),
    ] {
        let mut f = paper();
        f.solver.checkpoints = vec![1.0, t];
        refused_at(f, "solver.checkpoints[1]", &[needle]);
    }
}

#[test]
fn command_line_disturbances_are_validated_like_the_file() {
    let over = |text: &str| -> Vec<DisturbanceOverride> { vec![text.parse().unwrap()] };
    let mut f = paper();
    apply_disturbance_overrides(&mut f, false, &over("99"));
    refused_at(f, "disturbance.agents[0].id", &["agent 99 is out of range"]);
    let mut f = paper();
    apply_disturbance_overrides(&mut f, true, &over("3=1,2"));
    refused_at(f, "disturbance.agents[0].d0", &["has 2 entries", "has 4"]);
    let mut f = paper();
    apply_disturbance_overrides(&mut f, false, &over("3@12.5"));
    refused_at(f, "disturbance.agents[0].onset", &["outside the run"]);
    for (bad, needle) in [
        ("x", "positive integer"),
        ("0", "numbered from 1"),
        ("-2", "positive integer"),
        ("3@nan", "not a finite number"),
        ("3@", "not a finite number"),
        ("3=1,,2", "not a finite number"),
        ("3=1,inf,2,3", "not a finite number"),
    ] {
        let err = bad.parse::<DisturbanceOverride>().unwrap_err();
        assert_message(&err, &[needle, &format!("`{bad}`")]);
    }
}
