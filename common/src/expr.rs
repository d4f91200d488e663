//! Plant nonlinearity f(x): one scalar expression per state component, parsed once and
//! evaluated without allocation on the hot path, plus its symbolic Jacobian for the Lipschitz
//! estimate of the conditions check.
//!
//! exmex orders an expression's variables by name (so `x10` sorts before `x2`) and only lists the
//! variables an expression actually uses; each compiled expression therefore carries its own map
//! from exmex's variable slots to state indices.

use exmex::{Differentiate, Express, FlatEx};
use thiserror::Error;

/// Why an expression of f was refused.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ExprError {
    #[error("dynamics.f[{component}] = \"{text}\" does not parse: {reason}")]
    Parse {
        component: usize,
        text: String,
        reason: String,
    },
    #[error(
        "dynamics.f[{component}] = \"{text}\" uses the unknown variable `{variable}`; \
         the state has {n} components, so only x1..x{n} are defined"
    )]
    UnknownVariable {
        component: usize,
        text: String,
        variable: String,
        n: usize,
    },
    #[error("dynamics.f[{component}] = \"{text}\" cannot be differentiated: {reason}")]
    Derivative {
        component: usize,
        text: String,
        reason: String,
    },
}

/// One scalar expression bound to the state vector.
#[derive(Debug, Clone)]
struct BoundExpr {
    flat: FlatEx<f64>,
    /// `state_index[slot]` is the state component exmex's variable `slot` stands for.
    state_index: Vec<usize>,
}

impl BoundExpr {
    fn bind(component: usize, text: &str, flat: FlatEx<f64>, n: usize) -> Result<Self, ExprError> {
        let mut state_index = Vec::with_capacity(flat.var_names().len());
        for name in flat.var_names() {
            let index = parse_state_variable(name)
                .filter(|&i| i < n)
                .ok_or_else(|| ExprError::UnknownVariable {
                    component,
                    text: text.to_string(),
                    variable: name.clone(),
                    n,
                })?;
            state_index.push(index);
        }
        Ok(Self { flat, state_index })
    }

    #[inline]
    fn eval(&self, x: &[f64], slots: &mut [f64]) -> f64 {
        let slots = &mut slots[..self.state_index.len()];
        for (slot, &i) in slots.iter_mut().zip(&self.state_index) {
            *slot = x[i];
        }
        // The variable count was fixed at bind time, the only error exmex reports here, so a
        // failure cannot happen; NaN keeps the non-finite check downstream honest if it ever did.
        self.flat.eval(slots).unwrap_or(f64::NAN)
    }
}

/// `x1` -> 0, `x10` -> 9; anything else is not a state variable.
fn parse_state_variable(name: &str) -> Option<usize> {
    let digits = name.strip_prefix('x')?;
    if digits.is_empty() || digits.starts_with('0') || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse::<usize>().ok()?.checked_sub(1)
}

/// The compiled vector field f: Rⁿ -> Rⁿ.
#[derive(Debug, Clone)]
pub struct Dynamics {
    texts: Vec<String>,
    components: Vec<BoundExpr>,
    max_slots: usize,
}

impl Dynamics {
    /// Parses one expression per state component; n is the number of expressions.
    pub fn compile(texts: &[String]) -> Result<Self, ExprError> {
        let n = texts.len();
        let mut components = Vec::with_capacity(n);
        for (component, text) in texts.iter().enumerate() {
            let flat = exmex::parse::<f64>(text).map_err(|e| ExprError::Parse {
                component,
                text: text.clone(),
                reason: e.to_string(),
            })?;
            components.push(BoundExpr::bind(component, text, flat, n)?);
        }
        let max_slots = components
            .iter()
            .map(|c| c.state_index.len())
            .max()
            .unwrap_or(0);
        Ok(Self {
            texts: texts.to_vec(),
            components,
            max_slots,
        })
    }

    pub fn dim(&self) -> usize {
        self.components.len()
    }

    pub fn texts(&self) -> &[String] {
        &self.texts
    }

    /// Scratch length `eval_into` needs.
    pub fn scratch_len(&self) -> usize {
        self.max_slots.max(1)
    }

    /// out = f(x). `scratch` must hold at least `scratch_len()` values.
    #[inline]
    pub fn eval_into(&self, x: &[f64], out: &mut [f64], scratch: &mut [f64]) {
        for (o, c) in out.iter_mut().zip(&self.components) {
            *o = c.eval(x, scratch);
        }
    }

