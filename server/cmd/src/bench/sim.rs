//! `ts2c bench sim`: driving env steps per second on one core, and reset time.

use std::time::Duration;

use super::Figure;

/// Driving scenes: one env, default traffic, 259-d observation, random actions, resets included.
pub(crate) fn run(budget: Duration) -> anyhow::Result<Vec<Figure>> {
    let cfg = ts2c_sim::driving::DrivingConfig::default();
    // Size the run from a short probe so it lasts about `budget`.
    let probe = ts2c_sim::driving::bench(&cfg, 2_000, 10, 0)?;
    let steps = ((probe.driving_steps_per_s * budget.as_secs_f64()) as usize).max(10_000);
    let report = ts2c_sim::driving::bench(&cfg, steps, 500, 1)?;
    Ok(vec![
        Figure {
            bench: "driving_steps_per_s".into(),
            value: report.driving_steps_per_s,
            unit: "steps/s",
            threads: 1,
        },
        Figure {
            bench: "driving_reset_ms".into(),
            value: report.driving_reset_ms,
            unit: "ms",
            threads: 1,
        },
    ])
}
