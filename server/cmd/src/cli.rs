//! Arguments and helpers shared by several subcommands.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;
use ts2c_server::run::{TrainConfig, config_file};

/// Parses a task name (`driving`, `pendulum`) for `--env`.
pub(crate) fn parse_task(s: &str) -> Result<ts2c_server::run::Task, String> {
    s.parse()
        .map_err(|e: ts2c_server::ServiceError| e.to_string())
}

/// The run config of `train` and of every role: a TOML file plus overrides.
#[derive(Args)]
pub(crate) struct ConfigArgs {
    /// TOML config (any subset of the fields of `config.toml` in a run directory;
    /// examples in deploy/configs/).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one field, e.g. `--set total_steps=5000 --set sac.batch_size=128`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
}

impl ConfigArgs {
    /// The config file (or the defaults) with the overrides applied, checked.
    pub(crate) fn load(&self) -> anyhow::Result<TrainConfig> {
        let mut table = match &self.config {
            Some(path) => config_file::read_table(path)?,
            None => config_file::default_table()?,
        };
        for o in &self.overrides {
            let Some((k, v)) = o.split_once('=') else {
                bail!("--set expects KEY=VALUE, got {o:?}");
            };
            config_file::set_path(&mut table, k.trim(), config_file::parse_value(v.trim()))?;
        }
        config_file::from_table(table).context("config")
    }
}

/// Resolves on SIGINT (Ctrl-C) or SIGTERM, so roles can checkpoint and stop cleanly.
pub(crate) async fn shutdown_signal() {
    #[cfg(unix)]
    let terminate = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(e) => {
                tracing::warn!(error = %e, "cannot listen for SIGTERM");
                std::future::pending::<()>().await;
            }
        }
    };
    #[cfg(not(unix))]
    let terminate = std::future::pending::<()>();
    tokio::select! {
        _ = tokio::signal::ctrl_c() => tracing::info!("SIGINT: stopping"),
        () = terminate => tracing::info!("SIGTERM: stopping"),
    }
}

/// The runtime every long-running subcommand uses (two cores: two worker threads).
pub(crate) fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the runtime")
}
