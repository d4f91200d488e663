//! Plant nonlinearity f(x): one scalar expression per state component, parsed once, folded and
//! compiled to a flat stack program that evaluates without allocation on the hot path, plus the
//! symbolic Jacobian for the Lipschitz estimate of the conditions check.
//!
//! The language: numbers (`2`, `0.5`, `1e-3`), the state variables `x1..xn`, the constants `PI`
//! (`pi`, `π`) and `E`; `+ - * /`, powers `^` (or `**`, right-associative, binding tighter than a
//! unary minus: `-x1^2 = -(x1^2)`), parentheses; the functions `sin cos tan asin acos atan sinh
//! cosh tanh exp ln log log10 sqrt abs sign` of one argument (`log` is the natural logarithm) and
//! `min max atan2 pow` of two.
//!
//! Its own parser rather than a general expression crate because the evaluation is the inner
//! loop of every agent: a general evaluator cost ~37 ns per component here, the compiled program
//! a few ns plus the cost of the functions it calls.

use crate::interval::Interval;
use std::fmt;
use thiserror::Error;

/// Expressions longer than this many characters are refused before they are tokenised.
pub const MAX_EXPRESSION_CHARS: usize = 8192;

/// Expressions of more tokens than this are refused. Parsing, folding and differentiation recurse
/// over the expression tree, and the derivative of a nested expression grows quadratically with
/// its length: a much longer f overflows the stack or takes minutes to check.
pub const MAX_EXPRESSION_TOKENS: usize = 256;

/// Why an expression of f was refused.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ExprError {
    /// Beyond [`MAX_EXPRESSION_CHARS`] or [`MAX_EXPRESSION_TOKENS`].
    #[error("dynamics.f[{component}] is too long: {what}")]
    TooLong {
        /// 0-based component of f.
        component: usize,
        /// How long it is, and the limit.
        what: String,
    },
    /// Not an expression of the language.
    #[error("dynamics.f[{component}] = \"{text}\" does not parse: {reason}")]
    Parse {
        /// 0-based component of f.
        component: usize,
        /// The expression.
        text: String,
        /// What is wrong, and where.
        reason: String,
    },
    /// A variable other than x1..xn.
    #[error(
        "dynamics.f[{component}] = \"{text}\" uses the unknown variable `{variable}`; \
         the state has {n} components, so only x1..x{n} are defined"
    )]
    UnknownVariable {
        /// 0-based component of f.
        component: usize,
        /// The expression.
        text: String,
        /// The variable.
        variable: String,
        /// The state dimension.
        n: usize,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Func1 {
    Sin,
    Cos,
    Tan,
    Asin,
    Acos,
    Atan,
    Sinh,
    Cosh,
    Tanh,
    Exp,
    Ln,
    Log10,
    Sqrt,
    Abs,
    Sign,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Func2 {
    Min,
    Max,
    Atan2,
    Pow,
}

/// The one table of the functions of one argument, for doubles and for intervals alike (both
/// have a method of each name); `$sign` is sign(v).
macro_rules! func1_dispatch {
    ($f:expr, $v:expr, $sign:expr) => {
        match $f {
            Func1::Sin => $v.sin(),
            Func1::Cos => $v.cos(),
            Func1::Tan => $v.tan(),
            Func1::Asin => $v.asin(),
            Func1::Acos => $v.acos(),
            Func1::Atan => $v.atan(),
            Func1::Sinh => $v.sinh(),
            Func1::Cosh => $v.cosh(),
            Func1::Tanh => $v.tanh(),
            Func1::Exp => $v.exp(),
            Func1::Ln => $v.ln(),
            Func1::Log10 => $v.log10(),
            Func1::Sqrt => $v.sqrt(),
            Func1::Abs => $v.abs(),
            Func1::Sign => $sign,
        }
    };
}

impl Func1 {
    fn by_name(name: &str) -> Option<Self> {
        Some(match name {
            "sin" => Self::Sin,
            "cos" => Self::Cos,
            "tan" => Self::Tan,
            "asin" => Self::Asin,
            "acos" => Self::Acos,
            "atan" => Self::Atan,
            "sinh" => Self::Sinh,
            "cosh" => Self::Cosh,
            "tanh" => Self::Tanh,
            "exp" => Self::Exp,
            "ln" | "log" => Self::Ln,
            "log10" => Self::Log10,
            "sqrt" => Self::Sqrt,
            "abs" => Self::Abs,
            "sign" => Self::Sign,
            _ => return None,
        })
    }

    #[inline]
    fn apply(self, v: f64) -> f64 {
        func1_dispatch!(self, v, crate::interval::sign(v))
    }

    /// [`Self::apply`] over an interval.
    fn apply_interval(self, v: Interval) -> Interval {
        func1_dispatch!(self, v, v.sign())
    }
}

impl Func2 {
    fn by_name(name: &str) -> Option<Self> {
        Some(match name {
            "min" => Self::Min,
            "max" => Self::Max,
            "atan2" => Self::Atan2,
            "pow" => Self::Pow,
            _ => return None,
        })
    }

    #[inline]
    fn apply(self, a: f64, b: f64) -> f64 {
        match self {
            Self::Min => a.min(b),
            Self::Max => a.max(b),
            Self::Atan2 => a.atan2(b),
            Self::Pow => a.powf(b),
        }
    }

    /// [`Self::apply`] over intervals.
    fn apply_interval(self, a: Interval, b: Interval) -> Interval {
        match self {
            Self::Min => a.min(b),
            Self::Max => a.max(b),
            Self::Atan2 => a.atan2(b),
            Self::Pow => a.powf(b),
        }
    }
}

/// Expression tree.
#[derive(Debug, Clone, PartialEq)]
enum Ast {
    Num(f64),
    Var(usize),
    Neg(Box<Ast>),
    Add(Box<Ast>, Box<Ast>),
    Sub(Box<Ast>, Box<Ast>),
    Mul(Box<Ast>, Box<Ast>),
    Div(Box<Ast>, Box<Ast>),
    Pow(Box<Ast>, Box<Ast>),
    Call1(Func1, Box<Ast>),
    Call2(Func2, Box<Ast>, Box<Ast>),
}

// ---------------------------------------------------------------------------------------------
// Parsing
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone, PartialEq)]
enum Token {
    Num(f64),
    Ident(String),
    Op(char),
    LParen,
    RParen,
    Comma,
}

