//! Closed intervals of doubles with outward rounding: the arithmetic the rigorous upper bound of ρ
//! (docs/model.md §5) evaluates the symbolic Jacobian with, over a box of states.
//!
//! Every result encloses the exact result of the operation on every point of its operands.
//! `+ − × ÷ √` are correctly rounded in IEEE 754, so one step of [`f64::next_down`] /
//! [`f64::next_up`] on each end encloses the exact value. The transcendental functions come from
//! the platform's libm, which IEEE 754 does not bind: each end is widened by [`LIBM_ULPS`] ulps,
//! more than glibc documents as its largest error for these functions in double precision (1–2
//! ulp). That is the one assumption of the bound. Where an operand leaves a function's domain
//! (ln of an interval reaching 0, a division by an interval containing 0, …), the result is the
//! whole line, and ρ's upper bound becomes infinite rather than wrong.
//!
//! A small type of its own rather than a crate: the maintained interval crate (`inari`) needs a
//! Haswell target-cpu setting and GMP/MPFR (a C toolchain) for exactly the transcendental functions
//! needed here; these few functions over finite boxes are short to enclose.

use std::f64::consts::{FRAC_PI_2, PI};

/// sign(v): −1, 1, or v itself at ±0 (and NaN), so that d|x|/dx is 0 at the kink.
#[inline]
pub(crate) fn sign(v: f64) -> f64 {
    if v > 0.0 {
        1.0
    } else if v < 0.0 {
        -1.0
    } else {
        v
    }
}

/// Ulps each end of a libm result is widened by.
pub const LIBM_ULPS: u32 = 4;

/// [lo, hi], lo ≤ hi; possibly unbounded, never NaN.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Interval {
    /// Lower end.
    pub lo: f64,
    /// Upper end.
    pub hi: f64,
}

fn down(v: f64) -> f64 {
    v.next_down()
}

fn up(v: f64) -> f64 {
    v.next_up()
}

/// The sum's two-sum rounding error: s + err = a + b exactly when s is finite.
fn sum_error(a: f64, b: f64, s: f64) -> f64 {
    let bb = s - a;
    (a - (s - bb)) + (b - bb)
}

/// a + b rounded down: the rounded sum itself when it is exact (so that sums of zeros stay 0
/// and do not become subnormal, which costs a hundred times more in every later operation).
pub(crate) fn add_down(a: f64, b: f64) -> f64 {
    let s = a + b;
    if !s.is_finite() {
        return down(s);
    }
    if sum_error(a, b, s) < 0.0 { down(s) } else { s }
}

/// a + b rounded up.
pub(crate) fn add_up(a: f64, b: f64) -> f64 {
    let s = a + b;
    if !s.is_finite() {
        return up(s);
    }
    if sum_error(a, b, s) > 0.0 { up(s) } else { s }
}

/// a · b rounded down; exact 0 for a zero factor.
pub(crate) fn mul_down(a: f64, b: f64) -> f64 {
    if a == 0.0 || b == 0.0 {
        0.0
    } else {
        down(a * b)
    }
}

/// a · b rounded up; exact 0 for a zero factor.
pub(crate) fn mul_up(a: f64, b: f64) -> f64 {
    if a == 0.0 || b == 0.0 { 0.0 } else { up(a * b) }
}

fn down_n(mut v: f64, n: u32) -> f64 {
    for _ in 0..n {
        v = v.next_down();
    }
    v
}

fn up_n(mut v: f64, n: u32) -> f64 {
    for _ in 0..n {
        v = v.next_up();
    }
    v
}

impl Interval {
    /// The whole line: what an operation outside its domain gives.
    pub const ENTIRE: Self = Self {
        lo: f64::NEG_INFINITY,
        hi: f64::INFINITY,
    };

    /// [lo, hi]; the whole line if either end is NaN or lo > hi.
    pub fn new(lo: f64, hi: f64) -> Self {
        if lo.is_nan() || hi.is_nan() || lo > hi {
            Self::ENTIRE
        } else {
            Self { lo, hi }
        }
    }

    /// The point interval [v, v].
    pub fn point(v: f64) -> Self {
        Self::new(v, v)
    }

    /// hi − lo, rounded up.
    pub fn width(self) -> f64 {
        up(self.hi - self.lo)
    }

    /// max |x| over the interval.
    pub fn mag(self) -> f64 {
        self.lo.abs().max(self.hi.abs())
    }

