//! Setting any key of a scenario by its dotted path (`protocol.T`, `initial.x_range`,
//! `network.edges[2].weight`, `links.sample_period`), as `ptbc sweep --set` and
//! `ptbc compare --vary` do. The settings act on the parsed TOML document before it becomes a
//! [`ScenarioFile`], so every key the format knows can be set, including keys added to the
//! format later, and a set value is validated exactly like a value in the file.
//!
//! A value is typed by the schema: the text is read as a TOML value (`3`, `1e-3`, `[-20, 20]`,
//! `true`, `"rk4"`), and where the key wants a string, the text itself (`rk4`). A key the
//! format does not know, or a value the key's type cannot take, is a [`SetError`] naming both.

use super::error::ScenarioError;
use super::file::ScenarioFile;
use thiserror::Error;
use toml::{Table, Value};

/// A key or value of a setting the scenario format refuses.
#[derive(Debug, Clone, Error, PartialEq)]
#[error("{key}={value}: {message}")]
pub struct SetError {
    /// The dotted key as given.
    pub key: String,
    /// The value as given.
    pub value: String,
    /// What is wrong.
    pub message: String,
}

/// One part of a dotted key: a table key, optionally indexing an array (`edges[2]`, 0-based).
#[derive(Debug, Clone, PartialEq, Eq)]
struct Part {
    name: String,
    index: Option<usize>,
}

/// A dotted key of the scenario format.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KeyPath {
    text: String,
    parts: Vec<Part>,
}

impl KeyPath {
    /// Parses `a.b`, `a.b[3].c`; `Err` says what is wrong with the text.
    pub fn parse(text: &str) -> Result<Self, String> {
        let mut parts = Vec::new();
        for raw in text.split('.') {
            let (name, index) = match raw.split_once('[') {
                None => (raw, None),
                Some((name, rest)) => {
                    let i = rest
                        .strip_suffix(']')
                        .and_then(|i| i.trim().parse::<usize>().ok())
                        .ok_or_else(|| {
                            format!("`{raw}`: an index is written name[i], i = 0, 1, ...")
                        })?;
                    (name, Some(i))
                }
            };
            let ok = !name.is_empty()
                && name
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
            if !ok {
                return Err(format!(
                    "`{text}` is not a dotted scenario key (e.g. protocol.T, network.edges[2].weight)"
                ));
            }
            parts.push(Part {
                name: name.to_string(),
                index,
            });
        }
        Ok(Self {
            text: text.to_string(),
            parts,
        })
    }

    /// The key as given.
    pub fn as_str(&self) -> &str {
        &self.text
    }

    /// Puts `value` at this key of `doc`, creating missing tables on the way; `Err` when the
    /// way goes through something that is not a table, or an index past the array's end.
    fn put(&self, doc: &mut Table, value: Value) -> Result<(), String> {
        let mut table = doc;
        let last = self.parts.len() - 1;
        for (i, part) in self.parts.iter().enumerate() {
            let so_far = self.prefix(i);
            match part.index {
                None if i == last => {
                    table.insert(part.name.clone(), value);
                    return Ok(());
                }
                None => {
                    let next = table
                        .entry(part.name.clone())
                        .or_insert_with(|| Value::Table(Table::new()));
                    table = next
                        .as_table_mut()
                        .ok_or_else(|| format!("{so_far} is not a table"))?;
                }
                Some(k) => {
                    let array = table
                        .get_mut(&part.name)
                        .and_then(Value::as_array_mut)
                        .ok_or_else(|| {
                            let name = so_far.rsplit_once('[').map_or(so_far.as_str(), |(a, _)| a);
                            format!("{name} is not an array")
                        })?;
                    let len = array.len();
                    let slot = array.get_mut(k).ok_or_else(|| {
                        format!("{so_far}: index {k} is past the end (the array has {len} entries)")
                    })?;
                    if i == last {
                        *slot = value;
                        return Ok(());
                    }
                    table = slot
                        .as_table_mut()
                        .ok_or_else(|| format!("{so_far} is not a table"))?;
                }
            }
        }
        Ok(())
    }

    /// The key up to and including part `i`.
    fn prefix(&self, i: usize) -> String {
        self.parts[..=i]
            .iter()
            .map(|p| match p.index {
                Some(k) => format!("{}[{k}]", p.name),
                None => p.name.clone(),
            })
            .collect::<Vec<_>>()
            .join(".")
    }
}

/// A key and the value to give it, typed for the key.
#[derive(Debug, Clone, PartialEq)]
pub struct Setting {
    /// The key.
    pub key: KeyPath,
    /// The value, of the type the key takes.
    pub value: Value,
    /// The value as given.
    pub text: String,
}