/// (token, column of its first character, 1-based)
fn tokenize(text: &str) -> Result<Vec<(Token, usize)>, String> {
    let chars: Vec<char> = text.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < chars.len() {
        let c = chars[i];
        let col = i + 1;
        if c.is_whitespace() {
            i += 1;
        } else if c.is_ascii_digit()
            || (c == '.' && chars.get(i + 1).is_some_and(char::is_ascii_digit))
        {
            let start = i;
            while i < chars.len() && (chars[i].is_ascii_digit() || chars[i] == '.') {
                i += 1;
            }
            if i < chars.len() && (chars[i] == 'e' || chars[i] == 'E') {
                let mut j = i + 1;
                if j < chars.len() && (chars[j] == '+' || chars[j] == '-') {
                    j += 1;
                }
                if j < chars.len() && chars[j].is_ascii_digit() {
                    i = j;
                    while i < chars.len() && chars[i].is_ascii_digit() {
                        i += 1;
                    }
                }
            }
            let s: String = chars[start..i].iter().collect();
            let v: f64 = s
                .parse()
                .map_err(|_| format!("`{s}` at column {col} is not a number"))?;
            out.push((Token::Num(v), col));
        } else if c.is_alphabetic() || c == '_' || c == 'π' {
            let start = i;
            while i < chars.len() && (chars[i].is_alphanumeric() || chars[i] == '_') {
                i += 1;
            }
            if i == start {
                i += 1;
            }
            out.push((Token::Ident(chars[start..i].iter().collect()), col));
        } else if c == '*' && chars.get(i + 1) == Some(&'*') {
            out.push((Token::Op('^'), col));
            i += 2;
        } else {
            let tok = match c {
                '+' | '-' | '*' | '/' | '^' => Token::Op(c),
                '(' => Token::LParen,
                ')' => Token::RParen,
                ',' => Token::Comma,
                _ => return Err(format!("unexpected character `{c}` at column {col}")),
            };
            out.push((tok, col));
            i += 1;
        }
    }
    Ok(out)
}

struct Parser<'a> {
    tokens: &'a [(Token, usize)],
    pos: usize,
    n: usize,
    end_col: usize,
}

enum ParseFailure {
    Syntax(String),
    UnknownVariable(String),
}

type PResult = Result<Ast, ParseFailure>;

fn syntax(msg: String) -> ParseFailure {
    ParseFailure::Syntax(msg)
}

impl Parser<'_> {
    fn peek(&self) -> Option<&Token> {
        self.tokens.get(self.pos).map(|t| &t.0)
    }

    fn col(&self) -> usize {
        self.tokens.get(self.pos).map_or(self.end_col, |t| t.1)
    }

    fn expect(&mut self, want: Token, what: &str) -> Result<(), ParseFailure> {
        if self.peek() == Some(&want) {
            self.pos += 1;
            Ok(())
        } else {
            Err(syntax(format!("expected {what} at column {}", self.col())))
        }
    }

    /// sum := product (('+' | '-') product)*
    fn sum(&mut self) -> PResult {
        let mut lhs = self.product()?;
        while let Some(Token::Op(op @ ('+' | '-'))) = self.peek() {
            let op = *op;
            self.pos += 1;
            let rhs = self.product()?;
            lhs = if op == '+' {
                Ast::Add(Box::new(lhs), Box::new(rhs))
            } else {
                Ast::Sub(Box::new(lhs), Box::new(rhs))
            };
        }
        Ok(lhs)
    }

    /// product := unary (('*' | '/') unary)*
    fn product(&mut self) -> PResult {
        let mut lhs = self.unary()?;
        while let Some(Token::Op(op @ ('*' | '/'))) = self.peek() {
            let op = *op;
            self.pos += 1;
            let rhs = self.unary()?;
            lhs = if op == '*' {
                Ast::Mul(Box::new(lhs), Box::new(rhs))
            } else {
                Ast::Div(Box::new(lhs), Box::new(rhs))
            };
        }
        Ok(lhs)
    }

    /// unary := ('-' | '+') unary | power
    fn unary(&mut self) -> PResult {
        match self.peek() {
            Some(Token::Op('-')) => {
                self.pos += 1;
                Ok(Ast::Neg(Box::new(self.unary()?)))
            }
            Some(Token::Op('+')) => {
                self.pos += 1;
                self.unary()
            }
            _ => self.power(),
        }
    }

    /// power := atom ('^' unary)?   (right-associative; the exponent may carry a sign)
    fn power(&mut self) -> PResult {
        let base = self.atom()?;
        if let Some(Token::Op('^')) = self.peek() {
            self.pos += 1;
            let exp = self.unary()?;
            return Ok(Ast::Pow(Box::new(base), Box::new(exp)));
        }
        Ok(base)
    }

    fn atom(&mut self) -> PResult {
        let col = self.col();
        let Some(tok) = self.peek().cloned() else {
            return Err(syntax(format!(
                "unexpected end of expression at column {col}"
            )));
        };
        self.pos += 1;
        match tok {
            Token::Num(v) => Ok(Ast::Num(v)),
            Token::LParen => {
                let e = self.sum()?;
                self.expect(Token::RParen, "`)`")?;
                Ok(e)
            }
            Token::Ident(name) => {
                if self.peek() == Some(&Token::LParen) {
                    self.pos += 1;
                    if let Some(f) = Func1::by_name(&name) {
                        let a = self.sum()?;
                        self.expect(Token::RParen, &format!("`)` closing {name}(…)"))?;
                        return Ok(Ast::Call1(f, Box::new(a)));
                    }
                    if let Some(f) = Func2::by_name(&name) {
                        let a = self.sum()?;
                        self.expect(
                            Token::Comma,
                            &format!("`,` between the two arguments of {name}"),
                        )?;
                        let b = self.sum()?;
                        self.expect(Token::RParen, &format!("`)` closing {name}(…, …)"))?;
                        return Ok(Ast::Call2(f, Box::new(a), Box::new(b)));
                    }
                    return Err(syntax(format!("unknown function `{name}` at column {col}")));
                }
                match name.as_str() {
                    "PI" | "pi" | "π" => Ok(Ast::Num(std::f64::consts::PI)),
                    "E" => Ok(Ast::Num(std::f64::consts::E)),
                    _ => match state_variable(&name) {
                        Some(i) if i < self.n => Ok(Ast::Var(i)),
                        _ => Err(ParseFailure::UnknownVariable(name)),
                    },
                }
            }
            Token::Op(c) => Err(syntax(format!("unexpected `{c}` at column {col}"))),
            Token::RParen => Err(syntax(format!("unexpected `)` at column {col}"))),
            Token::Comma => Err(syntax(format!("unexpected `,` at column {col}"))),
        }
    }
}

