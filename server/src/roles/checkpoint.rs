//! The checkpoint shape the arbiter and the learner share: a directory with
//! the role's nets, optimisers, RNG and counters in `<role>.safetensors` (the
//! counters as one JSON entry) and its transition store beside it.
//!
//! Crash consistency: both files are written under `.new` names and synced,
//! then `checkpoint.json` (each file's length and CRC-32) replaces the last
//! one atomically, then the files take their names. The manifest is the
//! commit point: a crash before it leaves the last checkpoint as it was (the
//! `.new` files do not match it and are removed on load), a crash after it is
//! rolled forward on load (the `.new` files match it and take their names).
//! A file that matches no manifest is damaged and refused, never loaded.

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
        if !present(dir, Self::STATE_FILE) {
            return Ok(false);
        }
        self.restore(dir).map(|()| true)
    }
}

/// Meta key under which a role's counters are stored (JSON).
const COUNTERS_KEY: &str = "counters";

/// The manifest of a checkpoint directory: the commit point of a save.
pub const MANIFEST_FILE: &str = "checkpoint.json";

/// Suffix of a file written but not yet committed.
const STAGED: &str = "new";

/// A file of a checkpoint as its manifest describes it.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
struct FileSum {
    name: String,
    bytes: u64,
    crc32: u32,
}

/// The files of one checkpoint.
#[derive(Debug, serde::Serialize, serde::Deserialize)]
struct Manifest {
    files: Vec<FileSum>,
}

/// Whether `dir` holds a checkpoint with `state_file` (committed or staged under a manifest).
pub(crate) fn present(dir: &Path, state_file: &str) -> bool {
    dir.join(state_file).exists() || dir.join(MANIFEST_FILE).exists()
}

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
    let staged = |name: &str| dir.join(format!("{name}.{STAGED}"));
    state.save(&staged(state_file))?;
    store.save(&staged(store_file))?;
    let mut files = Vec::new();
    for name in [state_file, store_file] {
        let path = staged(name);
        sync_file(&path)?;
        files.push(file_sum(&path, name)?);
    }
    let manifest = serde_json::to_vec_pretty(&Manifest { files })
        .map_err(|e| ServiceError::Internal(format!("manifest to JSON: {e}")))?;
    let tmp = dir.join(format!("{MANIFEST_FILE}.tmp"));
    std::fs::write(&tmp, manifest).map_err(|e| ServiceError::io(&tmp, e))?;
    sync_file(&tmp)?;
    rename(&tmp, &dir.join(MANIFEST_FILE))?;
    sync_file(dir)?;
    for name in [state_file, store_file] {
        rename(&staged(name), &dir.join(name))?;
    }
    sync_file(dir)
}

/// Reads back what [`write`] wrote: the state, the counters, and the store (of
/// `capacity`), after checking each file against the manifest.
pub(crate) fn read<C: serde::de::DeserializeOwned>(
    dir: &Path,
    state_file: &str,
    store_file: &str,
    capacity: usize,
) -> Result<(Checkpoint, C, ReplayStore<f32>)> {
    settle(dir)?;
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

/// Finishes a save a crash interrupted and checks every file against the
/// manifest. A directory without a manifest (written before manifests) is
/// taken as it is.
fn settle(dir: &Path) -> Result<()> {
    let path = dir.join(MANIFEST_FILE);
    let text = match std::fs::read(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(ServiceError::io(&path, e)),
    };
    let manifest: Manifest = serde_json::from_slice(&text).map_err(|e| {
        ServiceError::Core(ts2c_core::Error::Format(format!("{}: {e}", path.display())))
    })?;
    for want in &manifest.files {
        let staged = dir.join(format!("{}.{STAGED}", want.name));
        if staged.exists() {
            if file_sum(&staged, &want.name)? == *want {
                rename(&staged, &dir.join(&want.name))?;
                tracing::info!(file = %staged.display(), "a committed checkpoint file takes its name");
            } else {
                std::fs::remove_file(&staged).map_err(|e| ServiceError::io(&staged, e))?;
                tracing::info!(file = %staged.display(), "an uncommitted checkpoint file is removed");
            }
        }
        let file = dir.join(&want.name);
        let got = file_sum(&file, &want.name)?;
        if got != *want {
            return Err(ServiceError::Core(ts2c_core::Error::Format(format!(
                "{} is damaged ({} bytes, CRC-32 {:08x}; {} says {} bytes, CRC-32 {:08x}): \
                 refusing to load it",
                file.display(),
                got.bytes,
                got.crc32,
                path.display(),
                want.bytes,
                want.crc32
            ))));
        }
    }
    sync_file(dir)
}

/// The length and CRC-32 of the file at `path`, under `name`.
fn file_sum(path: &Path, name: &str) -> Result<FileSum> {
    let bytes = std::fs::read(path).map_err(|e| ServiceError::io(path, e))?;
    Ok(FileSum {
        name: name.into(),
        bytes: bytes.len() as u64,
        crc32: crc32fast::hash(&bytes),
    })
}

/// Checks at a role's start that it can write its checkpoints into `dir` (a
/// probe file, written, synced and removed), so that a read-only or full run
/// directory stops the role at once instead of at its first checkpoint.
///
/// # Errors
/// [`ServiceError::Io`] naming the probe when `dir` cannot be created or written.
pub fn check_writable(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| ServiceError::io(dir, e))?;
    let probe = dir.join(".write-check");
    std::fs::write(&probe, b"ts2c").map_err(|e| ServiceError::io(&probe, e))?;
    sync_file(&probe)?;
    std::fs::remove_file(&probe).map_err(|e| ServiceError::io(&probe, e))
}

