//! Writes a GIF of one episode and a PNG of its first frame.
//!
//! `cargo run --release -p ts2c-sim --example driving_render -- SEED TEACHER OUT.gif [FRAME...]`
//! (each FRAME index is also saved as `OUT-FRAME.png`)

use std::path::PathBuf;

use ts2c_sim::driving::render::{record_episode, save_png};
use ts2c_sim::driving::{DrivingConfig, RenderConfig, RuleTeacher, render_gif, render_png};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let seed: u64 = args.get(1).map_or(Ok(100), |s| s.parse())?;
    let name = args.get(2).map_or("rule-low", String::as_str);
    let out = PathBuf::from(args.get(3).map_or("episode.gif", String::as_str));
    let cfg = DrivingConfig::default();
    let render = RenderConfig::default();
    let mut teacher = RuleTeacher::named(name)?;
    let n = render_gif(&cfg, seed, &mut teacher, &render, &out)?;
    render_png(&cfg, seed, &render, &out.with_extension("png"))?;
    println!("{n} frames to {}", out.display());
    if args.len() > 4 {
        let frames = record_episode(&cfg, seed, &mut RuleTeacher::named(name)?, &render)?;
        for k in &args[4..] {
            let k: usize = k.parse()?;
            if let Some(f) = frames.get(k) {
                save_png(f, &out.with_extension(format!("{k}.png")))?;
            }
        }
    }
    Ok(())
}