/// `x1` -> 0, `x10` -> 9; anything else is not a state variable.
fn state_variable(name: &str) -> Option<usize> {
    let digits = name.strip_prefix('x')?;
    if digits.is_empty() || digits.starts_with('0') || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse::<usize>().ok()?.checked_sub(1)
}

fn parse(component: usize, text: &str, n: usize) -> Result<Ast, ExprError> {
    let parse_err = |reason: String| ExprError::Parse {
        component,
        text: text.to_string(),
        reason,
    };
    let chars = text.chars().count();
    if chars > MAX_EXPRESSION_CHARS {
        return Err(ExprError::TooLong {
            component,
            what: format!("{chars} characters; at most {MAX_EXPRESSION_CHARS} are supported"),
        });
    }
    let tokens = tokenize(text).map_err(parse_err)?;
    if tokens.len() > MAX_EXPRESSION_TOKENS {
        return Err(ExprError::TooLong {
            component,
            what: format!(
                "{} tokens (numbers, variables, operators, functions, parentheses); at most \
                 {MAX_EXPRESSION_TOKENS} are supported",
                tokens.len()
            ),
        });
    }
    if tokens.is_empty() {
        return Err(parse_err("the expression is empty".into()));
    }
    let mut p = Parser {
        tokens: &tokens,
        pos: 0,
        n,
        end_col: text.chars().count() + 1,
    };
    let ast = p.sum().map_err(|f| match f {
        ParseFailure::Syntax(reason) => parse_err(reason),
        ParseFailure::UnknownVariable(variable) => ExprError::UnknownVariable {
            component,
            text: text.to_string(),
            variable,
            n,
        },
    })?;
    if p.pos < tokens.len() {
        return Err(parse_err(format!("unexpected input at column {}", p.col())));
    }
    Ok(fold(ast))
}

// ---------------------------------------------------------------------------------------------
// Folding and differentiation
// ---------------------------------------------------------------------------------------------

fn num(v: f64) -> Ast {
    Ast::Num(v)
}

fn b(a: Ast) -> Box<Ast> {
    Box::new(a)
}

/// Constant folding and the identities 0·a, 1·a, a + 0, a − 0, a/1, a^1, a^0 (which keep the
/// compiled programs and the derivatives short).
// Comparisons rather than float literal patterns: they say that -0.0 counts as zero.
#[allow(clippy::redundant_guards)]
fn fold(a: Ast) -> Ast {
    use Ast::*;
    match a {
        Num(_) | Var(_) => a,
        Neg(x) => match fold(*x) {
            Num(v) => Num(-v),
            Neg(y) => *y,
            y => Neg(b(y)),
        },
        Add(x, y) => match (fold(*x), fold(*y)) {
            (Num(p), Num(q)) => Num(p + q),
            (Num(z), e) | (e, Num(z)) if z == 0.0 => e,
            (p, q) => Add(b(p), b(q)),
        },
        Sub(x, y) => match (fold(*x), fold(*y)) {
            (Num(p), Num(q)) => Num(p - q),
            (e, Num(z)) if z == 0.0 => e,
            (Num(z), e) if z == 0.0 => fold(Neg(b(e))),
            (p, q) => Sub(b(p), b(q)),
        },
        Mul(x, y) => match (fold(*x), fold(*y)) {
            (Num(p), Num(q)) => Num(p * q),
            (Num(z), _) | (_, Num(z)) if z == 0.0 => Num(0.0),
            (Num(o), e) | (e, Num(o)) if o == 1.0 => e,
            (p, q) => Mul(b(p), b(q)),
        },
        Div(x, y) => match (fold(*x), fold(*y)) {
            (Num(p), Num(q)) => Num(p / q),
            (Num(z), _) if z == 0.0 => Num(0.0),
            (e, Num(o)) if o == 1.0 => e,
            (p, q) => Div(b(p), b(q)),
        },
        Pow(x, y) => match (fold(*x), fold(*y)) {
            (Num(p), Num(q)) => Num(p.powf(q)),
            (_, Num(z)) if z == 0.0 => Num(1.0),
            (e, Num(o)) if o == 1.0 => e,
            (p, q) => Pow(b(p), b(q)),
        },
        Call1(f, x) => match fold(*x) {
            Num(v) => Num(f.apply(v)),
            y => Call1(f, b(y)),
        },
        Call2(f, x, y) => match (fold(*x), fold(*y)) {
            (Num(p), Num(q)) => Num(f.apply(p, q)),
            (p, q) => Call2(f, b(p), b(q)),
        },
    }
}

