//! `ts2c eval`: score a built-in teacher or a policy checkpoint on held-out seeds.

use std::ops::Range;
use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;
use ts2c_core::SquashedGaussian;
use ts2c_server::run::Task;
use ts2c_server::run::evaluate::{self, Actor};

use crate::out::say;

/// Arguments of `ts2c eval`.
#[derive(Args)]
pub(crate) struct EvalArgs {
    /// Task: `driving` or `pendulum`.
    #[arg(long, default_value = "driving", value_parser = crate::cli::parse_task)]
    env: Task,
    /// Built-in teacher (driving: `rule-high`, `rule-medium`, `rule-low`;
    /// pendulum: `pendulum-rule`, `pendulum-mediocre`).
    #[arg(long, conflicts_with = "policy", required_unless_present = "policy")]
    teacher: Option<String>,
    /// Policy checkpoint (safetensors, from `Sac::save_policy`), driven deterministically.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// Seeds, `START..END`, one episode each (default: the task's held-out test seeds,
    /// driving 100..150, pendulum 10000..10050).
    #[arg(long, value_parser = parse_seeds)]
    seeds: Option<Range<u64>>,
    /// Episode horizon in steps (driving; default 1000, the test horizon).
    #[arg(long)]
    horizon: Option<u32>,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Parses `START..END` into a non-empty seed range.
pub(crate) fn parse_seeds(s: &str) -> Result<Range<u64>, String> {
    let (a, b) = s
        .split_once("..")
        .ok_or_else(|| format!("expected START..END, got {s:?}"))?;
    let start: u64 = a.trim().parse().map_err(|e| format!("seed {a:?}: {e}"))?;
    let end: u64 = b.trim().parse().map_err(|e| format!("seed {b:?}: {e}"))?;
    if end <= start {
        return Err(format!("empty seed range {s:?}"));
    }
    Ok(start..end)
}

pub(crate) fn run(args: &EvalArgs) -> anyhow::Result<()> {
    let seeds = args.seeds.clone().unwrap_or_else(|| args.env.test_seeds());
    let policy = match &args.policy {
        Some(path) => Some(
            SquashedGaussian::<f32>::load(path)
                .with_context(|| format!("loading policy {}", path.display()))?,
        ),
        None => None,
    };
    let actor = match (&args.teacher, &policy) {
        (Some(name), _) => Actor::Teacher(name),
        (None, Some(p)) => Actor::Policy(p),
        (None, None) => bail!("give --teacher NAME or --policy FILE"),
    };
    let summary = evaluate::evaluate(args.env, &actor, seeds, args.horizon)?;
    if args.json {
        say!("{}", serde_json::to_string(&summary)?);
    } else {
        say!("{}", serde_json::to_string_pretty(&summary)?);
    }
    Ok(())
}
