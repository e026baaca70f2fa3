//! `ts2c render`: a top-down GIF of one episode, or a PNG of its first frame;
//! with `--policy`, a shared-control episode (the student drives, the run's
//! teacher takes over when the rule says so) with the teacher's steps marked.

use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use ts2c_core::{PolicyCache, SquashedGaussian};
use ts2c_server::roles::arbiter::DecideQuery;
use ts2c_server::roles::checkpoint::RoleCheckpoint;
use ts2c_server::roles::task::is_policy_file;
use ts2c_server::run::{Task, TrainConfig, config_file};
use ts2c_sim::driving::{self, Control, DrivingConfig, RenderConfig, RuleTeacher, Teacher};

/// Arguments of `ts2c render`.
#[derive(Args)]
pub(crate) struct RenderArgs {
    /// Environment (only driving scenes render).
    #[arg(long, default_value = "driving", value_parser = crate::cli::parse_task)]
    env: Task,
    /// Scene seed.
    #[arg(long, default_value_t = 100)]
    seed: u64,
    /// Teacher: a built-in one that drives the episode alone (default `rule-low`), or with
    /// `--policy` the one that guards the student (default: the run's).
    #[arg(long)]
    teacher: Option<String>,
    /// The student's policy: the episode is shared control, the teacher taking over when
    /// the rule decides so, and the frames say who drove and why.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// A run directory whose config (teacher, rule, thresholds) and arbiter checkpoint (the
    /// trained Q-ensemble) decide the takeovers; needed by the value-based rules.
    #[arg(long)]
    run: Option<PathBuf>,
    /// The rule's kind instead of the run's (`ts2c`, `action`, `importance`, `egpo`), its
    /// settings at their defaults unless the run's rule is of that kind.
    #[arg(long)]
    rule: Option<String>,
    /// Output file: `.gif` for the episode, `.png` for its first frame.
    #[arg(long)]
    out: PathBuf,
    /// Leave the lidar beams out.
    #[arg(long)]
    no_lidar: bool,
    /// Keep every N-th step as a GIF frame.
    #[arg(long, default_value_t = 2)]
    every: usize,
}

pub(crate) fn run(args: &RenderArgs) -> anyhow::Result<()> {
    if args.env != Task::Driving {
        bail!("only the driving env renders");
    }
    let cfg = DrivingConfig::test();
    let render = RenderConfig {
        lidar: !args.no_lidar,
        every: args.every.max(1),
        ..RenderConfig::default()
    };
    let ext = args.out.extension().and_then(|e| e.to_str()).unwrap_or("");
    match ext {
        "gif" if args.policy.is_some() => shared(args, &cfg, &render)?,
        "gif" => {
            let mut teacher = RuleTeacher::named(args.teacher.as_deref().unwrap_or("rule-low"))?;
            let frames = driving::render_gif(&cfg, args.seed, &mut teacher, &render, &args.out)
                .with_context(|| format!("rendering {}", args.out.display()))?;
            eprintln!("wrote {} ({frames} frames)", args.out.display());
        }
        "png" => {
            driving::render_png(&cfg, args.seed, &render, &args.out)
                .with_context(|| format!("rendering {}", args.out.display()))?;
            eprintln!("wrote {}", args.out.display());
        }
        other => bail!("--out must end in .gif or .png, not {other:?}"),
    }
    Ok(())
}

/// The config that decides the takeovers: the run's (or the defaults with no
/// warmup), with `--teacher` and `--rule` applied.
fn shared_config(args: &RenderArgs) -> anyhow::Result<TrainConfig> {
    let mut table = match &args.run {
        Some(dir) => config_file::read_table(&dir.join("config.toml"))?,
        None => {
            let mut t = config_file::default_table()?;
            config_file::set_path(&mut t, "warmup_steps", toml::Value::Integer(0))?;
            t
        }
    };
    if let Some(t) = &args.teacher {
        config_file::set_path(&mut table, "teacher", toml::Value::String(t.clone()))?;
    }
    if let Some(kind) = &args.rule {
        let same = table
            .get("rule")
            .and_then(|r| r.get("kind"))
            .and_then(|k| k.as_str())
            == Some(kind.as_str());
        if !same {
            let mut rule = toml::Table::new();
            rule.insert("kind".into(), toml::Value::String(kind.clone()));
            table.insert("rule".into(), toml::Value::Table(rule));
        }
    }
    // The picture shows the teacher's own actions: deterministic, as at evaluation.
    config_file::set_path(
        &mut table,
        "teacher_stochastic",
        toml::Value::Boolean(false),
    )?;
    let cfg = config_file::from_table(table).context("the render's config")?;
    if cfg.task != Task::Driving {
        bail!("only the driving env renders");
    }
    Ok(cfg)
}