fn depends_on(a: &Ast, j: usize) -> bool {
    use Ast::*;
    match a {
        Num(_) => false,
        Var(i) => *i == j,
        Neg(x) | Call1(_, x) => depends_on(x, j),
        Add(x, y) | Sub(x, y) | Mul(x, y) | Div(x, y) | Pow(x, y) | Call2(_, x, y) => {
            depends_on(x, j) || depends_on(y, j)
        }
    }
}

/// ∂a/∂x_j, folded.
fn derive(a: &Ast, j: usize) -> Ast {
    use Ast::*;
    if !depends_on(a, j) {
        return num(0.0);
    }
    let d = |e: &Ast| derive(e, j);
    let c = |e: &Ast| b(e.clone());
    let out = match a {
        Num(_) => num(0.0),
        Var(i) => num(if *i == j { 1.0 } else { 0.0 }),
        Neg(x) => Neg(b(d(x))),
        Add(x, y) => Add(b(d(x)), b(d(y))),
        Sub(x, y) => Sub(b(d(x)), b(d(y))),
        Mul(x, y) => Add(b(Mul(b(d(x)), c(y))), b(Mul(c(x), b(d(y))))),
        Div(x, y) => Div(
            b(Sub(b(Mul(b(d(x)), c(y))), b(Mul(c(x), b(d(y)))))),
            b(Pow(c(y), b(num(2.0)))),
        ),
        Pow(x, y) if !depends_on(y, j) => Mul(
            b(Mul(c(y), b(Pow(c(x), b(Sub(c(y), b(num(1.0)))))))),
            b(d(x)),
        ),
        // d(x^y) = x^y·(y'·ln x + y·x'/x)
        Pow(x, y) => Mul(
            c(a),
            b(Add(
                b(Mul(b(d(y)), b(Call1(Func1::Ln, c(x))))),
                b(Div(b(Mul(c(y), b(d(x)))), c(x))),
            )),
        ),
        Call1(f, x) => {
            let inner = d(x);
            let outer = match f {
                Func1::Sin => Call1(Func1::Cos, c(x)),
                Func1::Cos => Neg(b(Call1(Func1::Sin, c(x)))),
                Func1::Tan => Add(b(num(1.0)), b(Pow(b(Call1(Func1::Tan, c(x))), b(num(2.0))))),
                Func1::Asin => Div(
                    b(num(1.0)),
                    b(Call1(
                        Func1::Sqrt,
                        b(Sub(b(num(1.0)), b(Pow(c(x), b(num(2.0)))))),
                    )),
                ),
                Func1::Acos => Neg(b(Div(
                    b(num(1.0)),
                    b(Call1(
                        Func1::Sqrt,
                        b(Sub(b(num(1.0)), b(Pow(c(x), b(num(2.0)))))),
                    )),
                ))),
                Func1::Atan => Div(b(num(1.0)), b(Add(b(num(1.0)), b(Pow(c(x), b(num(2.0))))))),
                Func1::Sinh => Call1(Func1::Cosh, c(x)),
                Func1::Cosh => Call1(Func1::Sinh, c(x)),
                Func1::Tanh => Sub(
                    b(num(1.0)),
                    b(Pow(b(Call1(Func1::Tanh, c(x))), b(num(2.0)))),
                ),
                Func1::Exp => Call1(Func1::Exp, c(x)),
                Func1::Ln => Div(b(num(1.0)), c(x)),
                Func1::Log10 => Div(b(num(1.0 / std::f64::consts::LN_10)), c(x)),
                Func1::Sqrt => Div(b(num(0.5)), b(Call1(Func1::Sqrt, c(x)))),
                Func1::Abs => Call1(Func1::Sign, c(x)),
                Func1::Sign => num(0.0),
            };
            Mul(b(outer), b(inner))
        }
        Call2(f, x, y) => {
            let (dx, dy) = (d(x), d(y));
            match f {
                // min/max = ½(a + b) ∓ ½|a − b|
                Func2::Min | Func2::Max => {
                    let s = if *f == Func2::Min { -0.5 } else { 0.5 };
                    Add(
                        b(Mul(b(num(0.5)), b(Add(b(dx.clone()), b(dy.clone()))))),
                        b(Mul(
                            b(Mul(b(num(s)), b(Call1(Func1::Sign, b(Sub(c(x), c(y))))))),
                            b(Sub(b(dx), b(dy))),
                        )),
                    )
                }
                // atan2(y, x)' = (x·y' − y·x') / (x² + y²), with (a, b) = (y, x)
                Func2::Atan2 => Div(
                    b(Sub(b(Mul(c(y), b(dx))), b(Mul(c(x), b(dy))))),
                    b(Add(b(Pow(c(x), b(num(2.0)))), b(Pow(c(y), b(num(2.0)))))),
                ),
                Func2::Pow => derive(&Pow(c(x), c(y)), j),
            }
        }
    };
    fold(out)
}

