//! Checks shared by every section's validation: finite numbers within range, matrices and vectors
//! of the right shape, 1-based agent ids, the scenario name.

use super::error::{ScenarioErrorKind, invalid};
use super::limits::{MAX_MAGNITUDE, MAX_NAME_LEN};
use nalgebra::DMatrix;

/// A finite number within ±[`MAX_MAGNITUDE`].
pub(super) fn check_finite(field: &str, v: f64) -> Result<(), ScenarioErrorKind> {
    if !v.is_finite() {
        return Err(invalid(field, format!("{v} is not a finite number")));
    }
    if v.abs() > MAX_MAGNITUDE {
        return Err(invalid(
            field,
            format!("{v:e} is beyond the supported magnitude {MAX_MAGNITUDE:e}"),
        ));
    }
    Ok(())
}

/// A matrix from its rows, all of one length and finite, with the row and column counts other
/// keys imply (`Some((count, why))`).
pub(super) fn matrix(
    field: &str,
    rows: &[Vec<f64>],
    expect_rows: Option<(usize, &str)>,
    expect_cols: Option<(usize, &str)>,
) -> Result<DMatrix<f64>, ScenarioErrorKind> {
    if rows.is_empty() {
        return Err(invalid(field, "the matrix has no rows"));
    }
    let ncols = rows[0].len();
    if ncols == 0 {
        return Err(invalid(format!("{field}[0]"), "the row is empty"));
    }
    if let Some((r, why)) = expect_rows
        && rows.len() != r
    {
        return Err(invalid(
            field,
            format!("has {} rows but needs {r} ({why})", rows.len()),
        ));
    }
    for (i, row) in rows.iter().enumerate() {
        if row.len() != ncols {
            return Err(invalid(
                format!("{field}[{i}]"),
                format!(
                    "has {} entries but row 0 has {ncols}: every row needs the same length",
                    row.len()
                ),
            ));
        }
        for (j, &v) in row.iter().enumerate() {
            check_finite(&format!("{field}[{i}][{j}]"), v)?;
        }
    }
    if let Some((c, why)) = expect_cols
        && ncols != c
    {
        return Err(invalid(
            field,
            format!("has {ncols} columns but needs {c} ({why})"),
        ));
    }
    Ok(DMatrix::from_fn(rows.len(), ncols, |i, j| rows[i][j]))
}

/// The 0-based index of the 1-based agent `id`.
pub(super) fn agent_index(
    field: &str,
    id: usize,
    n_agents: usize,
) -> Result<usize, ScenarioErrorKind> {
    if id == 0 || id > n_agents {
        return Err(invalid(
            field,
            format!("agent {id} is out of range: agents are numbered 1..={n_agents}"),
        ));
    }
    Ok(id - 1)
}

/// The 0-based agent of entry `k` of a per-agent list `list` (`links.agents`, …), refused when
/// an earlier entry (recorded in `seen`) has the same agent: `what` says what there is one of.
pub(super) fn agent_entry(
    list: &str,
    k: usize,
    id: usize,
    seen: &mut [Option<usize>],
    what: &str,
) -> Result<usize, ScenarioErrorKind> {
    let field = format!("{list}[{k}].id");
    let i = agent_index(&field, id, seen.len())?;
    if let Some(first) = seen[i].replace(k) {
        return Err(invalid(
            field,
            format!("agent {} already has {list}[{first}]: {what}", i + 1),
        ));
    }
    Ok(i)
}

/// `len` finite components; `what` names the quantity whose length it must have.
pub(super) fn vector(
    field: &str,
    v: &[f64],
    len: usize,
    what: &str,
) -> Result<Vec<f64>, ScenarioErrorKind> {
    if v.len() != len {
        return Err(invalid(
            field,
            format!("has {} entries but {what} has {len} components", v.len()),
        ));
    }
    for (k, &x) in v.iter().enumerate() {
        check_finite(&format!("{field}[{k}]"), x)?;
    }
    Ok(v.to_vec())
}

/// The name is the default results directory, results/<name>: it must be one path component.
pub(super) fn check_name(name: &str) -> Result<(), ScenarioErrorKind> {
    if name.trim().is_empty() {
        return Err(invalid("name", "must not be empty"));
    }
    let chars = name.chars().count();
    if chars > MAX_NAME_LEN {
        return Err(invalid(
            "name",
            format!("is {chars} characters long; at most {MAX_NAME_LEN}"),
        ));
    }
    if let Some(c) = name
        .chars()
        .find(|&c| c == '/' || c == '\\' || c.is_control())
    {
        return Err(invalid(
            "name",
            format!(
                "{name:?} contains {c:?}: the name is the results directory results/<name>, so it \
                 cannot hold path separators or control characters"
            ),
        ));
    }
    if name == "." || name == ".." {
        return Err(invalid(
            "name",
            format!("{name:?} is not a usable results directory name (results/<name>)"),
        ));
    }
    Ok(())
}