    /// Allocating convenience for tests and the conditions check.
    pub fn eval(&self, x: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.dim()];
        let mut scratch = vec![0.0; self.scratch_len()];
        self.eval_into(x, &mut out, &mut scratch);
        out
    }

    /// The symbolic Jacobian ∂f_i/∂x_j.
    pub fn jacobian(&self) -> Result<Jacobian, ExprError> {
        let n = self.dim();
        let mut entries = Vec::with_capacity(n * n);
        for (i, comp) in self.components.iter().enumerate() {
            for j in 0..n {
                let slot = comp.state_index.iter().position(|&s| s == j);
                let entry = match slot {
                    None => JacobianEntry::Zero,
                    Some(slot) => {
                        let d =
                            comp.flat
                                .clone()
                                .partial(slot)
                                .map_err(|e| ExprError::Derivative {
                                    component: i,
                                    text: self.texts[i].clone(),
                                    reason: e.to_string(),
                                })?;
                        // exmex keeps the parent's variable list on a derivative; re-parsing its
                        // text lists only the variables it really uses.
                        let text = d.unparse().to_string();
                        let d = exmex::parse::<f64>(&text).map_err(|e| ExprError::Derivative {
                            component: i,
                            text: self.texts[i].clone(),
                            reason: e.to_string(),
                        })?;
                        let bound = BoundExpr::bind(i, &text, d, n)?;
                        if bound.state_index.is_empty() {
                            JacobianEntry::Constant(bound.flat.eval(&[]).unwrap_or(f64::NAN))
                        } else {
                            JacobianEntry::Varying(Box::new(bound))
                        }
                    }
                };
                entries.push(entry);
            }
        }
        let max_slots = self.max_slots.max(1);
        Ok(Jacobian {
            n,
            entries,
            max_slots,
        })
    }
}

#[derive(Debug, Clone)]
enum JacobianEntry {
    Zero,
    Constant(f64),
    Varying(Box<BoundExpr>),
}

/// ∂f/∂x as n×n expressions, row-major.
#[derive(Debug, Clone)]
pub struct Jacobian {
    n: usize,
    entries: Vec<JacobianEntry>,
    max_slots: usize,
}

impl Jacobian {
    /// True when no entry depends on x: the Jacobian is the same everywhere.
    pub fn is_constant(&self) -> bool {
        self.entries
            .iter()
            .all(|e| !matches!(e, JacobianEntry::Varying(_)))
    }

    /// Row-major n×n values at x.
    pub fn eval(&self, x: &[f64], out: &mut [f64]) {
        let mut slots = vec![0.0; self.max_slots];
        for (o, e) in out.iter_mut().zip(&self.entries).take(self.n * self.n) {
            *o = match e {
                JacobianEntry::Zero => 0.0,
                JacobianEntry::Constant(v) => *v,
                JacobianEntry::Varying(b) => b.eval(x, &mut slots),
            };
        }
    }

    pub fn dim(&self) -> usize {
        self.n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dynamics(texts: &[&str]) -> Result<Dynamics, ExprError> {
        Dynamics::compile(&texts.iter().map(|s| s.to_string()).collect::<Vec<_>>())
    }

    #[test]
    fn paper_dynamics_evaluate_in_state_order() {
        let f = dynamics(&["0.5*sin(x2)", "0.2*cos(x3)", "2*sin(2*x1)"]).unwrap();
        let x = [0.3, -1.2, 2.5];
        let v = f.eval(&x);
        assert_eq!(v[0], 0.5 * (-1.2f64).sin());
        assert_eq!(v[1], 0.2 * 2.5f64.cos());
        assert_eq!(v[2], 2.0 * (2.0 * 0.3f64).sin());
    }

    #[test]
    fn variables_map_by_name_not_by_sorted_position() {
        // exmex sorts x10 before x2; the binding must not care.
        let mut texts: Vec<String> = (0..10).map(|_| "0".to_string()).collect();
        texts[0] = "x2 - x10".into();
        let f = Dynamics::compile(&texts).unwrap();
        let x: Vec<f64> = (1..=10).map(|i| i as f64).collect();
        assert_eq!(f.eval(&x)[0], 2.0 - 10.0);
    }

    #[test]
    fn unknown_variables_are_named() {
        let e = dynamics(&["x1 + y", "x2"]).unwrap_err();
        assert!(
            matches!(e, ExprError::UnknownVariable { ref variable, component: 0, .. } if variable == "y")
        );
        let e = dynamics(&["x3", "x2"]).unwrap_err();
        assert!(
            e.to_string().contains("x3") && e.to_string().contains("x1..x2"),
            "{e}"
        );
        assert!(dynamics(&["x01"]).is_err());
    }

    #[test]
    fn parse_errors_name_the_component() {
        let e = dynamics(&["x1", "sin(x1"]).unwrap_err();
        assert!(matches!(e, ExprError::Parse { component: 1, .. }), "{e}");
        assert!(e.to_string().contains("dynamics.f[1]"));
    }

    #[test]
    fn jacobian_of_paper_dynamics() {
        let f = dynamics(&["0.5*sin(x2)", "0.2*cos(x3)", "2*sin(2*x1)"]).unwrap();
        let j = f.jacobian().unwrap();
        assert!(!j.is_constant());
        let x = [0.3, -1.2, 2.5];
        let mut out = [0.0; 9];
        j.eval(&x, &mut out);
        let expected = [
            0.0,
            0.5 * (-1.2f64).cos(),
            0.0,
            0.0,
            0.0,
            -0.2 * 2.5f64.sin(),
            4.0 * (0.6f64).cos(),
            0.0,
            0.0,
        ];
        for (a, b) in out.iter().zip(expected) {
            assert!((a - b).abs() < 1e-14, "{out:?}");
        }
        let lin = dynamics(&["2*x2 - x1", "3*x1"])
            .unwrap()
            .jacobian()
            .unwrap();
        assert!(lin.is_constant());
    }
}
