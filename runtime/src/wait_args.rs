//! The waiting options every ptbc process shares on its command line (`--wait`, `--spin-us`):
//! one clap definition flattened into `ptbc-agent`, `ptbc-coordinator` and `ptbc run`, so the
//! names, defaults and meaning cannot drift apart, and the launcher passes them on unchanged.

use crate::ipc::{DEFAULT_SPIN, WaitStrategy};
use std::time::Duration;

/// How a process waits for data (see [`WaitStrategy`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum WaitKind {
    // Plain comments, not docs: clap would list documented values one per line in --help.
    // Block on the wake-up event at once.
    Block,
    // Poll briefly (an adaptive budget from --spin-us), then block.
    SpinBlock,
    // Poll with yields for a fixed budget, then block.
    Yield,
}

impl WaitKind {
    /// The name on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Block => "block",
            Self::SpinBlock => "spin-block",
            Self::Yield => "yield",
        }
    }
}

impl std::fmt::Display for WaitKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::Args)]
pub struct WaitArgs {
    /// How processes wait for data: block, spin-block (poll briefly, then block) or yield.
    #[arg(long, value_enum, default_value_t = WaitKind::SpinBlock)]
    pub wait: WaitKind,
    /// Spin budget of spin-block, in microseconds.
    #[arg(long, default_value_t = DEFAULT_SPIN.as_micros() as u64)]
    pub spin_us: u64,
}

impl Default for WaitArgs {
    fn default() -> Self {
        Self {
            wait: WaitKind::SpinBlock,
            spin_us: DEFAULT_SPIN.as_micros() as u64,
        }
    }
}

impl WaitArgs {
    pub fn strategy(&self) -> WaitStrategy {
        match self.wait {
            WaitKind::Block => WaitStrategy::Block,
            WaitKind::SpinBlock => WaitStrategy::SpinThenBlock {
                spin: Duration::from_micros(self.spin_us),
            },
            WaitKind::Yield => WaitStrategy::Yield,
        }
    }

    /// The same options for a child process's command line.
    pub fn to_args(&self) -> [String; 4] {
        [
            "--wait".into(),
            self.wait.name().into(),
            "--spin-us".into(),
            self.spin_us.to_string(),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{Parser, ValueEnum};

    #[derive(Debug, Parser)]
    struct Cli {
        #[command(flatten)]
        wait: WaitArgs,
    }

    #[test]
    fn names_are_the_value_enum_names() {
        for k in WaitKind::value_variants() {
            let pv = k.to_possible_value().unwrap();
            assert_eq!(pv.get_name(), k.name());
        }
    }

    #[test]
    fn defaults_and_round_trip() {
        let d = Cli::try_parse_from(["x"]).unwrap().wait;
        assert_eq!(d, WaitArgs::default());
        assert_eq!(
            d.strategy(),
            WaitStrategy::SpinThenBlock {
                spin: Duration::from_micros(200)
            }
        );
        let a = WaitArgs {
            wait: WaitKind::Yield,
            spin_us: 7,
        };
        let args = std::iter::once("x".to_string()).chain(a.to_args());
        assert_eq!(Cli::try_parse_from(args).unwrap().wait, a);
        assert_eq!(
            Cli::try_parse_from(["x", "--wait", "block"])
                .unwrap()
                .wait
                .strategy(),
            WaitStrategy::Block
        );
    }

    #[test]
    fn unknown_strategy_is_refused() {
        let e = Cli::try_parse_from(["x", "--wait", "busy"]).unwrap_err();
        assert_eq!(e.kind(), clap::error::ErrorKind::InvalidValue);
        let msg = e.to_string();
        assert!(
            msg.contains("--wait") && msg.contains("spin-block"),
            "{msg}"
        );
    }
}
