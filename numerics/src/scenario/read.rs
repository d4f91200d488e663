//! Reading a scenario: from a file (size and encoding checked before parsing), from TOML text or
//! the embedded paper example, into a [`ScenarioFile`] and on through validation.

use super::error::{ScenarioError, ScenarioErrorKind};
use super::file::ScenarioFile;
use super::limits::MAX_SCENARIO_BYTES;
use super::model::Scenario;
use super::set::ScenarioDoc;
use super::validate::validate;
use crate::spectra::Spectra;
use std::io::Read;
use std::path::Path;

/// The paper's Example 1, the default scenario.
pub const PAPER_EXAMPLE: &str = include_str!("../../../scenarios/paper-example-1.toml");

const PAPER_ORIGIN: &str = "<default: paper-example-1>";

impl Scenario {
    /// The embedded paper example, validated.
    pub fn paper_example() -> Result<Self, ScenarioError> {
        Self::from_toml_str(PAPER_EXAMPLE, PAPER_ORIGIN)
    }

    /// Reads and validates the scenario file at `path`.
    pub fn load(path: &Path) -> Result<Self, ScenarioError> {
        let (file, origin) = read_file(Some(path))?;
        Self::from_file(file).map_err(|kind| ScenarioError { origin, kind })
    }

    /// Parses and validates TOML text; `origin` names it in errors.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ScenarioError> {
        let wrap = |kind| ScenarioError {
            origin: origin.to_string(),
            kind,
        };
        let file = parse(text).map_err(wrap)?;
        Self::from_file(file).map_err(wrap)
    }

    /// Validates a parsed scenario file.
    pub fn from_file(file: ScenarioFile) -> Result<Self, ScenarioErrorKind> {
        validate(file, None)
    }

    /// [`Self::from_file`] for one of many variants of `earlier` (a sweep): when the file has
    /// the network, dynamics and exosystem of `earlier` and its initial states span the same
    /// box, the spectra are those of `earlier` (they depend on nothing else) instead of being
    /// computed again; everything else is validated as always.
    pub fn from_file_sharing(
        file: ScenarioFile,
        earlier: &Scenario,
    ) -> Result<Self, ScenarioErrorKind> {
        let r = &earlier.resolved;
        let same = file.network == r.network
            && file.dynamics == r.dynamics
            && file.exosystem == r.exosystem;
        validate(file, same.then(|| earlier.spectra.clone()))
    }

    /// The scenario of a resolved file ([`Self::resolved_toml`]) that was validated before,
    /// with the spectra computed then: everything is checked again except the spectra, whose
    /// ρ estimation is the costly part. `ptbc run` hands its coordinator the scenario this way,
    /// so both processes hold the same scenario without computing it twice.
    pub fn from_resolved_toml(
        text: &str,
        origin: &str,
        spectra: Spectra,
    ) -> Result<Self, ScenarioError> {
        let wrap = |kind| ScenarioError {
            origin: origin.to_string(),
            kind,
        };
        let file = parse(text).map_err(wrap)?;
        validate(file, Some(spectra)).map_err(wrap)
    }
}

fn parse(text: &str) -> Result<ScenarioFile, ScenarioErrorKind> {
    toml::from_str(text).map_err(|e| ScenarioErrorKind::Syntax(excerpt(&e.to_string())))
}

/// toml's messages span several lines: the position, the source line and a caret under the
/// problem, then what is wrong. Keep them as they are (a caret means nothing on one line), but
/// drop blank lines and cut lines of absurd length (a 100 kB line of brackets) so the message
/// stays readable.
fn excerpt(message: &str) -> String {
    const MAX_LINE_CHARS: usize = 160;
    let lines: Vec<String> = message
        .lines()
        .map(str::trim_end)
        .filter(|l| !l.trim().is_empty())
        .map(|l| match l.char_indices().nth(MAX_LINE_CHARS) {
            Some((cut, _)) => format!("{}…", &l[..cut]),
            None => l.to_string(),
        })
        .collect();
    lines.join("\n")
}

/// Reads a scenario file without validating it (`None`: the embedded paper example); returns it
/// with its origin for error messages.
pub fn read_file(path: Option<&Path>) -> Result<(ScenarioFile, String), ScenarioError> {
    let (text, origin) = read_source(path)?;
    match parse(&text) {
        Ok(file) => Ok((file, origin)),
        Err(kind) => Err(ScenarioError { origin, kind }),
    }
}

/// Reads a scenario file (`None`: the embedded paper example) as a TOML document, before it is
/// a [`ScenarioFile`], so that keys can be set in it by their path ([`ScenarioDoc`]).
pub fn read_document(path: Option<&Path>) -> Result<ScenarioDoc, ScenarioError> {
    let (text, origin) = read_source(path)?;
    match toml::from_str::<toml::Table>(&text) {
        Ok(table) => Ok(ScenarioDoc { table, origin }),
        Err(e) => Err(ScenarioError {
            origin,
            kind: ScenarioErrorKind::Syntax(excerpt(&e.to_string())),
        }),
    }
}

/// The text of a scenario file and its origin for messages.
fn read_source(path: Option<&Path>) -> Result<(String, String), ScenarioError> {
    Ok(match path {
        None => (PAPER_EXAMPLE.to_string(), PAPER_ORIGIN.to_string()),
        Some(p) => {
            let origin = p.display().to_string();
            let text = read_text(p).map_err(|kind| ScenarioError {
                origin: origin.clone(),
                kind,
            })?;
            (text, origin)
        }
    })
}

/// The file's text, refused when it is too large or not UTF-8.
fn read_text(p: &Path) -> Result<String, ScenarioErrorKind> {
    let meta = std::fs::metadata(p)?;
    if meta.len() > MAX_SCENARIO_BYTES {
        return Err(ScenarioErrorKind::TooLarge { size: meta.len() });
    }
    // At most one byte past the limit: a device or a pipe (/dev/zero) reports size 0 and would
    // otherwise be read until memory runs out.
    let mut bytes = Vec::new();
    std::fs::File::open(p).and_then(|f| f.take(MAX_SCENARIO_BYTES + 1).read_to_end(&mut bytes))?;
    if bytes.len() as u64 > MAX_SCENARIO_BYTES {
        return Err(ScenarioErrorKind::Io(std::io::Error::other(format!(
            "it holds more than {MAX_SCENARIO_BYTES} bytes, the limit for a scenario file"
        ))));
    }
    String::from_utf8(bytes).map_err(|e| ScenarioErrorKind::NotText {
        offset: e.utf8_error().valid_up_to(),
    })
}
