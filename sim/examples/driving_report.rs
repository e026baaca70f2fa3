//! Prints the driving benchmark and the rule teachers' test-seed scores as JSON lines.
//!
//! `cargo run --release -p ts2c-sim --example driving_report`

use ts2c_sim::driving::{self, DrivingConfig, TEST_SEEDS, teacher::TEACHER_NAMES};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let cfg = DrivingConfig::default();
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
