//! `ts2c teacher train`: trains a teacher policy with PPO and keeps a policy
//! checkpoint every `--save-every` steps with its test score, so teachers of
//! several levels of skill can be picked from one run (the paper saves its
//! PPO teachers along one training run). Stops and resumes: the run's state is
//! saved with every checkpoint, and a run directory continues where it stopped.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use ts2c_core::ppo::PpoConfig;
use ts2c_server::run::Task;
use ts2c_server::run::evaluate::{Actor, evaluate};
use ts2c_sim::BatchedEnv;
use ts2c_sim::driving::{DrivingConfig, DrivingEnv};
use ts2c_sim::train_ppo::PpoRun;

/// Arguments of `ts2c teacher train`.
#[derive(Args)]
pub(crate) struct TrainTeacherArgs {
    /// Task: `driving` or `pendulum`.
    #[arg(long, default_value = "driving", value_parser = crate::cli::parse_task)]
    env: Task,
    /// Environment steps in total (all envs).
    #[arg(long, default_value_t = 2_000_000)]
    steps: u64,
    /// Keep a policy checkpoint and score it every this many steps.
    #[arg(long, default_value_t = 100_000)]
    save_every: u64,
    /// Envs stepped together.
    #[arg(long, default_value_t = 8)]
    num_envs: usize,
    /// PPO settings (TOML of `PpoConfig`); without: Stable-Baselines3's defaults
    /// with `n_steps` 256 per env (8 envs make rollouts of 2048) and rewards
    /// normalised (rl-zoo's `VecNormalize`).
    #[arg(long)]
    ppo: Option<PathBuf>,
    /// Seed of nets, noise and episodes.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run directory: `run.safetensors` (to resume), `policy-<steps>.safetensors`,
    /// `scores.csv` and `config.toml`.
    #[arg(long)]
    out: PathBuf,
}

/// What the run directory's `config.toml` records; a resumed run must match it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct TeacherRunConfig {
    env: String,
    num_envs: usize,
    seed: u64,
    ppo: PpoConfig,
}

/// The header of `scores.csv`.
const SCORES_HEADER: &str = "steps,test_reward,test_success,test_cost,test_crash_rate,test_out_of_road_rate,train_return,train_cost,wall_s";

fn env_for(task: Task, n: usize) -> anyhow::Result<Box<dyn BatchedEnv>> {
    Ok(match task {
        Task::Driving => Box::new(DrivingEnv::new(n, DrivingConfig::training())?),
        Task::Pendulum => Box::new(ts2c_sim::Pendulum::new(n)?),
    })
}

fn ppo_config(path: Option<&Path>) -> anyhow::Result<PpoConfig> {
    let Some(path) = path else {
        return Ok(PpoConfig {
            n_steps: 256,
            normalize_reward: true,
            ..PpoConfig::default()
        });
    };
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let cfg: PpoConfig =
        toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    cfg.validate()?;
    Ok(cfg)
}

/// Writes `config.toml`, or checks that the one there matches.
fn pin_config(dir: &Path, cfg: &TeacherRunConfig) -> anyhow::Result<()> {
    let path = dir.join("config.toml");
    if path.exists() {
        let text = std::fs::read_to_string(&path)?;
        let old: TeacherRunConfig =
            toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        anyhow::ensure!(
            &old == cfg,
            "{} holds a run with another config; use another --out or the same settings\nthere: {old:?}\nnow:   {cfg:?}",
            dir.display()
        );
        return Ok(());
    }
    std::fs::write(&path, toml::to_string_pretty(cfg)?)?;
    Ok(())
}

pub(crate) fn run(args: &TrainTeacherArgs) -> anyhow::Result<()> {
    anyhow::ensure!(
        args.save_every > 0 && args.num_envs > 0,
        "--save-every and --num-envs must be positive"
    );
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let ppo = ppo_config(args.ppo.as_deref())?;
    let cfg = TeacherRunConfig {
        env: args.env.to_string(),
        num_envs: args.num_envs,
        seed: args.seed,
        ppo: ppo.clone(),
    };
    pin_config(&args.out, &cfg)?;
    let mut env = env_for(args.env, args.num_envs)?;
    let state = args.out.join("run.safetensors");
    let mut run = if state.exists() {
        let run = PpoRun::load(env.as_mut(), ppo, &state)
            .with_context(|| format!("resuming {}", state.display()))?;
        eprintln!("[ts2c teacher] resuming at step {}", run.steps());
        run
    } else {
        PpoRun::new(env.as_mut(), ppo, args.seed)?
    };
    let scores_path = args.out.join("scores.csv");
    let mut scores = open_scores(&scores_path)?;
    let start = Instant::now();
    let mut next_save = (run.steps() / args.save_every + 1) * args.save_every;
    while run.steps() < args.steps {
        let stats = run.rollout_and_update(env.as_mut())?;
        if stats.steps >= next_save || stats.steps >= args.steps {
            next_save = (stats.steps / args.save_every + 1) * args.save_every;
            let policy = run.policy()?;
            let name = format!("policy-{:09}.safetensors", stats.steps);
            policy.save(&args.out.join(&name))?;
            let s = evaluate(
                args.env,
                &Actor::Policy(&policy),
                args.env.test_seeds(),
                None,
            )?;
            let line = format!(
                "{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.1}",
                stats.steps,
                s.mean_reward,
                s.success_rate,
                s.mean_cost,
                s.crash_rate,
                s.out_of_road_rate,
                stats.train_return,
                stats.train_cost,
                start.elapsed().as_secs_f64()
            );
            writeln!(scores, "{line}").and_then(|()| scores.flush())?;
            // The resume state last: a stop between the two repeats a score row, never loses one.
            run.save(&state)?;
            eprintln!(
                "[ts2c teacher] step {}  test reward {:.1} success {:.2} cost {:.2}  train return {:.1}  {:.0}s",
                stats.steps,
                s.mean_reward,
                s.success_rate,
                s.mean_cost,
                stats.train_return,
                start.elapsed().as_secs_f64()
            );
        }
    }
    Ok(())
}

fn open_scores(path: &Path) -> anyhow::Result<std::fs::File> {
    if path.exists() {
        let text = std::fs::read_to_string(path)?;
        anyhow::ensure!(
            text.lines().next() == Some(SCORES_HEADER),
            "{} is not a scores.csv of this version",
            path.display()
        );
        return Ok(std::fs::OpenOptions::new().append(true).open(path)?);
    }
    let mut f = std::fs::File::create(path)?;
    writeln!(f, "{SCORES_HEADER}")?;
    Ok(f)
}
