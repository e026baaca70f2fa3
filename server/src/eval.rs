//! `ts2c eval`: score a built-in teacher or a policy checkpoint on held-out seeds.

use std::cell::RefCell;
use std::ops::Range;
use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;
use ts2c_core::{PolicyCache, SquashedGaussian};
use ts2c_sim::driving::{self, DrivingConfig, RuleTeacher, Teacher};

use crate::cli::EnvKind;

/// Arguments of `ts2c eval`.
#[derive(Args)]
pub(crate) struct EvalArgs {
    /// Environment.
    #[arg(long, value_enum, default_value = "driving")]
    env: EnvKind,
    /// Built-in teacher (`rule-low`, `rule-medium`, `rule-high`).
    #[arg(long, conflicts_with = "policy", required_unless_present = "policy")]
    teacher: Option<String>,
    /// Policy checkpoint (safetensors, from `Sac::save_policy`), driven deterministically.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// Scene seeds, `START..END` (driving; default the held-out test seeds).
    #[arg(long, default_value = "100..150", value_parser = parse_seeds)]
    seeds: Range<u64>,
    /// Episode horizon in steps (driving default 1000, the test horizon).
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
    let summary = match args.env {
        EnvKind::Driving => eval_driving(args)?,
        EnvKind::Pendulum => eval_pendulum(args)?,
    };
    if args.json {
        println!("{summary}");
    } else {
        let pretty: serde_json::Value = serde_json::from_str(&summary)?;
        println!("{}", serde_json::to_string_pretty(&pretty)?);
    }
    Ok(())
}

fn load_policy(path: &std::path::Path) -> anyhow::Result<SquashedGaussian<f32>> {
    SquashedGaussian::load(path).with_context(|| format!("loading policy {}", path.display()))
}

fn eval_driving(args: &EvalArgs) -> anyhow::Result<String> {
    let mut cfg = DrivingConfig::test();
    if let Some(h) = args.horizon {
        cfg.horizon = h;
    }
    let summary = match (&args.teacher, &args.policy) {
        (Some(name), _) => {
            let teacher = RefCell::new(RuleTeacher::named(name)?);
            driving::evaluate(
                &cfg,
                args.seeds.clone(),
                |scene, _, a| teacher.borrow_mut().act(scene, a),
                || teacher.borrow_mut().reset(),
            )?
        }
        (None, Some(path)) => {
            let policy = load_policy(path)?;
            check_dims(&policy, driving::OBS_DIM, 2)?;
            let mut cache = PolicyCache::default();
            driving::evaluate(
                &cfg,
                args.seeds.clone(),
                |_, obs, a| policy.deterministic(obs, 1, &mut cache, a),
                || {},
            )?
        }
        (None, None) => bail!("give --teacher NAME or --policy FILE"),
    };
    Ok(serde_json::to_string(&summary)?)
}

fn eval_pendulum(args: &EvalArgs) -> anyhow::Result<String> {
    let Some(path) = &args.policy else {
        bail!("pendulum has no built-in teacher: give --policy FILE");
    };
    let policy = load_policy(path)?;
    check_dims(&policy, 3, 1)?;
    let episodes = (args.seeds.end - args.seeds.start) as usize;
    let mut env = ts2c_sim::Pendulum::new(episodes.min(64))?;
    let report = ts2c_sim::train::evaluate(&mut env, &policy, episodes, args.seeds.start)?;
    Ok(serde_json::to_string(&report)?)
}

fn check_dims(policy: &SquashedGaussian<f32>, obs: usize, act: usize) -> anyhow::Result<()> {
    if policy.obs_dim() != obs || policy.act_dim() != act {
        bail!(
            "policy is obs {} / act {}, this env needs obs {obs} / act {act}",
            policy.obs_dim(),
            policy.act_dim()
        );
    }
    Ok(())
}
