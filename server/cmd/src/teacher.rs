//! `ts2c teacher serve`: an external teacher process that dials into an arbiter;
//! `ts2c teacher inspect`: how spread a policy teacher is, as EGPO's switch
//! sees it; `ts2c teacher values`: how well a run's Q-ensemble knows its
//! teacher; `ts2c teacher train` lives in `teacher_train.rs`.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Subcommand};
use ts2c_client::ExternalTeacher;
use ts2c_core::{PolicyCache, SquashedGaussian};

use crate::out::say;

/// Arguments of `ts2c teacher`.
#[derive(Args)]
pub(crate) struct TeacherArgs {
    #[command(subcommand)]
    command: TeacherCommand,
}

#[derive(Subcommand)]
enum TeacherCommand {
    /// Answer the arbiter's states until interrupted, reconnecting with backoff.
    Serve(ServeArgs),
    /// Train a teacher with PPO, keeping a scored policy checkpoint every `--save-every` steps.
    Train(crate::teacher_train::TrainTeacherArgs),
    /// Drive held-out episodes with a policy teacher and report how spread its Gaussian is
    /// on the states it visits, and how often EGPO's switch would take over even its own
    /// mean action there.
    Inspect(InspectArgs),
    /// How well a finished driving run's Q-ensemble knows its teacher (its values against
    /// the returns on held-out episodes the teacher drives) and what the TS2C rule makes of
    /// it (branches, and where in the episode takeovers and costs fall, with the student
    /// driving): the analysis of a takeover rate.
    Values(ValuesArgs),
}