    /// min |x| over the interval.
    pub fn mig(self) -> f64 {
        if self.lo > 0.0 {
            self.lo
        } else if self.hi < 0.0 {
            -self.hi
        } else {
            0.0
        }
    }

    /// Whether 0 is in the interval.
    pub fn contains_zero(self) -> bool {
        self.lo <= 0.0 && self.hi >= 0.0
    }

    /// Midpoint c and radius r with [lo, hi] ⊆ [c − r, c + r], r rounded up.
    pub fn mid_rad(self) -> (f64, f64) {
        if !self.lo.is_finite() || !self.hi.is_finite() {
            return (0.0, f64::INFINITY);
        }
        let c = 0.5 * self.lo + 0.5 * self.hi;
        (c, up((self.hi - c).max(c - self.lo)))
    }

    /// The two halves at the midpoint.
    pub fn bisect(self) -> (Self, Self) {
        let (c, _) = self.mid_rad();
        (Self::new(self.lo, c), Self::new(c, self.hi))
    }

    /// x², tighter than x·x when x contains 0.
    pub fn sqr(self) -> Self {
        self.powi(2)
    }

    /// x^k for an integer k, by repeated multiplication with directed rounding.
    pub fn powi(self, k: i32) -> Self {
        if k == 0 {
            return Self::point(1.0);
        }
        if k < 0 {
            return Self::point(1.0) / self.powi(-k);
        }
        let k = k.unsigned_abs();
        let (mig, mag) = (self.mig(), self.mag());
        if k.is_multiple_of(2) {
            Self::new(pow_down(mig, k), pow_up(mag, k))
        } else {
            // Odd powers are increasing: the ends' powers, with the sign of each end.
            let end = |v: f64, lower: bool| {
                let m = v.abs();
                match (v < 0.0, lower) {
                    (false, true) => pow_down(m, k),
                    (false, false) => pow_up(m, k),
                    (true, true) => -pow_up(m, k),
                    (true, false) => -pow_down(m, k),
                }
            };
            Self::new(end(self.lo, true), end(self.hi, false))
        }
    }

    /// A libm function increasing on the interval, widened by [`LIBM_ULPS`].
    fn increasing(self, f: fn(f64) -> f64) -> Self {
        Self::new(down_n(f(self.lo), LIBM_ULPS), up_n(f(self.hi), LIBM_ULPS))
    }

    /// √x; the whole line if x reaches below 0.
    pub fn sqrt(self) -> Self {
        if self.lo < 0.0 {
            return Self::ENTIRE;
        }
        Self::new(down(self.lo.sqrt()).max(0.0), up(self.hi.sqrt()))
    }

    /// eˣ.
    pub fn exp(self) -> Self {
        let r = self.increasing(f64::exp);
        Self::new(r.lo.max(0.0), r.hi)
    }

    /// ln x; the whole line if x reaches 0.
    pub fn ln(self) -> Self {
        if self.lo <= 0.0 {
            return Self::ENTIRE;
        }
        self.increasing(f64::ln)
    }

    /// log₁₀ x; the whole line if x reaches 0.
    pub fn log10(self) -> Self {
        if self.lo <= 0.0 {
            return Self::ENTIRE;
        }
        self.increasing(f64::log10)
    }

    /// sin x.
    pub fn sin(self) -> Self {
        periodic(self, f64::sin, FRAC_PI_2)
    }

    /// cos x.
    pub fn cos(self) -> Self {
        periodic(self, f64::cos, 0.0)
    }

    /// tan x; the whole line if the interval may contain a pole.
    pub fn tan(self) -> Self {
        if !self.lo.is_finite() || !self.hi.is_finite() || self.hi - self.lo >= PI {
            return Self::ENTIRE;
        }
        // A pole π/2 + kπ within reach of the ends, with slack for the rounding of the division.
        let k_lo = ((self.lo - FRAC_PI_2) / PI - SLACK).ceil();
        let k_hi = ((self.hi - FRAC_PI_2) / PI + SLACK).floor();
        if k_lo <= k_hi || self.lo.abs().max(self.hi.abs()) > PERIODIC_LIMIT {
            return Self::ENTIRE;
        }
        self.increasing(f64::tan)
    }

    /// asin x on [−1, 1]; the whole line outside.
    pub fn asin(self) -> Self {
        if self.lo < -1.0 || self.hi > 1.0 {
            return Self::ENTIRE;
        }
        self.increasing(f64::asin)
    }

