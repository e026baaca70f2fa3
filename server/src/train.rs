//! `ts2c train`: every role in this process (the embedded default).

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;
use ts2c_server::embedded::{self, TrainConfig};

/// Arguments of `ts2c train`.
#[derive(Args)]
pub(crate) struct TrainArgs {
    /// TOML config (any subset of the fields of `config.toml` in a run directory).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one field, e.g. `--set total_steps=5000 --set sac.batch_size=128`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
}

/// Sets `path` (dotted) in `table` to `value`, parsed as a TOML value or else taken as a string.
fn set_path(table: &mut toml::Table, path: &str, value: &str) -> anyhow::Result<()> {
    let parsed: toml::Value = format!("v = {value}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(value.to_string()));
    let mut keys: Vec<&str> = path.split('.').collect();
    let last = keys
        .pop()
        .filter(|k| !k.is_empty())
        .with_context(|| format!("empty key in {path:?}"))?;
    let mut cur = table;
    for k in keys {
        cur = cur
            .entry(k)
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .with_context(|| format!("{k} in {path:?} is not a table"))?;
    }
    cur.insert(last.to_string(), parsed);
    Ok(())
}

fn load(args: &TrainArgs) -> anyhow::Result<TrainConfig> {
    let mut table: toml::Table = match &args.config {
        Some(path) => std::fs::read_to_string(path)
            .with_context(|| format!("reading {}", path.display()))?
            .parse()
            .with_context(|| format!("parsing {}", path.display()))?,
        None => toml::Table::try_from(TrainConfig::default()).context("default config")?,
    };
    for o in &args.overrides {
        let Some((k, v)) = o.split_once('=') else {
            bail!("--set expects KEY=VALUE, got {o:?}");
        };
        set_path(&mut table, k.trim(), v.trim())?;
    }
    let cfg: TrainConfig = toml::Value::Table(table)
        .try_into()
        .context("config fields")?;
    Ok(cfg)
}

pub(crate) fn run(args: &TrainArgs) -> anyhow::Result<()> {
    let cfg = load(args)?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the runtime")?;
    let report = rt.block_on(async {
        let run = embedded::train(&cfg, |line| eprintln!("[ts2c train] {line}"));
        tokio::select! {
            r = run => r.context("training"),
            _ = tokio::signal::ctrl_c() => bail!("interrupted; the run directory holds what was written so far"),
        }
    })?;
    println!("{}", serde_json::to_string(&report)?);
    eprintln!(
        "[ts2c train] report: {}",
        report.dir.join("report.md").display()
    );
    Ok(())
}