/// Records a shared-control episode of `--policy` under the run's arbiter.
fn shared(
    args: &RenderArgs,
    scene_cfg: &DrivingConfig,
    render: &RenderConfig,
) -> anyhow::Result<()> {
    let policy_path = args.policy.as_deref().unwrap_or(Path::new(""));
    let student = SquashedGaussian::<f32>::load(policy_path)
        .with_context(|| format!("loading the student policy {}", policy_path.display()))?;
    let cfg = shared_config(args)?;
    let mut arbiter = cfg.arbiter()?;
    match &args.run {
        Some(dir) => {
            let ckpt = dir.join("checkpoints").join("arbiter");
            arbiter
                .restore(&ckpt)
                .with_context(|| format!("restoring the arbiter from {}", ckpt.display()))?;
        }
        None if cfg.rule.needs_ensemble() => bail!(
            "the {} rule decides with the teacher's trained Q-ensemble: give --run DIR (a run \
             directory with checkpoints/arbiter/)",
            args.rule.as_deref().unwrap_or("ts2c")
        ),
        None => {}
    }
    let mut rule_teacher = if is_policy_file(&cfg.teacher) {
        None
    } else {
        let mut t = RuleTeacher::named(&cfg.teacher)?;
        t.reset();
        Some(t)
    };
    let mut cache = PolicyCache::default();
    let mut step = 0u64;
    let recording =
        driving::record_shared_episode(scene_cfg, args.seed, render, |scene, obs, action| {
            let mut proposal = [0.0f32; 2];
            student.deterministic(obs, 1, &mut cache, &mut proposal);
            let teacher_action = rule_teacher.as_mut().map(|t| {
                let mut a = vec![0.0f32; 2];
                t.act(scene, &mut a);
                a
            });
            let q = DecideQuery {
                batch: 1,
                obs: obs.to_vec(),
                student_action: proposal.to_vec(),
                episode_step: vec![step],
                teacher_action,
                env_steps: false,
                ..DecideQuery::default()
            };
            step += 1;
            let d = arbiter
                .decide(&q)?
                .pop()
                .context("the arbiter answered no decision")?;
            action.copy_from_slice(&d.action);
            Ok::<_, anyhow::Error>(if d.decision.takeover {
                Control::Teacher(words(&format!("{:?}", d.decision.branch)))
            } else {
                Control::Student
            })
        })?;
    let delay = (10 * render.every.max(1)).min(usize::from(u16::MAX)) as u16;
    driving::save_gif(&recording.frames, delay, &args.out)
        .with_context(|| format!("writing {}", args.out.display()))?;
    let last = &recording.last;
    let ending = if last.arrive_dest {
        "arrived"
    } else if last.out_of_road {
        "left the road"
    } else if last.truncated {
        "reached the horizon"
    } else {
        "crashed"
    };
    eprintln!(
        "wrote {} ({} frames): {} steps, the teacher ({}) drove {} of them under rule {}; {ending}",
        args.out.display(),
        recording.frames.len(),
        recording.steps,
        cfg.teacher,
        recording.teacher_steps,
        toml::to_string(&cfg.rule)
            .unwrap_or_default()
            .replace('\n', " ")
            .trim(),
    );
    Ok(())
}

/// `ValueGap` -> `VALUE GAP`: a branch's name for the frame's banner.
fn words(camel: &str) -> String {
    let mut out = String::new();
    for (i, c) in camel.chars().enumerate() {
        if i > 0 && c.is_ascii_uppercase() {
            out.push(' ');
        }
        out.push(c.to_ascii_uppercase());
    }
    out
}
