//! The limits a scenario must keep, each with the reason it exists.

/// Scenario files larger than this are refused before parsing.
pub const MAX_SCENARIO_BYTES: u64 = 16 * 1024 * 1024;

/// Largest network a scenario may describe. Validation computes dense eigenvalues of N×N
/// matrices (O(N³)): about 1 s at N = 1000 and 10 s at N = 2000 on two cores, so a larger N is
/// refused before any matrix is built. The process network has its own, usually lower, limits
/// (file descriptors, processes; see `ptbc run`).
pub const MAX_AGENTS: usize = 2000;

/// Gains, weights and matrix entries beyond this magnitude are refused: the step schedule they
/// imply would not finish, and products of them overflow.
pub const MAX_MAGNITUDE: f64 = 1e9;

/// State, output and exosystem dimensions (n, m, l) beyond this are refused: the conditions check
/// differentiates f symbolically (n² derivatives) and samples its Jacobian, and every spectrum is
/// dense, so a larger model would take minutes or exhaust memory before anything runs.
pub const MAX_DIMENSION: usize = 64;

/// solver.max_steps beyond this is refused: the clock is walked as the run goes (no mode holds
/// the schedule in memory), but a larger budget would mean a run of many hours and a metrics.csv
/// of about 10 GB (100 bytes a grid point), almost surely a mistake in the scenario.
pub const MAX_STEPS_LIMIT: u64 = 100_000_000;

/// Longest scenario name, in characters: the name is the default results directory.
pub const MAX_NAME_LEN: usize = 128;