    /// acos x on [−1, 1] (decreasing); the whole line outside.
    pub fn acos(self) -> Self {
        if self.lo < -1.0 || self.hi > 1.0 {
            return Self::ENTIRE;
        }
        Self::new(
            down_n(self.hi.acos(), LIBM_ULPS).max(0.0),
            up_n(self.lo.acos(), LIBM_ULPS),
        )
    }

    /// atan x.
    pub fn atan(self) -> Self {
        self.increasing(f64::atan)
    }

    /// sinh x.
    pub fn sinh(self) -> Self {
        self.increasing(f64::sinh)
    }

    /// cosh x (least at 0).
    pub fn cosh(self) -> Self {
        let lo = if self.contains_zero() {
            1.0
        } else {
            down_n(self.mig().cosh(), LIBM_ULPS).max(1.0)
        };
        Self::new(lo, up_n(self.mag().cosh(), LIBM_ULPS))
    }

    /// tanh x.
    pub fn tanh(self) -> Self {
        let r = self.increasing(f64::tanh);
        Self::new(r.lo.max(-1.0), r.hi.min(1.0))
    }

    /// |x|.
    pub fn abs(self) -> Self {
        Self::new(self.mig(), self.mag())
    }

    /// sign x (−1, 0 or 1; non-decreasing).
    pub fn sign(self) -> Self {
        Self::new(sign(self.lo), sign(self.hi))
    }

    /// min(x, y).
    pub fn min(self, y: Self) -> Self {
        Self::new(self.lo.min(y.lo), self.hi.min(y.hi))
    }

    /// max(x, y).
    pub fn max(self, y: Self) -> Self {
        Self::new(self.lo.max(y.lo), self.hi.max(y.hi))
    }

    /// atan2(self, x) = the angle of (x, self): atan(self/x) when x > 0, else [−π, π].
    pub fn atan2(self, x: Self) -> Self {
        if x.lo > 0.0 {
            return (self / x).atan();
        }
        Self::new(down(-PI), up(PI))
    }

    /// x^y: exp(y·ln x) for x > 0, x^k for a point integer y, increasing in x for a point
    /// y > 0 and x ≥ 0; otherwise the whole line.
    pub fn powf(self, y: Self) -> Self {
        if y.lo == y.hi && y.lo.fract() == 0.0 && y.lo.abs() <= f64::from(i32::MAX) {
            return self.powi(y.lo as i32);
        }
        if self.lo > 0.0 {
            return (y * self.ln()).exp();
        }
        if y.lo == y.hi && y.lo > 0.0 && self.lo >= 0.0 {
            let p = y.lo;
            return Self::new(
                down_n(self.lo.powf(p), LIBM_ULPS).max(0.0),
                up_n(self.hi.powf(p), LIBM_ULPS),
            );
        }
        Self::ENTIRE
    }
}

impl std::ops::Neg for Interval {
    type Output = Self;

    /// −x.
    fn neg(self) -> Self {
        Self::new(-self.hi, -self.lo)
    }
}

impl std::ops::Add for Interval {
    type Output = Self;

    /// x + y.
    fn add(self, y: Self) -> Self {
        Self::new(add_down(self.lo, y.lo), add_up(self.hi, y.hi))
    }
}

impl std::ops::Sub for Interval {
    type Output = Self;

    /// x − y.
    fn sub(self, y: Self) -> Self {
        self + (-y)
    }
}

impl std::ops::Mul for Interval {
    type Output = Self;

    /// x · y.
    fn mul(self, y: Self) -> Self {
        if self == Self::point(0.0) || y == Self::point(0.0) {
            return Self::point(0.0);
        }
        let ends = [
            (self.lo, y.lo),
            (self.lo, y.hi),
            (self.hi, y.lo),
            (self.hi, y.hi),
        ];
        if ends.iter().any(|(a, b)| (a * b).is_nan()) {
            // 0·∞: an unbounded operand meets one containing 0.
            return Self::ENTIRE;
        }
        let lo = ends
            .iter()
            .map(|&(a, b)| mul_down(a, b))
            .fold(f64::INFINITY, f64::min);
        let hi = ends
            .iter()
            .map(|&(a, b)| mul_up(a, b))
            .fold(f64::NEG_INFINITY, f64::max);
        Self::new(lo, hi)
    }
}

impl std::ops::Div for Interval {
    type Output = Self;

