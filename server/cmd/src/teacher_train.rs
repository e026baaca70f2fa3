//! `ts2c teacher train`: trains a teacher policy with PPO and keeps a policy
//! checkpoint every `--save-every` steps with its test score, so teachers of
//! several levels of skill can be picked from one run (the paper saves its
//! PPO teachers along one training run). Stops and resumes: the run's state is
//! saved with every checkpoint, and a run directory continues where it stopped.
//! With `--algo bc` it clones a built-in teacher from `--steps` steps of its
//! demonstrations instead (the paper's BC-trained teacher).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use clap::Args;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ts2c_core::SquashedGaussian;
use ts2c_core::bc::{Bc, BcConfig};
use ts2c_core::ppo::PpoConfig;
use ts2c_server::run::baseline;
use ts2c_server::run::evaluate::{Actor, evaluate};
use ts2c_server::run::{Task, TrainConfig};
use ts2c_sim::BatchedEnv;
use ts2c_sim::driving::EvalSummary;
use ts2c_sim::driving::{DrivingConfig, DrivingEnv};
use ts2c_sim::train_ppo::PpoRun;

/// Arguments of `ts2c teacher train`.
#[derive(Args)]
pub(crate) struct TrainTeacherArgs {
    /// Task: `driving` or `pendulum`.
    #[arg(long, default_value = "driving", value_parser = crate::cli::parse_task)]
    env: Task,
    /// `ppo`, `sac` (plain SAC for `--steps`, one checkpoint at the end), or
    /// `bc` (behaviour cloning of `--demonstrator`).
    #[arg(long, default_value = "ppo")]
    algo: String,
    /// The built-in teacher whose demonstrations `bc` clones.
    #[arg(long, default_value = "rule-medium")]
    demonstrator: String,
    /// Std of the noise on the demonstrator's executed actions (the labels stay
    /// clean; DART, Laskey et al. 2017: the clone sees states off the teacher's path).
    #[arg(long, default_value_t = 0.2)]
    noise: f64,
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
    /// with `n_steps` 256 per env (8 envs make rollouts of 2048).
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
    #[serde(default = "ppo_name")]
    algo: String,
    num_envs: usize,
    seed: u64,
    ppo: PpoConfig,
    #[serde(default)]
    bc: Option<BcRun>,
}

fn ppo_name() -> String {
    "ppo".into()
}

/// What a BC run clones and how.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
struct BcRun {
    demonstrator: String,
    noise: f64,
    steps: u64,
    bc: BcConfig,
}

/// The header of `scores.csv`.
const SCORES_HEADER: &str = "steps,test_reward,test_success,test_cost,test_crash_rate,test_out_of_road_rate,train_return,train_cost,wall_s";

fn env_for(task: Task, n: usize) -> anyhow::Result<Box<dyn BatchedEnv>> {
    Ok(match task {
        Task::Driving => Box::new(DrivingEnv::new(n, DrivingConfig::training())?),
        Task::Pendulum => Box::new(ts2c_sim::Pendulum::new(n)?),
        Task::Remote => return Err(task.not_native().into()),
    })
}