/// Flushes a file or a directory (its entries: renames) to disk.
fn sync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|e| ServiceError::io(path, e))
}

fn rename(from: &Path, to: &Path) -> Result<()> {
    std::fs::rename(from, to).map_err(|e| ServiceError::io(to, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn store() -> ReplayStore<f32> {
        let mut store = ReplayStore::new(2, 1, 16).unwrap();
        for i in 0..5 {
            let v = i as f32;
            store
                .push(&ts2c_core::Transition {
                    obs: &[v, 1.0],
                    next_obs: &[v + 1.0, 1.0],
                    behavior_action: &[0.5],
                    student_action: &[0.5],
                    teacher_action: &[0.1],
                    next_teacher_action: &[0.1],
                    reward: -v,
                    cost: 0.0,
                    terminated: false,
                    truncated: false,
                    takeover: false,
                    takeover_next: false,
                    takeover_start: false,
                    human_action: false,
                    human_takeover: false,
                })
                .unwrap();
        }
        store
    }

    fn save(dir: &Path, counter: u64) {
        let mut ck = Checkpoint::default();
        ck.set_meta("k", counter);
        write(
            dir,
            "role.safetensors",
            "store.safetensors",
            ck,
            &counter,
            &store(),
        )
        .unwrap();
    }

    fn load(dir: &Path) -> Result<u64> {
        let (_, counter, _): (_, u64, _) = read(dir, "role.safetensors", "store.safetensors", 16)?;
        Ok(counter)
    }

    #[test]
    fn a_file_damaged_in_place_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        save(dir.path(), 7);
        assert_eq!(load(dir.path()).unwrap(), 7);
        let file = dir.path().join("store.safetensors");
        let mut bytes = std::fs::read(&file).unwrap();
        let len = bytes.len();
        // Same size, other bytes (the fault found by injection: loaded silently before).
        for b in &mut bytes[len / 2..len / 2 + 16] {
            *b ^= 0x5a;
        }
        std::fs::write(&file, &bytes).unwrap();
        let e = load(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("store.safetensors is damaged") && e.contains("refusing"),
            "{e}"
        );
    }

    #[test]
    fn a_crash_before_the_manifest_keeps_the_last_checkpoint_and_after_it_rolls_forward() {
        let dir = tempfile::tempdir().unwrap();
        save(dir.path(), 1);
        // Crash after the staged files, before the manifest: the staged state is
        // another checkpoint's (counter 2), the manifest still the first one's.
        let other = tempfile::tempdir().unwrap();
        save(other.path(), 2);
        for name in ["role.safetensors", "store.safetensors"] {
            std::fs::copy(
                other.path().join(name),
                dir.path().join(format!("{name}.new")),
            )
            .unwrap();
        }
        assert_eq!(
            load(dir.path()).unwrap(),
            1,
            "the last committed checkpoint"
        );
        assert!(!dir.path().join("role.safetensors.new").exists());

        // Crash after the manifest, before the renames: the second checkpoint wins.
        for name in ["role.safetensors", "store.safetensors"] {
            std::fs::copy(
                other.path().join(name),
                dir.path().join(format!("{name}.new")),
            )
            .unwrap();
        }
        std::fs::copy(
            other.path().join(MANIFEST_FILE),
            dir.path().join(MANIFEST_FILE),
        )
        .unwrap();
        std::fs::remove_file(dir.path().join("role.safetensors")).unwrap();
        assert!(present(dir.path(), "role.safetensors"));
        assert_eq!(load(dir.path()).unwrap(), 2, "rolled forward");
        assert!(dir.path().join("role.safetensors").exists());
    }
}