// ---------------------------------------------------------------------------------------------
// Compiled programs
// ---------------------------------------------------------------------------------------------

#[derive(Debug, Clone, Copy, PartialEq)]
enum Instr {
    Const(f64),
    Var(u32),
    Neg,
    Add,
    Sub,
    Mul,
    Div,
    Powf,
    Powi(i32),
    Square,
    Call1(Func1),
    Call2(Func2),
    // Fused forms: a binary operation with a constant operand, a function of a variable. They
    // compute exactly the same IEEE operations as the unfused code (operand order kept), with
    // fewer dispatches and stack moves: `0.5*sin(x2)` is two instructions instead of four.
    /// top ← c op top / top ← top op c.
    AddConst(f64),
    MulConst(f64),
    SubConst(f64),
    ConstSub(f64),
    DivConst(f64),
    ConstDiv(f64),
    /// push f(x[i]).
    Call1Var(Func1, u32),
}

/// What the stack machine computes with: doubles, or intervals for ρ's proven bound.
trait Scalar:
    Copy
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::Neg<Output = Self>
{
    fn konst(v: f64) -> Self;
    fn square(self) -> Self;
    fn powi(self, k: i32) -> Self;
    fn powf(self, y: Self) -> Self;
    fn call1(f: Func1, v: Self) -> Self;
    fn call2(f: Func2, a: Self, b: Self) -> Self;
}

impl Scalar for f64 {
    #[inline]
    fn konst(v: f64) -> Self {
        v
    }
    #[inline]
    fn square(self) -> Self {
        self * self
    }
    #[inline]
    fn powi(self, k: i32) -> Self {
        f64::powi(self, k)
    }
    #[inline]
    fn powf(self, y: Self) -> Self {
        f64::powf(self, y)
    }
    #[inline]
    fn call1(f: Func1, v: Self) -> Self {
        f.apply(v)
    }
    #[inline]
    fn call2(f: Func2, a: Self, b: Self) -> Self {
        f.apply(a, b)
    }
}

impl Scalar for Interval {
    fn konst(v: f64) -> Self {
        Interval::point(v)
    }
    fn square(self) -> Self {
        self.sqr()
    }
    fn powi(self, k: i32) -> Self {
        Interval::powi(self, k)
    }
    fn powf(self, y: Self) -> Self {
        Interval::powf(self, y)
    }
    fn call1(f: Func1, v: Self) -> Self {
        f.apply_interval(v)
    }
    fn call2(f: Func2, a: Self, b: Self) -> Self {
        f.apply_interval(a, b)
    }
}

/// A compiled scalar expression: a postfix program for a small value stack.
#[derive(Debug, Clone, PartialEq)]
struct Program {
    code: Vec<Instr>,
    depth: usize,
    /// The program is a chain: one value (a constant, x_i or f(x_i)) and then only operations
    /// on the top of the stack (`0.5*sin(x2)`, `2*sin(2*x1)`), so it runs on one value without
    /// the stack ([`Self::run_chain`]).
    chain: bool,
}

impl Program {
    fn compile(a: &Ast) -> Self {
        let mut code = Vec::new();
        let depth = emit(a, &mut code);
        let chain = code.split_first().is_some_and(|(first, rest)| {
            matches!(first, Instr::Const(_) | Instr::Var(_) | Instr::Call1Var(..))
                && rest.iter().all(|ins| unary(*ins, 0.0).is_some())
        });
        Self { code, depth, chain }
    }

    fn constant(&self) -> Option<f64> {
        match self.code.as_slice() {
            [Instr::Const(v)] => Some(*v),
            _ => None,
        }
    }

    /// Evaluates at x with `stack.len() >= depth`.
    #[inline]
    fn eval(&self, x: &[f64], stack: &mut [f64]) -> f64 {
        if self.chain {
            return self.run_chain(x);
        }
        self.run(x, stack)
    }

    /// [`Self::run`] of a chain: the same instructions, applied to one value; c·f(x_i) and
    /// c·f(k·x_i), the paper's shapes, written out.
    #[inline]
    fn run_chain(&self, x: &[f64]) -> f64 {
        match *self.code.as_slice() {
            [Instr::Call1Var(f, i), Instr::MulConst(c)] => return f.apply(x[i as usize]) * c,
            [
                Instr::Var(i),
                Instr::MulConst(k),
                Instr::Call1(f),
                Instr::MulConst(c),
            ] => return f.apply(x[i as usize] * k) * c,
            _ => {}
        }
        let Some((first, rest)) = self.code.split_first() else {
            return unreachable_binary();
        };
        let mut v = match *first {
            Instr::Const(c) => c,
            Instr::Var(i) => x[i as usize],
            Instr::Call1Var(f, i) => f.apply(x[i as usize]),
            _ => unreachable_binary(),
        };
        for ins in rest {
            v = unary(*ins, v).unwrap_or_else(unreachable_binary);
        }
        v
    }

    /// Encloses the expression's values over the box `x` ([`Interval`] arithmetic, rounded
    /// outward), with `stack.len() >= depth`.
    fn eval_interval(&self, x: &[Interval], stack: &mut [Interval]) -> Interval {
        self.run(x, stack)
    }

