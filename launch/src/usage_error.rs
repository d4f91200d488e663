//! A command-line error in two lines: what is wrong (with clap's tip or the possible values on
//! the same line), then how the command is used and where its help is.

use clap::CommandFactory;

/// The two lines for `e`, a parse error of `ptbc ARGS` (`args` without the program name).
pub fn two_lines(e: &clap::Error, args: &[String]) -> String {
    let text = e.render().to_string();
    let mut what = String::new();
    let mut extras = Vec::new();
    let mut usage = None;
    for line in text.lines().map(str::trim) {
        if line.is_empty() || line.starts_with("For more information") {
            continue;
        }
        if let Some(u) = line.strip_prefix("Usage:") {
            usage.get_or_insert_with(|| u.trim().to_owned());
        } else if what.is_empty() {
            what = line.to_owned();
        } else if usage.is_none() {
            extras.push(
                line.trim_start_matches('[')
                    .trim_end_matches(']')
                    .to_owned(),
            );
        }
    }
    if !extras.is_empty() {
        what = format!("{what} ({})", extras.join("; "));
    }
    let sub = subcommand(args);
    let usage = usage.or_else(|| usage_of(sub.as_deref()));
    let help = match &sub {
        Some(s) => format!("ptbc {s} --help"),
        None => "ptbc --help".into(),
    };
    match usage {
        Some(u) => format!("{what}\nUsage: {u} (more: {help})"),
        None => format!("{what}\nMore: {help}"),
    }
}

/// The subcommand the arguments name, if any.
fn subcommand(args: &[String]) -> Option<String> {
    let cmd = crate::cli::Cli::command();
    args.iter()
        .find(|a| !a.starts_with('-'))
        .filter(|a| cmd.find_subcommand(a.as_str()).is_some())
        .cloned()
}

/// `ptbc run [OPTIONS] [SCENARIO]` and the like.
fn usage_of(sub: Option<&str>) -> Option<String> {
    let mut cmd = crate::cli::Cli::command();
    cmd.build();
    let rendered = match sub {
        Some(s) => cmd.find_subcommand_mut(s)?.render_usage(),
        None => cmd.render_usage(),
    };
    let text = rendered.to_string();
    let first = text.lines().next()?.trim();
    Some(
        first
            .strip_prefix("Usage:")
            .unwrap_or(first)
            .trim()
            .to_owned(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn lines_for(args: &[&str]) -> String {
        let mut all = vec!["ptbc"];
        all.extend_from_slice(args);
        let e = crate::cli::Cli::try_parse_from(all).expect_err("a parse error");
        let args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
        two_lines(&e, &args)
    }

    #[test]
    fn every_parse_error_is_two_lines() {
        for args in [
            &["run", "--bogus"][..],
            &["run", "--wait", "nope"],
            &["bogus"],
            &["run", "a", "b"],
            &["run", "--window", "x"],
            &["run", "--out"],
            &["--bogus"],
        ] {
            let text = lines_for(args);
            let lines: Vec<&str> = text.lines().collect();
            assert_eq!(lines.len(), 2, "{args:?}: {text}");
            assert!(lines[0].starts_with("error: "), "{args:?}: {text}");
            assert!(lines[1].starts_with("Usage: ptbc"), "{args:?}: {text}");
        }
        assert_eq!(
            lines_for(&["run", "--wait", "nope"]),
            "error: invalid value 'nope' for '--wait <WAIT>' (possible values: block, \
             spin-block, yield)\nUsage: ptbc run [OPTIONS] [SCENARIO] (more: ptbc run --help)"
        );
    }
}