#[derive(Args)]
struct ValuesArgs {
    /// A finished run's directory (its `config.toml`, `checkpoints/arbiter/` and
    /// `checkpoints/policy.safetensors`; with `checkpoints/learner/`'s replay, where
    /// its training takeovers fell too).
    #[arg(long)]
    run: PathBuf,
    /// The student's policy instead of the run's final one.
    #[arg(long)]
    policy: Option<PathBuf>,
    /// Seeds, `START..END`, one episode of each kind each (default: the first 10 held-out seeds).
    #[arg(long, value_parser = crate::eval::parse_seeds)]
    seeds: Option<std::ops::Range<u64>>,
    /// Episode horizon in steps (default 1000, the test horizon).
    #[arg(long)]
    horizon: Option<u32>,
    /// Seed of the student's sampled proposals.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct InspectArgs {
    /// Policy checkpoint (safetensors).
    #[arg(long)]
    policy: PathBuf,
    /// Task: `driving` or `pendulum`.
    #[arg(long, default_value = "driving", value_parser = crate::cli::parse_task)]
    env: ts2c_server::run::Task,
    /// Seeds, `START..END`, one episode each (default: the first 10 held-out test seeds).
    #[arg(long, value_parser = crate::eval::parse_seeds)]
    seeds: Option<std::ops::Range<u64>>,
    /// Episode horizon in steps (driving; default 1000, the test horizon).
    #[arg(long)]
    horizon: Option<u32>,
    /// EGPO's free level: its switch takes over below density `1 - free_level`.
    #[arg(long, default_value_t = 0.95)]
    free_level: f64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ServeArgs {
    /// Policy checkpoint (safetensors) that answers, deterministically.
    #[arg(long, required_unless_present = "teacher")]
    policy: Option<PathBuf>,
    /// Built-in teacher that works from observations (`pendulum-rule`, `pendulum-mediocre`).
    /// Driving rule teachers read the scene and run with the environment instead.
    #[arg(long, conflicts_with = "policy")]
    teacher: Option<String>,
    /// The arbiter's gRPC address.
    #[arg(long, default_value = "http://127.0.0.1:50051")]
    arbiter: String,
    /// Name the teacher introduces itself with.
    #[arg(long, default_value = "ts2c-teacher")]
    name: String,
}

/// Answers `[batch, obs_dim]` observations with `[batch, act_dim]` actions.
type ActFn = Box<dyn FnMut(&[f32], usize, usize) -> Vec<f32> + Send>;

pub(crate) fn run(args: &TeacherArgs) -> anyhow::Result<()> {
    match &args.command {
        TeacherCommand::Serve(args) => serve(args),
        TeacherCommand::Train(args) => crate::teacher_train::run(args),
        TeacherCommand::Inspect(args) => inspect(args),
        TeacherCommand::Values(args) => values(args),
    }
}

fn serve(args: &ServeArgs) -> anyhow::Result<()> {
    let mut act: ActFn = match (&args.policy, &args.teacher) {
        (Some(path), _) => {
            let policy: SquashedGaussian<f32> = SquashedGaussian::load(path)
                .with_context(|| format!("loading policy {}", path.display()))?;
            let mut cache = PolicyCache::default();
            Box::new(move |obs, batch, obs_dim| {
                let mut out = vec![0.0; batch * policy.act_dim()];
                if obs_dim == policy.obs_dim() {
                    policy.deterministic(obs, batch, &mut cache, &mut out);
                } else {
                    // Wrong-sized states: answer nothing usable; the arbiter counts it and falls back.
                    out.clear();
                }
                out
            })
        }
        (None, Some(name)) => {
            let Some(ts2c_server::roles::task::HostedTeacher::Pendulum(teacher)) =
                ts2c_server::run::Task::Pendulum.hosted_teacher(
                    name,
                    false,
                    ts2c_server::run::Task::Pendulum.native_dims()?,
                )?
            else {
                anyhow::bail!("{name:?} cannot answer from observations");
            };
            Box::new(move |obs, batch, obs_dim| {
                let mut out = vec![0.0; batch];
                if obs_dim == 3 {
                    teacher.act(obs, batch, &mut out);
                } else {
                    out.clear();
                }
                out
            })
        }
        (None, None) => anyhow::bail!("give --policy FILE or --teacher NAME"),
    };
    crate::cli::runtime()?.block_on(async {
        let mut teacher = ExternalTeacher::new(&args.name, move |o: &[f32], b: usize, d: usize| {
            act(o, b, d)
        });
        eprintln!("[ts2c teacher] serving {} as {:?}", args.arbiter, args.name);
        teacher
            .run(&args.arbiter, crate::cli::shutdown_signal())
            .await;
    });
    Ok(())
}

fn inspect(args: &InspectArgs) -> anyhow::Result<()> {
    if !(0.0..1.0).contains(&args.free_level) {
        anyhow::bail!("--free-level {} is not in [0, 1)", args.free_level);
    }
    let policy = SquashedGaussian::<f32>::load(&args.policy)
        .with_context(|| format!("loading policy {}", args.policy.display()))?;
    let seeds = args
        .seeds
        .clone()
        .unwrap_or_else(|| ts2c_server::run::evaluate::test_seeds(args.env, 10));
    let spread = ts2c_server::run::evaluate::inspect_teacher(
        args.env,
        &policy,
        seeds,
        args.horizon,
        args.free_level,
    )?;
    print_json(&spread, args.json)
}

fn values(args: &ValuesArgs) -> anyhow::Result<()> {
    use ts2c_server::roles::checkpoint::RoleCheckpoint;
    let config_path = args.run.join("config.toml");
    let cfg = ts2c_server::run::config_file::from_table(ts2c_server::run::config_file::read_table(
        &config_path,
    )?)
    .with_context(|| format!("reading {}", config_path.display()))?;
    let mut arbiter = cfg.arbiter()?;
    let ckpt = args.run.join("checkpoints").join("arbiter");
    let shared = std::fs::read_to_string(args.run.join(ts2c_server::experiment::SHARED_FROM));
    if let (false, Ok(from)) = (ckpt.exists(), shared) {
        anyhow::bail!(
            "{} holds the outputs of another experiment's run, without its checkpoints: give \
             --run {}",
            args.run.display(),
            from.trim()
        );
    }
    arbiter
        .restore(&ckpt)
        .with_context(|| format!("restoring the arbiter from {}", ckpt.display()))?;
    let policy_path = args
        .policy
        .clone()
        .unwrap_or_else(|| args.run.join("checkpoints").join("policy.safetensors"));
    let student = SquashedGaussian::<f32>::load(&policy_path)
        .with_context(|| format!("loading the student policy {}", policy_path.display()))?;
    let seeds = args
        .seeds
        .clone()
        .unwrap_or_else(|| ts2c_server::run::evaluate::test_seeds(cfg.task, 10));
    let mut check = ts2c_server::run::value_check::check_values(
        &cfg,
        &mut arbiter,
        &student,
        seeds,
        args.horizon,
        args.seed,
    )?;
    let replay_path = args
        .run
        .join("checkpoints")
        .join("learner")
        .join(ts2c_server::roles::learner::Learner::STORE_FILE);
    if replay_path.exists() {
        let replay = ts2c_core::ReplayStore::<f32>::load(&replay_path, cfg.replay_capacity)
            .with_context(|| format!("reading the run's replay {}", replay_path.display()))?;
        check.training = Some(ts2c_server::run::value_check::training_takeovers(
            &replay,
            cfg.warmup_steps,
            ts2c_sim::driving::obs::EGO_SPEED,
        )?);
    }
    print_json(&check, args.json)
}

/// An inspection's report on stdout: one line with `--json`, indented otherwise.
fn print_json(report: &impl serde::Serialize, one_line: bool) -> anyhow::Result<()> {
    let text = if one_line {
        serde_json::to_string(report)?
    } else {
        serde_json::to_string_pretty(report)?
    };
    say!("{text}");
    Ok(())
}