impl Setting {
    /// A setting whose value is known to have the key's type (a seed).
    pub fn typed(key: KeyPath, value: Value) -> Self {
        let text = value_text(&value);
        Self { key, value, text }
    }
}

/// A value as a setting shows it: strings without quotes, numbers and arrays as TOML writes them.
pub fn value_text(v: &Value) -> String {
    match v {
        Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// The parsed TOML document of a scenario, before it is a [`ScenarioFile`].
#[derive(Debug, Clone)]
pub struct ScenarioDoc {
    /// The document.
    pub table: Table,
    /// The file name, or `<default: paper-example-1>`.
    pub origin: String,
}

impl ScenarioDoc {
    /// The scenario file of the document with `settings` applied in order.
    pub fn file_with(&self, settings: &[Setting]) -> Result<ScenarioFile, SetError> {
        let mut t = self.table.clone();
        for s in settings {
            s.key.put(&mut t, s.value.clone()).map_err(|m| SetError {
                key: s.key.text.clone(),
                value: s.text.clone(),
                message: m,
            })?;
        }
        to_file(t).map_err(|message| {
            // The setting is the suspect: the document alone was read before.
            let s = settings.last();
            SetError {
                key: s.map_or_else(String::new, |s| s.key.text.clone()),
                value: s.map_or_else(String::new, |s| s.text.clone()),
                message,
            }
        })
    }

    /// The document as a scenario file, without settings.
    pub fn file(&self) -> Result<ScenarioFile, ScenarioError> {
        to_file(self.table.clone()).map_err(|m| ScenarioError {
            origin: self.origin.clone(),
            kind: super::error::ScenarioErrorKind::Syntax(m),
        })
    }

    /// `key=text` typed for the key (see the module docs), checked against the format alone
    /// (no validation of the value's range: that comes with the whole scenario).
    pub fn setting(&self, key: &KeyPath, text: &str) -> Result<Setting, SetError> {
        let err = |message: String| SetError {
            key: key.text.clone(),
            value: text.to_string(),
            message,
        };
        let mut candidates = Vec::new();
        if let Some(v) = parse_value(text) {
            candidates.push(v);
        }
        if !matches!(candidates.first(), Some(Value::String(_))) {
            candidates.push(Value::String(text.to_string()));
        }
        let mut first_error = None;
        for value in candidates {
            let s = Setting {
                key: key.clone(),
                value,
                text: text.to_string(),
            };
            match self.file_with(std::slice::from_ref(&s)) {
                Ok(_) => return Ok(s),
                Err(e) => {
                    first_error.get_or_insert(e.message);
                }
            }
        }
        Err(err(first_error.unwrap_or_default()))
    }
}

/// `text` as a TOML value, if it is one.
fn parse_value(text: &str) -> Option<Value> {
    let t: Table = toml::from_str(&format!("v = {text}")).ok()?;
    t.get("v").cloned()
}

/// The document as a scenario file; `Err` is serde's message on one line.
fn to_file(t: Table) -> Result<ScenarioFile, String> {
    Value::Table(t).try_into::<ScenarioFile>().map_err(|e| {
        e.to_string()
            .lines()
            .map(str::trim)
            .collect::<Vec<_>>()
            .join(" ")
    })
}

/// Splits a list of values at the commas outside brackets and quotes:
/// `1,2,[3,4],"a,b"` → `1`, `2`, `[3,4]`, `"a,b"`.
pub fn split_values(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut depth = 0i32;
    let mut quote: Option<char> = None;
    let mut cur = String::new();
    for c in text.chars() {
        match (quote, c) {
            (Some(q), c) if c == q => quote = None,
            (Some(_), _) => {}
            (None, '"' | '\'') => quote = Some(c),
            (None, '[' | '{') => depth += 1,
            (None, ']' | '}') => depth -= 1,
            (None, ',') if depth == 0 => {
                out.push(std::mem::take(&mut cur).trim().to_string());
                continue;
            }
            _ => {}
        }
        cur.push(c);
    }
    out.push(cur.trim().to_string());
    out
}

/// `lo:hi:count` as `count` evenly spaced values from lo to hi (both included): integers when
/// lo and hi are integers and the spacing is whole, floats otherwise. `None` when `text` is not
/// of that form; `Err` when it is, but the count is not at least 1.
pub fn linspace(text: &str) -> Option<Result<Vec<String>, String>> {
    let parts: Vec<&str> = text.split(':').map(str::trim).collect();
    let [lo, hi, count] = parts.as_slice() else {
        return None;
    };
    let (a, b) = (lo.parse::<f64>().ok()?, hi.parse::<f64>().ok()?);
    let Ok(n) = count.parse::<usize>() else {
        return Some(Err(format!(
            "`{text}`: the count `{count}` of lo:hi:count is not a whole number"
        )));
    };
    if n == 0 || !a.is_finite() || !b.is_finite() {
        return Some(Err(format!(
            "`{text}`: lo:hi:count needs finite lo and hi and a count of at least 1"
        )));
    }
    if n == 1 {
        return Some(Ok(vec![lo.to_string()]));
    }
    if let (Ok(li), Ok(hi_i)) = (lo.parse::<i64>(), hi.parse::<i64>()) {
        let span = i128::from(hi_i) - i128::from(li);
        let steps = (n - 1) as i128;
        if span % steps == 0 {
            let d = span / steps;
            return Some(Ok((0..n as i128)
                .map(|i| (i128::from(li) + d * i).to_string())
                .collect()));
        }
    }
    let values = (0..n)
        .map(|i| {
            let v = if i == n - 1 {
                b
            } else {
                a + (b - a) * (i as f64) / ((n - 1) as f64)
            };
            // A float for TOML: `2.0`, not `2` (which would read as an integer).
            Value::Float(v).to_string()
        })
        .collect();
    Some(Ok(values))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::PAPER_EXAMPLE;

    fn doc() -> ScenarioDoc {
        ScenarioDoc {
            table: toml::from_str(PAPER_EXAMPLE).unwrap(),
            origin: "paper".into(),
        }
    }

    fn key(k: &str) -> KeyPath {
        KeyPath::parse(k).unwrap()
    }

    #[test]
    fn values_are_typed_by_the_schema() {
        let d = doc();
        let s = d.setting(&key("protocol.T"), "2").unwrap();
        assert_eq!(d.file_with(&[s]).unwrap().protocol.t_prescribed, 2.0);
        let s = d.setting(&key("solver.scheme"), "euler").unwrap();
        assert_eq!(s.value, Value::String("euler".into()));
        let s = d.setting(&key("initial.x_range"), "[-20, 20]").unwrap();
        assert_eq!(d.file_with(&[s]).unwrap().initial.x_range, [-20.0, 20.0]);
        let s = d.setting(&key("network.edges[0].weight"), "2.5").unwrap();
        assert_eq!(d.file_with(&[s]).unwrap().network.edges[0].weight, 2.5);
        let s = d.setting(&key("name"), "123").unwrap();
        assert_eq!(s.value, Value::String("123".into()));
        // a table the file does not have yet
        let s = d.setting(&key("solver.dt"), "1e-3").unwrap();
        assert_eq!(d.file_with(&[s]).unwrap().solver.dt, Some(1e-3));
    }

    #[test]
    fn unknown_keys_and_wrong_types_name_key_and_value() {
        let d = doc();
        let e = d.setting(&key("protocol.foo"), "1").unwrap_err();
        assert_eq!((e.key.as_str(), e.value.as_str()), ("protocol.foo", "1"));
        assert!(e.message.contains("foo"), "{e}");
        let e = d.setting(&key("initial.seed"), "1.5").unwrap_err();
        assert!(e.to_string().starts_with("initial.seed=1.5: "), "{e}");
        let e = d.setting(&key("protocol.T"), "abc").unwrap_err();
        assert!(e.to_string().starts_with("protocol.T=abc: "), "{e}");
        let e = d
            .setting(&key("network.edges[99].weight"), "1")
            .unwrap_err();
        assert!(e.message.contains("past the end"), "{e}");
        let e = d.setting(&key("name.x"), "1").unwrap_err();
        assert!(e.message.contains("not a table"), "{e}");
        assert!(KeyPath::parse("protocol..T").is_err());
        assert!(KeyPath::parse("a[x]").is_err());
    }

    #[test]
    fn lists_and_ranges() {
        assert_eq!(
            split_values("1, 2,[3,4],\"a,b\""),
            ["1", "2", "[3,4]", "\"a,b\""]
        );
        // 0 and 1 do not split into two whole steps: floats
        assert_eq!(linspace("0:1:3").unwrap().unwrap(), ["0.0", "0.5", "1.0"]);
        assert_eq!(
            linspace("1:5:5").unwrap().unwrap(),
            ["1", "2", "3", "4", "5"]
        );
        assert_eq!(
            linspace("0.5:2.5:3").unwrap().unwrap(),
            ["0.5", "1.5", "2.5"]
        );
        assert!(linspace("1,2").is_none());
        assert!(linspace("1:2:x").unwrap().is_err());
        assert!(linspace("1:2:0").unwrap().is_err());
    }
}