fn ppo_config(path: Option<&Path>) -> anyhow::Result<PpoConfig> {
    let Some(path) = path else {
        return Ok(PpoConfig {
            n_steps: 256,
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
    let bc = (args.algo == "bc").then(|| BcRun {
        demonstrator: args.demonstrator.clone(),
        noise: args.noise,
        steps: args.steps,
        bc: BcConfig::default(),
    });
    anyhow::ensure!(
        ["ppo", "sac", "bc"].contains(&args.algo.as_str()),
        "--algo {:?}: ppo, sac or bc",
        args.algo
    );
    let cfg = TeacherRunConfig {
        env: args.env.to_string(),
        algo: args.algo.clone(),
        num_envs: args.num_envs,
        seed: args.seed,
        ppo: ppo.clone(),
        bc,
    };
    pin_config(&args.out, &cfg)?;
    if let Some(bc) = &cfg.bc {
        return train_bc(args, bc);
    }
    if args.algo == "sac" {
        return train_sac_teacher(args);
    }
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
            let row = TrainedRow {
                steps: stats.steps,
                train_return: stats.train_return,
                train_cost: stats.train_cost,
                wall_s: start.elapsed().as_secs_f64(),
            };
            let s = keep_and_score(args, &run.policy()?, &row, &mut scores)?;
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

/// What a `scores.csv` row records besides the test score.
struct TrainedRow {
    steps: u64,
    /// Mean training return (BC: the final minibatch log-likelihood).
    train_return: f64,
    train_cost: f64,
    wall_s: f64,
}

/// Saves `policy` as `policy-<steps>.safetensors`, scores it on the task's
/// test seeds and appends the row to `scores` (flushed).
fn keep_and_score(
    args: &TrainTeacherArgs,
    policy: &SquashedGaussian<f32>,
    row: &TrainedRow,
    scores: &mut std::fs::File,
) -> anyhow::Result<EvalSummary> {
    policy.save(
        &args
            .out
            .join(format!("policy-{:09}.safetensors", row.steps)),
    )?;
    let s = evaluate(
        args.env,
        &Actor::Policy(policy),
        args.env.test_seeds(),
        None,
    )?;
    writeln!(
        scores,
        "{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.3},{:.1}",
        row.steps,
        s.mean_reward,
        s.success_rate,
        s.mean_cost,
        s.crash_rate,
        s.out_of_road_rate,
        row.train_return,
        row.train_cost,
        row.wall_s
    )
    .and_then(|()| scores.flush())?;
    Ok(s)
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

/// Clones the demonstrator from `bc.steps` steps of its demonstrations,
/// shuffled minibatches for `bc.bc.epochs` passes, and scores the clone.
fn train_bc(args: &TrainTeacherArgs, bc: &BcRun) -> anyhow::Result<()> {
    let start = Instant::now();
    let (od, ad) = args.env.native_dims()?;
    let demonstrator = TrainConfig {
        task: args.env,
        teacher: bc.demonstrator.clone(),
        num_envs: args.num_envs,
        seed: args.seed,
        total_steps: bc.steps,
        eval_every: bc.steps,
        ..TrainConfig::default()
    };
    let (obs, actions) = baseline::demonstrations(&demonstrator, bc.noise)?;
    let rows = actions.len() / ad;
    let mut learner: Bc<f32> = Bc::new(od, ad, bc.bc.clone(), args.seed)?;
    let mut shuffle = ChaCha8Rng::seed_from_u64(args.seed ^ 0xbc);
    let (_, nll) = baseline::fit(&mut learner, &obs, &actions, &mut shuffle)?;
    let row = TrainedRow {
        steps: bc.steps,
        train_return: -nll,
        train_cost: 0.0,
        wall_s: start.elapsed().as_secs_f64(),
    };
    let mut scores = open_scores(&args.out.join("scores.csv"))?;
    let s = keep_and_score(args, &learner.actor, &row, &mut scores)?;
    eprintln!(
        "[ts2c teacher] bc of {} on {rows} demonstrated steps: final nll {nll:.3}; test reward {:.1} success {:.2} cost {:.2}",
        bc.demonstrator, s.mean_reward, s.success_rate, s.mean_cost
    );
    Ok(())
}

/// Plain SAC for `--steps` steps (the learning core's loop, `ts2c_sim::train`,
/// Pendulum's settings: lr 1e-3), one checkpoint at the end, scored.
fn train_sac_teacher(args: &TrainTeacherArgs) -> anyhow::Result<()> {
    let start = Instant::now();
    let cfg = ts2c_sim::train::SacRunConfig {
        sac: ts2c_core::SacConfig {
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            alpha_lr: 1e-3,
            intervention_penalty: 0.0,
            ..ts2c_core::SacConfig::default()
        },
        total_steps: usize::try_from(args.steps)?,
        eval_episodes: 1,
        seed: args.seed,
        ..ts2c_sim::train::SacRunConfig::default()
    };
    let mut env = env_for(args.env, args.num_envs)?;
    let mut eval_env = env_for(args.env, 1)?;
    let (report, sac) = ts2c_sim::train::train_sac(env.as_mut(), eval_env.as_mut(), &cfg)?;
    let row = TrainedRow {
        steps: args.steps,
        train_return: report.last_train_return,
        train_cost: 0.0,
        wall_s: start.elapsed().as_secs_f64(),
    };
    let mut scores = open_scores(&args.out.join("scores.csv"))?;
    let s = keep_and_score(args, &sac.actor, &row, &mut scores)?;
    eprintln!(
        "[ts2c teacher] sac for {} steps: test reward {:.1} success {:.2} cost {:.2}",
        args.steps, s.mean_reward, s.success_rate, s.mean_cost
    );
    Ok(())
}
