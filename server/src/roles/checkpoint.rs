//! The checkpoint shape the arbiter and the learner share: a directory with
//! the role's nets, optimisers, RNG and counters in `<role>.safetensors` (the
//! counters as one JSON entry) and its transition store beside it.

use std::path::Path;

use ts2c_core::{Checkpoint, ReplayStore};

use crate::error::{Result, ServiceError};

/// A role whose whole state is saved to, and restored from, one directory.
pub trait RoleCheckpoint {
    /// `<role>.safetensors`: its presence marks a checkpoint.
    const STATE_FILE: &'static str;
    /// The transition store's file beside it.
    const STORE_FILE: &'static str;

    /// Writes the role's state into `dir`.
    ///
    /// # Errors
    /// [`ServiceError::Io`] or [`ServiceError::Core`] when a file cannot be written.
    fn save(&self, dir: &Path) -> Result<()>;

    /// Restores what [`RoleCheckpoint::save`] wrote into a role of the same config.
    ///
    /// # Errors
    /// [`ServiceError::Core`] when the files are missing, malformed or of another shape.
    fn restore(&mut self, dir: &Path) -> Result<()>;

    /// Restores from `dir` when a checkpoint is there; returns whether one was.
    ///
    /// # Errors
    /// As [`RoleCheckpoint::restore`], when a checkpoint is there but cannot be read.
    fn restore_if_present(&mut self, dir: &Path) -> Result<bool> {
        if !dir.join(Self::STATE_FILE).exists() {
            return Ok(false);
        }
        self.restore(dir).map(|()| true)
    }
}

/// Meta key under which a role's counters are stored (JSON).
const COUNTERS_KEY: &str = "counters";

/// Writes `state` (with `counters` as JSON) and `store` into `dir`.
pub(crate) fn write(
    dir: &Path,
    state_file: &str,
    store_file: &str,
    mut state: Checkpoint,
    counters: &impl serde::Serialize,
    store: &ReplayStore<f32>,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| ServiceError::io(dir, e))?;
    let json = serde_json::to_string(counters)
        .map_err(|e| ServiceError::Internal(format!("counters to JSON: {e}")))?;
    state.set_meta(COUNTERS_KEY, json);
    state.save(&dir.join(state_file))?;
    store.save(&dir.join(store_file))?;
    Ok(())
}

/// Reads back what [`write`] wrote: the state, the counters, and the store (of `capacity`).
pub(crate) fn read<C: serde::de::DeserializeOwned>(
    dir: &Path,
    state_file: &str,
    store_file: &str,
    capacity: usize,
) -> Result<(Checkpoint, C, ReplayStore<f32>)> {
    let path = dir.join(state_file);
    let state = Checkpoint::load(&path)?;
    let json: String = state.meta(COUNTERS_KEY)?;
    let counters = serde_json::from_str(&json).map_err(|e| {
        ServiceError::Core(ts2c_core::Error::Format(format!(
            "{}: counters: {e}",
            path.display()
        )))
    })?;
    let store = ReplayStore::load(&dir.join(store_file), capacity)?;
    Ok((state, counters, store))
}
