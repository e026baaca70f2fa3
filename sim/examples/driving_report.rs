//! Prints the driving benchmark and the rule teachers' test-seed scores as JSON lines;
//! with `--per-seed TEACHER`, one line per test seed for that teacher instead.
//!
//! `cargo run --release -p ts2c-sim --example driving_report [-- --per-seed rule-high]`

use ts2c_sim::driving::{self, DrivingConfig, TEST_SEEDS, teacher::TEACHER_NAMES};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cfg = DrivingConfig::default();
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("--per-seed") {
        let name = args.get(2).map_or("rule-high", String::as_str);
        for seed in TEST_SEEDS {
            let s = driving::evaluate_teacher(&cfg, seed..seed + 1, name)?;
            let scene = driving::DrivingEnv::build_scene(&cfg, seed)?;
            println!(
                "seed {seed} lanes {} route {:.0} agents {} reward {:.1} success {} cost {} len {} completion {:.2}",
                scene.map.lanes,
                scene.map.route_length(),
                scene.agents.len(),
                s.mean_reward,
                s.success_rate,
                s.mean_cost,
                s.mean_length,
                s.mean_route_completion
            );
        }
        return Ok(());
    }
    let report = driving::bench(&cfg, 20_000, 200, 0)?;
    println!("{}", serde_json::to_string(&report)?);
    for name in TEACHER_NAMES {
        let t = std::time::Instant::now();
        let s = driving::evaluate_teacher(&cfg, TEST_SEEDS, name)?;
        println!(
            "{{\"teacher\": \"{name}\", \"secs\": {:.1}, \"summary\": {}}}",
            t.elapsed().as_secs_f64(),
            serde_json::to_string(&s)?
        );
    }
    Ok(())
}
