//! The `ptbc` command line itself: help, the embedded example, exit codes.

use std::process::Command;

fn ptbc(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_ptbc"))
        .args(args)
        .output()
        .expect("run ptbc")
}

fn stdout(args: &[&str]) -> String {
    let out = ptbc(args);
    assert!(out.status.success(), "ptbc {args:?}: {out:?}");
    String::from_utf8(out.stdout).expect("UTF-8 help")
}

/// The lines of a help text's `heading:` section, up to the next blank line.
fn section<'a>(help: &'a str, heading: &str) -> Vec<&'a str> {
    help.lines()
        .skip_while(|l| *l != heading)
        .skip(1)
        .take_while(|l| !l.trim().is_empty())
        .collect()
}

/// The subcommands `ptbc --help` lists (without clap's `help`).
fn subcommands() -> Vec<String> {
    let help = stdout(&["--help"]);
    let subs: Vec<String> = section(&help, "Commands:")
        .iter()
        .filter_map(|l| l.split_whitespace().next())
        .filter(|s| *s != "help")
        .map(str::to_string)
        .collect();
    assert!(subs.len() >= 8, "subcommands of ptbc --help: {subs:?}");
    subs
}

/// The long options a help text defines (not those its descriptions mention).
fn long_options(help: &str) -> Vec<String> {
    section(help, "Options:")
        .iter()
        .map(|l| l.trim_start())
        .filter(|l| l.starts_with('-'))
        .filter_map(|l| {
            l.split([' ', ',', '='])
                .find(|w| w.starts_with("--"))
                .map(str::to_string)
        })
        .collect()
}

/// `opt` occurs in `text` as a whole option (`--out`, not the start of `--out-dir`).
fn mentions(text: &str, opt: &str) -> bool {
    text.match_indices(opt).any(|(i, _)| {
        !text[i + opt.len()..]
            .chars()
            .next()
            .is_some_and(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    })
}

fn readme() -> String {
    std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md"))
        .expect("README.md")
}

/// The README's Commands section and, in its first code block, the synopsis of each
/// subcommand: its `ptbc SUB` line and the indented lines that continue it.
fn readme_commands() -> (String, Vec<(String, String)>) {
    let text = readme();
    let start = text.find("\n## Commands\n").expect("a Commands section");
    let rest = &text[start + 1..];
    let end = rest[3..].find("\n## ").map_or(rest.len(), |e| e + 3);
    let commands = rest[..end].to_string();
    let block: Vec<&str> = commands
        .lines()
        .skip_while(|l| *l != "```sh")
        .skip(1)
        .take_while(|l| *l != "```")
        .collect();
    let mut synopsis: Vec<(String, String)> = Vec::new();
    for line in block {
        if let Some(rest) = line.strip_prefix("ptbc ") {
            let sub = rest.split_whitespace().next().unwrap_or("").to_string();
            synopsis.push((sub, line.to_string()));
        } else if line.starts_with(' ')
            && let Some((_, text)) = synopsis.last_mut()
        {
            text.push('\n');
            text.push_str(line);
        }
    }
    (commands, synopsis)
}

#[test]
fn every_subcommand_has_help_with_examples() {
    assert!(section(&stdout(&["--help"]), "Examples:").len() >= 2);
    for sub in subcommands() {
        let help = stdout(&[&sub, "--help"]);
        let examples = section(&help, "Examples:");
        assert!(
            examples.iter().any(|l| l.trim_start().starts_with("ptbc ")),
            "ptbc {sub} --help has no Examples: section with a ptbc command:\n{help}"
        );
    }
}

#[test]
fn the_readme_synopsis_names_every_option_of_every_subcommand() {
    let (commands, synopsis) = readme_commands();
    let global = long_options(&stdout(&["--help"]));
    assert!(global.contains(&"--quiet".to_string()), "{global:?}");
    for opt in &global {
        assert!(
            mentions(&commands, opt),
            "the README's Commands section does not mention {opt}"
        );
    }
    let mut missing = Vec::new();
    for sub in subcommands() {
        let line = synopsis
            .iter()
            .find(|(s, _)| *s == sub)
            .map(|(_, l)| l.as_str())
            .unwrap_or_else(|| panic!("the README's synopsis has no line for ptbc {sub}"));
        for opt in long_options(&stdout(&[&sub, "--help"])) {
            if !global.contains(&opt) && !mentions(line, &opt) {
                missing.push(format!("ptbc {sub} {opt}"));
            }
        }
    }
    assert!(
        missing.is_empty(),
        "options of --help missing from the README's synopsis: {missing:?}"
    );
}

#[test]
fn example_prints_the_embedded_default_scenario() {
    let out = ptbc(&["example"]);
    assert!(out.status.success());
    assert_eq!(
        String::from_utf8_lossy(&out.stdout),
        ptbc_numerics::scenario::PAPER_EXAMPLE
    );
}

#[test]
fn unknown_subcommand_and_flag_exit_2() {
    assert_eq!(ptbc(&["frobnicate"]).status.code(), Some(2));
    assert_eq!(ptbc(&["simulate", "--bogus"]).status.code(), Some(2));
}