    /// The stack machine, over doubles (the hot path: the same IEEE operations as written out)
    /// or over intervals.
    #[inline]
    fn run<V: Scalar>(&self, x: &[V], stack: &mut [V]) -> V {
        let mut sp = 0usize;
        for ins in &self.code {
            match *ins {
                Instr::Const(v) => {
                    stack[sp] = V::konst(v);
                    sp += 1;
                }
                Instr::Var(i) => {
                    stack[sp] = x[i as usize];
                    sp += 1;
                }
                Instr::Neg
                | Instr::Square
                | Instr::Powi(_)
                | Instr::Call1(_)
                | Instr::AddConst(_)
                | Instr::MulConst(_)
                | Instr::SubConst(_)
                | Instr::ConstSub(_)
                | Instr::DivConst(_)
                | Instr::ConstDiv(_) => {
                    stack[sp - 1] = unary(*ins, stack[sp - 1])
                        .unwrap_or_else(|| V::konst(unreachable_binary()));
                }
                Instr::Call1Var(f, i) => {
                    stack[sp] = V::call1(f, x[i as usize]);
                    sp += 1;
                }
                Instr::Add
                | Instr::Sub
                | Instr::Mul
                | Instr::Div
                | Instr::Powf
                | Instr::Call2(_) => {
                    let r = stack[sp - 1];
                    let l = stack[sp - 2];
                    sp -= 1;
                    stack[sp - 1] = match *ins {
                        Instr::Add => l + r,
                        Instr::Sub => l - r,
                        Instr::Mul => l * r,
                        Instr::Div => l / r,
                        Instr::Powf => l.powf(r),
                        Instr::Call2(f) => V::call2(f, l, r),
                        _ => V::konst(unreachable_binary()),
                    };
                }
            }
        }
        stack[0]
    }

    /// Whether the program reads x_j.
    fn reads(&self, j: usize) -> bool {
        self.code
            .iter()
            .any(|ins| matches!(*ins, Instr::Var(i) | Instr::Call1Var(_, i) if i as usize == j))
    }
}

#[cold]
fn unreachable_binary() -> f64 {
    f64::NAN
}

/// The result of instruction `ins` on the top of the stack `v`, for the instructions that read
/// and replace only the top (`None` for the others): one definition for the stack machine and
/// the chains.
#[inline(always)]
fn unary<V: Scalar>(ins: Instr, v: V) -> Option<V> {
    Some(match ins {
        Instr::Neg => -v,
        Instr::Square => v.square(),
        Instr::Powi(k) => v.powi(k),
        Instr::Call1(f) => V::call1(f, v),
        Instr::AddConst(c) => v + V::konst(c),
        Instr::MulConst(c) => v * V::konst(c),
        Instr::SubConst(c) => v - V::konst(c),
        Instr::ConstSub(c) => V::konst(c) - v,
        Instr::DivConst(c) => v / V::konst(c),
        Instr::ConstDiv(c) => V::konst(c) / v,
        Instr::Const(_)
        | Instr::Var(_)
        | Instr::Call1Var(..)
        | Instr::Add
        | Instr::Sub
        | Instr::Mul
        | Instr::Div
        | Instr::Powf
        | Instr::Call2(_) => return None,
    })
}

/// Appends the postfix code of `a`; returns the stack depth it needs.
fn emit(a: &Ast, code: &mut Vec<Instr>) -> usize {
    use Ast::*;
    let binary = |x: &Ast, y: &Ast, ins: Instr, code: &mut Vec<Instr>| {
        let dx = emit(x, code);
        let dy = emit(y, code);
        code.push(ins);
        dx.max(dy + 1)
    };
    match a {
        Num(v) => {
            code.push(Instr::Const(*v));
            1
        }
        Var(i) => {
            code.push(Instr::Var(*i as u32));
            1
        }
        Neg(x) => {
            let d = emit(x, code);
            code.push(Instr::Neg);
            d
        }
        // c + e and e + c, c·e and e·c are the same IEEE operation: one fused form each.
        Add(x, y) | Mul(x, y) if matches!(**x, Num(_)) || matches!(**y, Num(_)) => {
            let (c, e) = match (&**x, &**y) {
                (Num(c), e) => (*c, e),
                (e, Num(c)) => (*c, e),
                _ => unreachable!("one operand is a number"),
            };
            let d = emit(e, code);
            code.push(if matches!(a, Add(..)) {
                Instr::AddConst(c)
            } else {
                Instr::MulConst(c)
            });
            d
        }
        Sub(x, y) | Div(x, y) if matches!(**y, Num(_)) => {
            let Num(c) = **y else {
                unreachable!("the right operand is a number")
            };
            let d = emit(x, code);
            code.push(if matches!(a, Sub(..)) {
                Instr::SubConst(c)
            } else {
                Instr::DivConst(c)
            });
            d
        }
        Sub(x, y) | Div(x, y) if matches!(**x, Num(_)) => {
            let Num(c) = **x else {
                unreachable!("the left operand is a number")
            };
            let d = emit(y, code);
            code.push(if matches!(a, Sub(..)) {
                Instr::ConstSub(c)
            } else {
                Instr::ConstDiv(c)
            });
            d
        }
        Add(x, y) => binary(x, y, Instr::Add, code),
        Sub(x, y) => binary(x, y, Instr::Sub, code),
        Mul(x, y) => binary(x, y, Instr::Mul, code),
        Div(x, y) => binary(x, y, Instr::Div, code),
        Pow(x, y) => match **y {
            Num(2.0) => {
                let d = emit(x, code);
                code.push(Instr::Square);
                d
            }
            Num(k) if k.fract() == 0.0 && k.abs() <= 64.0 => {
                let d = emit(x, code);
                code.push(Instr::Powi(k as i32));
                d
            }
            _ => binary(x, y, Instr::Powf, code),
        },
        Call1(f, x) => {
            if let Var(i) = **x {
                code.push(Instr::Call1Var(*f, i as u32));
                return 1;
            }
            let d = emit(x, code);
            code.push(Instr::Call1(*f));
            d
        }
        Call2(f, x, y) => binary(x, y, Instr::Call2(*f), code),
    }
}

