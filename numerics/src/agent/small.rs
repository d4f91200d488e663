//! The derivative of an agent whose n, m and l are all at most [`CAP`] (the paper's example
//! and most models): the same formulas as the general derivative in `agent`, on fixed-size
//! arrays, so the compiler unrolls every loop and keeps the vectors in registers instead of
//! looping over run-time lengths with bounds checks.
//!
//! Every value is the same double as the general code's, operation for operation:
//! - A product A·v sums lane r as `((0 + a_r0·v_0) + a_r1·v_1) + …` over the columns in order,
//!   then over the padding columns, where a = 0 and v = 0: a term +0, which changes no sum
//!   that starts at +0 (in round-to-nearest such a sum is never −0, and x + 0 = x otherwise,
//!   NaN and ∞ included). So every real component is the row-by-row sum.
//! - The padding lanes of a vector are zero where the vector is a factor of a product (loads
//!   and differences are masked to the vector's length); elsewhere they hold values that the
//!   next store overwrites (dz/dt is stored vector by vector, in order, with CAP spare values
//!   after it).
//! - Sums of several terms keep the general code's order; the test in `agent` compares the two
//!   derivatives bit for bit on random models, states and neighbours.

use crate::expr::Dynamics;

/// Largest n, m and l of the fixed-size derivative.
pub(super) const CAP: usize = 4;

/// A vector of at most CAP values, padded.
pub(super) type Lanes = [f64; CAP];

/// A CAP×CAP matrix as its columns (lane r of column c is entry (r, c)), zero-padded.
type Columns = [Lanes; CAP];

/// A mask of the first `len` lanes, for loads and stores.
type Mask = [u64; CAP];

fn mask(len: usize) -> Mask {
    std::array::from_fn(|i| if i < len { u64::MAX } else { 0 })
}

/// The columns of a `rows`×`cols` matrix given row-major, or of its transpose.
fn columns(row_major: &[f64], rows: usize, cols: usize, transpose: bool) -> Columns {
    let mut out = [[0.0; CAP]; CAP];
    for r in 0..rows {
        for c in 0..cols {
            let a = row_major[r * cols + c];
            if transpose {
                out[r][c] = a;
            } else {
                out[c][r] = a;
            }
        }
    }
    out
}

/// A·v, every lane summed over the columns in order.
#[inline(always)]
fn mul(a: &Columns, v: &Lanes) -> Lanes {
    let mut acc = [0.0; CAP];
    for (column, &vc) in a.iter().zip(v) {
        for (s, &x) in acc.iter_mut().zip(column) {
            *s += x * vc;
        }
    }
    acc
}

/// The CAP values from `values[0]` with the lanes outside `mask` set to +0.
#[inline(always)]
fn load(values: &[f64], mask: &Mask) -> Lanes {
    let v = &values[..CAP];
    std::array::from_fn(|i| f64::from_bits(v[i].to_bits() & mask[i]))
}

/// Writes all CAP lanes of `v` to `out[0..]`: the padding lanes land where the next vector or
/// the spare values after dz/dt go, so vectors are stored in order.
#[inline(always)]
fn store(out: &mut [f64], v: &Lanes) {
    out[..CAP].copy_from_slice(v);
}

#[inline(always)]
fn lanes(f: impl Fn(usize) -> f64) -> Lanes {
    std::array::from_fn(f)
}

/// C, K and Q of a small agent, arranged for the fixed-size derivative.
#[derive(Debug, Clone)]
pub(super) struct SmallModel {
    n: usize,
    l: usize,
    /// C and Cᵀ (the observer's injection Cᵀ(y − ŷ)).
    c: Columns,
    c_t: Columns,
    /// K and Kᵀ (the disturbance observer's correction Kᵀ(ω − ω̂)).
    k: Columns,
    k_t: Columns,
    q: Columns,
    n_mask: Mask,
    m_mask: Mask,
    l_mask: Mask,
}

/// The vectors a small derivative computes besides dz/dt: the telemetry's y, ŷ, u, ω, ω̂ and
/// f's values.
#[derive(Debug, Clone, Default)]
pub(super) struct SmallVectors {
    pub(super) fx: Lanes,
    pub(super) fxhat: Lanes,
    pub(super) y: Lanes,
    pub(super) yhat: Lanes,
    pub(super) u: Lanes,
    pub(super) w: Lanes,
    pub(super) what: Lanes,
}