    /// x / y; the whole line when y contains 0.
    fn div(self, y: Self) -> Self {
        if y.contains_zero() {
            return Self::ENTIRE;
        }
        let q = [
            self.lo / y.lo,
            self.lo / y.hi,
            self.hi / y.lo,
            self.hi / y.hi,
        ];
        if q.iter().any(|v| v.is_nan()) {
            return Self::ENTIRE;
        }
        let lo = q.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = q.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Self::new(down(lo), up(hi))
    }
}

/// Relative slack, in periods, of the test whether an extremum or a pole lies in an interval.
const SLACK: f64 = 1e-9;

/// Beyond this |x| the periodic functions give their whole range: the reduction of x by π in
/// double precision is no longer good to [`SLACK`] of a period.
const PERIODIC_LIMIT: f64 = 1e6;

/// `f` of period 2π with its maximum 1 at `peak` + 2kπ and its minimum −1 half a period on.
fn periodic(x: Interval, f: fn(f64) -> f64, peak: f64) -> Interval {
    let full = Interval::new(-1.0, 1.0);
    if !x.lo.is_finite() || !x.hi.is_finite() || x.hi - x.lo >= 2.0 * PI || x.mag() > PERIODIC_LIMIT
    {
        return full;
    }
    // Whether c + 2kπ may lie in [lo, hi] for some integer k.
    let reaches = |c: f64| {
        let k_lo = ((x.lo - c) / (2.0 * PI) - SLACK).ceil();
        let k_hi = ((x.hi - c) / (2.0 * PI) + SLACK).floor();
        k_lo <= k_hi
    };
    let (a, b) = (f(x.lo), f(x.hi));
    let lo = if reaches(peak + PI) {
        -1.0
    } else {
        down_n(a.min(b), LIBM_ULPS).max(-1.0)
    };
    let hi = if reaches(peak) {
        1.0
    } else {
        up_n(a.max(b), LIBM_ULPS).min(1.0)
    };
    Interval::new(lo, hi)
}

/// mᵏ rounded up, m ≥ 0.
fn pow_up(m: f64, k: u32) -> f64 {
    pow_rounded(m, k, mul_up)
}

/// mᵏ rounded down, m ≥ 0.
fn pow_down(m: f64, k: u32) -> f64 {
    pow_rounded(m, k, |a, b| mul_down(a, b).max(0.0))
}