impl fmt::Display for Program {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}", self.code)
    }
}

/// The compiled vector field f: Rⁿ -> Rⁿ.
#[derive(Debug, Clone)]
pub struct Dynamics {
    texts: Vec<String>,
    asts: Vec<Ast>,
    programs: Vec<Program>,
    depth: usize,
}

impl Dynamics {
    /// Parses one expression per state component; n is the number of expressions.
    pub fn compile(texts: &[String]) -> Result<Self, ExprError> {
        let n = texts.len();
        let asts = texts
            .iter()
            .enumerate()
            .map(|(i, t)| parse(i, t, n))
            .collect::<Result<Vec<_>, _>>()?;
        let programs: Vec<Program> = asts.iter().map(Program::compile).collect();
        let depth = programs.iter().map(|p| p.depth).max().unwrap_or(1);
        Ok(Self {
            texts: texts.to_vec(),
            asts,
            programs,
            depth,
        })
    }

    /// n, the number of components.
    pub fn dim(&self) -> usize {
        self.programs.len()
    }

    /// The expressions as given.
    pub fn texts(&self) -> &[String] {
        &self.texts
    }

    /// Scratch length `eval_into` needs.
    pub fn scratch_len(&self) -> usize {
        self.depth.max(1)
    }

    /// out = f(x). `scratch` must hold at least `scratch_len()` values.
    #[inline]
    pub fn eval_into(&self, x: &[f64], out: &mut [f64], scratch: &mut [f64]) {
        for (o, p) in out.iter_mut().zip(&self.programs) {
            *o = p.eval(x, scratch);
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
        let entries: Vec<Program> = self
            .asts
            .iter()
            .flat_map(|a| (0..n).map(move |j| Program::compile(&derive(a, j))))
            .collect();
        let depth = entries.iter().map(|p| p.depth).max().unwrap_or(1);
        Ok(Jacobian { n, entries, depth })
    }
}

/// ∂f/∂x as n×n compiled expressions, row-major.
#[derive(Debug, Clone)]
pub struct Jacobian {
    n: usize,
    entries: Vec<Program>,
    depth: usize,
}

impl Jacobian {
    /// True when no entry depends on x: the Jacobian is the same everywhere.
    pub fn is_constant(&self) -> bool {
        self.entries.iter().all(|p| p.constant().is_some())
    }

    /// Row-major n×n values at x.
    pub fn eval(&self, x: &[f64], out: &mut [f64]) {
        let mut stack = vec![0.0; self.depth.max(1)];
        for (o, p) in out.iter_mut().zip(&self.entries) {
            *o = p.eval(x, &mut stack);
        }
    }

    /// n: the Jacobian is n×n.
    pub fn dim(&self) -> usize {
        self.n
    }

    /// Row-major n×n enclosures of the entries over the box `x` (one interval per component),
    /// rounded outward: every J(x) with x in the box lies entrywise in `out`.
    pub fn eval_interval(&self, x: &[Interval], out: &mut [Interval]) {
        let mut stack = vec![Interval::point(0.0); self.depth.max(1)];
        for (o, p) in out.iter_mut().zip(&self.entries) {
            *o = p.eval_interval(x, &mut stack);
        }
    }