/// What one stage's derivative reads.
pub(super) struct StageInputs<'a> {
    /// [x, x̂, d, d̂], followed by at least CAP more values.
    pub(super) state: &'a [f64],
    /// The neighbours' x̂, n values at each multiple of the stride (the second), followed by
    /// at least CAP more values.
    pub(super) neighbours: (&'a [f64], usize),
    /// a_ij(t) and s_ij per neighbour.
    pub(super) weights: &'a [f64],
    pub(super) signs: &'a [f64],
    /// σ_i = 1.
    pub(super) active: bool,
    pub(super) alpha: f64,
    /// The gains c(t) and g(t) of the stage.
    pub(super) c: f64,
    pub(super) g: f64,
}

impl SmallModel {
    /// The model of C (m×n), K (n×l), Q (l×l), row-major; `None` when a dimension exceeds CAP.
    pub(super) fn new(
        (c, k, q): (&[f64], &[f64], &[f64]),
        n: usize,
        m: usize,
        l: usize,
    ) -> Option<Self> {
        if n > CAP || m > CAP || l > CAP {
            return None;
        }
        Some(Self {
            n,
            l,
            c: columns(c, m, n, false),
            c_t: columns(c, m, n, true),
            k: columns(k, n, l, false),
            k_t: columns(k, n, l, true),
            q: columns(q, l, l, false),
            n_mask: mask(n),
            m_mask: mask(m),
            l_mask: mask(l),
        })
    }

    /// dz/dt into the first 2n + 2l values of `out` (at least 2n + 2l + CAP: the CAP after
    /// them are overwritten), with f evaluated using `expr` as its stack.
    pub(super) fn derivative(
        &self,
        (f, expr): (&Dynamics, &mut [f64]),
        inp: &StageInputs<'_>,
        v: &mut SmallVectors,
        out: &mut [f64],
    ) {
        let (n, l) = (self.n, self.l);
        let s = inp.state;
        let x = load(s, &self.n_mask);
        let xhat = load(&s[n..], &self.n_mask);
        let d = load(&s[2 * n..], &self.l_mask);
        let dhat = load(&s[2 * n + l..], &self.l_mask);
        f.eval_into(&s[..n], &mut v.fx[..n], expr);
        f.eval_into(&s[n..2 * n], &mut v.fxhat[..n], expr);
        if inp.active {
            v.w = mul(&self.k, &d);
            v.what = mul(&self.k, &dhat);
        } else {
            v.w = [0.0; CAP];
            v.what = [0.0; CAP];
        }
        v.y = mul(&self.c, &x);
        v.yhat = mul(&self.c, &xhat);
        let mut consensus = [0.0; CAP];
        for (j, (&w, &sign)) in inp.weights.iter().zip(inp.signs).enumerate() {
            let nb = load(&inp.neighbours.0[j * inp.neighbours.1..], &self.n_mask);
            for p in 0..CAP {
                consensus[p] += w * (xhat[p] - sign * nb[p]);
            }
        }
        let gain = -inp.alpha * inp.c;
        v.u = lanes(|p| gain * consensus[p] - v.what[p]);
        let dy = lanes(|r| f64::from_bits((v.y[r] - v.yhat[r]).to_bits() & self.m_mask[r]));
        let injection = mul(&self.c_t, &dy);
        let dx = lanes(|p| v.fx[p] + v.u[p] + v.w[p]);
        let dxhat = lanes(|p| v.u[p] + v.fxhat[p] + v.what[p] + inp.c * injection[p]);
        store(out, &dx);
        store(&mut out[n..], &dxhat);
        let (dd, ddhat) = if inp.active {
            let dw = lanes(|p| f64::from_bits((v.w[p] - v.what[p]).to_bits() & self.n_mask[p]));
            let qdhat = mul(&self.q, &dhat);
            let correction = mul(&self.k_t, &dw);
            (
                mul(&self.q, &d),
                lanes(|a| qdhat[a] + inp.g * correction[a]),
            )
        } else {
            ([0.0; CAP], [0.0; CAP])
        };
        store(&mut out[2 * n..], &dd);
        store(&mut out[2 * n + l..], &ddhat);
    }
}

#[cfg(test)]
mod tests {
    use super::CAP;
    use crate::agent::{AgentConfig, AgentStepper, NeighbourLink};
    use crate::rng::SplitMix64;
    use crate::scenario::{AgentSetup, Scheme};

    /// Mostly ordinary values, with zeros, signed zeros, huge and tiny magnitudes and, where
    /// `special`, ∞ and NaN: where a changed order, a skipped term or a padding lane would show.
    fn value(rng: &mut SplitMix64, special: bool) -> f64 {
        let mag = rng.uniform(0.0, 1.0);
        let sign = if rng.next_u64().is_multiple_of(2) {
            1.0
        } else {
            -1.0
        };
        match rng.next_u64() % 20 {
            0..=2 => 0.0,
            3 => -0.0,
            4 => sign * 1e300 * mag,
            5 => sign * 1e-300 * mag,
            6 if special => sign * f64::INFINITY,
            7 if special => f64::NAN,
            _ => sign * 10.0 * mag,
        }
    }