/// mᵏ (k ≥ 1, m ≥ 0) by squaring, every product rounded the same way: for non-negative
/// factors a product is monotone in each, so the rounded partial powers stay on their side of
/// the exact ones. O(log k) products, where the exponent is a user's (`x^1e6` must not take
/// seconds per box).
fn pow_rounded(m: f64, k: u32, mul: impl Fn(f64, f64) -> f64) -> f64 {
    let (mut base, mut k) = (m, k);
    let mut acc: Option<f64> = None;
    loop {
        if k & 1 == 1 {
            acc = Some(acc.map_or(base, |a| mul(a, base)));
        }
        k >>= 1;
        if k == 0 {
            return acc.unwrap_or(1.0);
        }
        base = mul(base, base);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn contains(i: Interval, v: f64) -> bool {
        i.lo <= v && v <= i.hi
    }

    type Unary = (&'static str, fn(Interval) -> Interval, fn(f64) -> f64);

    /// Every function's enclosure contains the function at sampled points of random intervals.
    #[test]
    fn enclosures_contain_the_function_values() {
        let unary: [Unary; 16] = [
            ("sin", Interval::sin, f64::sin),
            ("cos", Interval::cos, f64::cos),
            ("tan", Interval::tan, f64::tan),
            ("exp", Interval::exp, f64::exp),
            ("ln", Interval::ln, f64::ln),
            ("log10", Interval::log10, f64::log10),
            ("sqrt", Interval::sqrt, f64::sqrt),
            ("asin", Interval::asin, f64::asin),
            ("acos", Interval::acos, f64::acos),
            ("atan", Interval::atan, f64::atan),
            ("sinh", Interval::sinh, f64::sinh),
            ("cosh", Interval::cosh, f64::cosh),
            ("tanh", Interval::tanh, f64::tanh),
            ("abs", Interval::abs, f64::abs),
            ("sqr", Interval::sqr, |v| v * v),
            ("cube", |i| i.powi(3), |v| v * v * v),
        ];
        let mut rng = SplitMix64::new(11);
        for (name, fi, f) in unary {
            for _ in 0..2000 {
                let (a, b) = (rng.uniform(-8.0, 8.0), rng.uniform(-8.0, 8.0));
                let x = Interval::new(a.min(b), a.max(b));
                let y = fi(x);
                for k in 0..=16 {
                    let v = x.lo + (x.hi - x.lo) * f64::from(k) / 16.0;
                    let fv = f(v);
                    assert!(
                        fv.is_nan() || contains(y, fv),
                        "{name}({v}) = {fv} not in {y:?} (x = {x:?})"
                    );
                }
            }
        }
    }

    #[test]
    fn integer_powers_enclose_the_exact_power() {
        // 3ᵏ and 1.5ᵏ = 3ᵏ/2ᵏ are exact in f64 for k ≤ 33: the enclosure must hold them.
        for k in 1..=33u32 {
            let exact = 3f64.powi(k as i32);
            assert_eq!(exact, (0..k).fold(1u64, |p, _| p * 3) as f64);
            for (m, want) in [(3.0, exact), (1.5, exact / 2f64.powi(k as i32))] {
                let p = Interval::point(m).powi(k as i32);
                assert!(p.lo <= want && want <= p.hi, "{m}^{k}: {p:?}");
                assert!(p.hi - p.lo <= want * 1e-13, "{m}^{k} too wide: {p:?}");
                let n = Interval::point(-m).powi(k as i32);
                let signed = if k % 2 == 1 { -want } else { want };
                assert!(n.lo <= signed && signed <= n.hi, "(-{m})^{k}: {n:?}");
            }
        }
        // A user's large exponent: by squaring, not a million products.
        let big = Interval::new(0.5, 1.0001).powi(1_000_000);
        assert_eq!(big.lo, 0.5f64.powi(1_000_000));
        let want = (1e6 * 1.0001f64.ln()).exp();
        assert!(
            big.hi >= want * (1.0 - 1e-9) && big.hi <= want * 1.001,
            "{big:?}"
        );
    }

    #[test]
    fn extrema_inside_the_interval_are_included() {
        let s = Interval::new(1.0, 2.0).sin();
        assert_eq!(s.hi, 1.0);
        assert!(s.lo <= 1.0f64.sin() && s.lo > 0.84);
        let c = Interval::new(-0.5, 4.0).cos();
        assert_eq!((c.lo, c.hi), (-1.0, 1.0));
        assert_eq!(Interval::new(-20.0, 20.0).cos(), Interval::new(-1.0, 1.0));
        assert_eq!(Interval::new(1.0, 2.0).tan(), Interval::ENTIRE);
        assert_eq!(Interval::new(-1.0, 2.0).sqr().lo, 0.0);
        assert_eq!(Interval::new(0.0, 1.0).ln(), Interval::ENTIRE);
        assert_eq!(
            Interval::point(1.0) / Interval::new(-1.0, 1.0),
            Interval::ENTIRE
        );
    }

    #[test]
    fn arithmetic_rounds_outward() {
        let third = Interval::point(1.0) / Interval::point(3.0);
        assert!(third.lo < third.hi && contains(third, 1.0 / 3.0));
        // 0.1 + 0.2 (the doubles) is 0.3000000000000000166…, between the doubles 0.3 and
        // 0.30000000000000004; 1 + 2⁻⁶⁰ is above 1 and below its successor.
        let s = Interval::point(0.1) + Interval::point(0.2);
        assert_eq!((s.lo, s.hi), (0.3, 0.30000000000000004));
        let s = Interval::point(1.0) + Interval::point(2f64.powi(-60));
        assert_eq!((s.lo, s.hi), (1.0, 1.0f64.next_up()));
        // Exact sums stay points: no spurious subnormal ends around 0.
        assert_eq!(
            Interval::point(0.0) + Interval::point(0.0),
            Interval::point(0.0)
        );
        assert_eq!(
            Interval::point(0.5) + Interval::point(0.25),
            Interval::point(0.75)
        );
        let p = Interval::new(-2.0, 3.0) * Interval::new(-5.0, 1.0);
        assert!(p.lo <= -15.0 && p.hi >= 10.0 && p.lo > -15.1 && p.hi < 10.1);
        assert_eq!(
            Interval::ENTIRE * Interval::point(0.0),
            Interval::point(0.0)
        );
        assert_eq!(Interval::ENTIRE * Interval::new(0.0, 1.0), Interval::ENTIRE);
    }
}