    /// For each x_j, whether some entry depends on it (splitting the box along the others
    /// cannot tighten an enclosure).
    pub fn reads(&self) -> Vec<bool> {
        (0..self.n)
            .map(|j| self.entries.iter().any(|p| p.reads(j)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dynamics(texts: &[&str]) -> Result<Dynamics, ExprError> {
        Dynamics::compile(&texts.iter().map(|s| s.to_string()).collect::<Vec<_>>())
    }

    fn eval1(text: &str, x: &[f64]) -> f64 {
        let mut texts: Vec<String> = vec!["0".into(); x.len()];
        texts[0] = text.into();
        Dynamics::compile(&texts).unwrap().eval(x)[0]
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
    fn precedence_and_associativity() {
        let x = [2.0, 3.0];
        assert_eq!(eval1("-x1^2", &x), -4.0);
        assert_eq!(eval1("2^3^2", &x), 512.0);
        assert_eq!(eval1("x1**3", &x), 8.0);
        assert_eq!(eval1("2^-1", &x), 0.5);
        assert_eq!(eval1("1 - 2 - 3", &x), -4.0);
        assert_eq!(eval1("8 / 4 / 2", &x), 1.0);
        assert_eq!(eval1("2*x1 + x2*x2/3", &x), 7.0);
        assert_eq!(eval1("1.5e-1 + .5 + 2E1", &x), 20.65);
        assert_eq!(
            eval1("min(x1, x2) + max(x1, x2) + atan2(0, -1) - PI", &x),
            5.0
        );
        assert_eq!(eval1("abs(-x1) + sign(-3) + sign(0)", &x), 1.0);
        assert_eq!(eval1("pow(x1, 0.5)^2", &x), 2.0000000000000004);
        assert_eq!(eval1("ln(E) + log(1) + log10(100)", &x), 3.0);
    }

    #[test]
    fn variables_map_by_name() {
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
        assert!(dynamics(&["x0"]).is_err());
    }

    #[test]
    fn parse_errors_name_the_component_and_column() {
        for (text, needle) in [
            ("sin(x1", "`)`"),
            ("x1 +", "end of expression"),
            ("x1 $ 2", "`$`"),
            ("foo(x1)", "unknown function `foo`"),
            ("min(x1)", "`,`"),
            ("x1 x1", "unexpected input"),
            ("", "empty"),
            ("()", "`)`"),
        ] {
            let e = dynamics(&["x1", text]).unwrap_err();
            assert!(
                matches!(e, ExprError::Parse { component: 1, .. }),
                "{text}: {e}"
            );
            let msg = e.to_string();
            assert!(
                msg.contains("dynamics.f[1]") && msg.contains(needle),
                "{text}: {msg}"
            );
        }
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

    /// Every derivative rule against a central difference.
    #[test]
    fn derivatives_match_finite_differences() {
        let exprs = [
            "x1*x2 - x2/x1 + x1^3",
            "sin(x1)*cos(x2) + tan(0.3*x1)",
            "exp(-x1^2) + ln(x2) + log10(x1) + sqrt(x2)",
            "asin(0.2*x1) + acos(0.1*x2) + atan(x1*x2)",
            "sinh(0.5*x1) + cosh(0.2*x2) + tanh(x1 - x2)",
            "x1^x2 + pow(x2, 1.5) + abs(x1 - 3)",
            "min(x1, x2)^2 + max(2*x1, x2) + atan2(x2, x1)",
        ];
        let x = [1.3, 0.7];
        for e in exprs {
            let f = dynamics(&[e, "0"]).unwrap();
            let j = f.jacobian().unwrap();
            let mut jac = [0.0; 4];
            j.eval(&x, &mut jac);
            for k in 0..2 {
                let h = 1e-6;
                let mut xp = x;
                let mut xm = x;
                xp[k] += h;
                xm[k] -= h;
                let fd = (f.eval(&xp)[0] - f.eval(&xm)[0]) / (2.0 * h);
                assert!(
                    (jac[k] - fd).abs() < 1e-6 * fd.abs().max(1.0),
                    "∂({e})/∂x{}: {} vs {fd}",
                    k + 1,
                    jac[k]
                );
            }
        }
    }

    #[test]
    fn constants_fold() {
        let f = dynamics(&["2*PI*0 + 3*(1+1)*x1"]).unwrap();
        // 6·x1: one load and one fused multiply.
        assert_eq!(f.programs[0].code.len(), 2);
        assert_eq!(f.eval(&[2.0])[0], 12.0);
    }

    #[test]
    fn fused_constant_operations_are_the_same_ieee_operations() {
        let f = dynamics(&[
            "3 - x1",
            "x1 - 3",
            "3 / x1",
            "x1 / 3",
            "0.1 + x1",
            "x1 * 0.7",
            "0.5*sin(x1)",
            "2*sin(2*x1) - cos(x1)/3",
        ])
        .unwrap();
        for x in [0.3, -1.7, 12.25, 1e-300, -7.5e12] {
            let got = f.eval(&[x]);
            let want = [
                3.0 - x,
                x - 3.0,
                3.0 / x,
                x / 3.0,
                0.1 + x,
                x * 0.7,
                0.5 * x.sin(),
                2.0 * (2.0 * x).sin() - x.cos() / 3.0,
            ];
            for (k, (g, w)) in got.iter().zip(want).enumerate() {
                assert_eq!(
                    g.to_bits(),
                    w.to_bits(),
                    "expression {k} at x = {x}: {g} vs {w}"
                );
            }
        }
        assert_eq!(
            f.programs[6].code.len(),
            2,
            "0.5*sin(x1) is f(x1) and a multiply"
        );
    }

    /// A chain (one value, then operations on the top only) runs without the stack and gives
    /// the stack machine's result bit for bit; other programs are no chains.
    #[test]
    fn chains_equal_the_stack_machine() {
        let chains = [
            "0.5*sin(x1)",
            "2*sin(2*x1)",
            "0.2*cos(x1)",
            "-x1^2",
            "3 - 2/x1",
            "sqrt(abs(x1 + 1))^3 * 0.5 - 1",
            "exp(-x1) / 4",
            "sign(x1)",
            "1.5",
        ];
        let f = dynamics(&chains).unwrap();
        assert!(f.programs.iter().all(|p| p.chain), "{chains:?} are chains");
        let g = dynamics(&["x1 * x1", "sin(x1) + cos(x1)", "atan2(x1, 2)"]).unwrap();
        assert!(
            g.programs.iter().all(|p| !p.chain),
            "binary operations are no chains"
        );
        let mut rng = crate::rng::SplitMix64::new(3);
        let mut stack = vec![0.0; f.scratch_len()];
        for k in 0..10_000 {
            let x = match k % 5 {
                0 => rng.uniform(-1e-3, 1e-3),
                1 => rng.uniform(-1e6, 1e6),
                _ => rng.uniform(-20.0, 20.0),
            };
            for (p, text) in f.programs.iter().zip(chains) {
                let (chain, machine) = (p.run_chain(&[x]), p.run(&[x], &mut stack));
                assert!(
                    chain.to_bits() == machine.to_bits() || (chain.is_nan() && machine.is_nan()),
                    "{text} at {x}: {chain} vs {machine}"
                );
            }
        }
    }
}