    fn values(rng: &mut SplitMix64, len: usize, special: bool) -> Vec<f64> {
        (0..len).map(|_| value(rng, special)).collect()
    }

    const F: [&str; 6] = [
        "0.5*sin(x1)",
        "2*sin(2*x1)",
        "0.2*cos(x1) - x1^2",
        "tanh(x1)*0.3 + exp(-x1)",
        "x1",
        "1.5",
    ];

    /// A random agent with n, m, l ≤ CAP and its copy without the small derivative.
    fn agents(rng: &mut SplitMix64) -> (AgentStepper, AgentStepper) {
        let dim = |rng: &mut SplitMix64| 1 + (rng.next_u64() % CAP as u64) as usize;
        let (n, m, l) = (dim(rng), dim(rng), dim(rng));
        let deg = (rng.next_u64() % 5) as usize;
        let f = (0..n)
            .map(|i| {
                let text = F[(rng.next_u64() % F.len() as u64) as usize];
                text.replace("x1", &format!("x{}", 1 + (i + 1) % n))
            })
            .collect();
        let cfg = AgentConfig {
            id: 0,
            group_sign: 1,
            n,
            m,
            l,
            f,
            c: values(rng, m * n, false),
            q: values(rng, l * l, false),
            k: values(rng, n * l, false),
            alpha: rng.uniform(0.5, 5.0),
            neighbours: (0..deg)
                .map(|j| NeighbourLink {
                    agent: j + 1,
                    weight: rng.uniform(0.0, 2.0),
                    sign: if rng.next_u64().is_multiple_of(2) {
                        1.0
                    } else {
                        -1.0
                    },
                })
                .collect(),
            scheme: Scheme::Rk4,
            setup: AgentSetup {
                x0: vec![0.0; n],
                xhat0: vec![0.0; n],
                d0: vec![0.0; l],
                dhat0: vec![0.0; l],
                onset: Some(0.0),
            },
            links: None,
        };
        let small = AgentStepper::new(&cfg).expect("a valid configuration");
        assert!(
            small.small.is_some(),
            "n, m, l ≤ CAP take the small derivative"
        );
        let mut general = small.clone();
        general.small = None;
        (small, general)
    }

    fn same(a: &[f64], b: &[f64]) -> bool {
        a.len() == b.len()
            && a.iter()
                .zip(b)
                .all(|(x, y)| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()))
    }

    /// The small derivative equals the general one bit for bit (NaN as NaN) over 50 000 random
    /// agents, states, neighbour estimates, gains and disturbance switches, one in four with
    /// ∞ or NaN in its state; so does the stage's telemetry.
    #[test]
    fn small_derivative_equals_the_general_one_bit_for_bit() {
        let mut rng = SplitMix64::new(16);
        let mut compared = 0;
        for case in 0..50_000u32 {
            let (mut small, mut general) = agents(&mut rng);
            let special = case.is_multiple_of(4);
            let (len, n) = (small.z.len(), small.n);
            let state = values(&mut rng, len, special);
            let neighbours = values(&mut rng, small.signs.len() * small.n, special);
            let weights: Vec<f64> = (0..small.signs.len())
                .map(|_| {
                    if rng.next_u64().is_multiple_of(4) {
                        0.0
                    } else {
                        rng.uniform(0.0, 2.0)
                    }
                })
                .collect();
            let active = !rng.next_u64().is_multiple_of(4);
            let (c, g) = (value(&mut rng, false), value(&mut rng, false));
            let mut outs = Vec::new();
            for a in [&mut small, &mut general] {
                a.stage_state[..len].copy_from_slice(&state);
                let (buf, stride) = a.neighbour_xhat_mut();
                buf.fill(f64::NAN);
                for (slot, v) in neighbours.chunks(n).enumerate() {
                    buf[slot * stride..slot * stride + n].copy_from_slice(v);
                }
                a.weights_now.copy_from_slice(&weights);
                a.active = active;
                let mut out = vec![-7.0; len + CAP];
                a.derivative(c, g, &mut out);
                a.fill_telemetry();
                outs.push(out);
            }
            let (a, b) = (&outs[0][..len], &outs[1][..len]);
            assert!(same(a, b), "case {case}: {a:?} vs {b:?}");
            assert!(same(small.telemetry(), general.telemetry()), "case {case}");
            compared += 1;
        }
        assert_eq!(compared, 50_000);
    }
}
