//! `ts2c render`: a top-down GIF of one episode, or a PNG of its first frame.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;
use ts2c_server::run::Task;
use ts2c_sim::driving::{self, DrivingConfig, RenderConfig, RuleTeacher};

/// Arguments of `ts2c render`.
#[derive(Args)]
pub(crate) struct RenderArgs {
    /// Environment (only driving scenes render).
    #[arg(long, default_value = "driving", value_parser = crate::cli::parse_task)]
    env: Task,
    /// Scene seed.
    #[arg(long, default_value_t = 100)]
    seed: u64,
    /// Built-in teacher that drives the episode.
    #[arg(long, default_value = "rule-low")]
    teacher: String,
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
        "gif" => {
            let mut teacher = RuleTeacher::named(&args.teacher)?;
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
