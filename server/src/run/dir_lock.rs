//! One process per role directory: an exclusive lock on a role's checkpoint
//! directory, so that a role started twice (a sweep launched from two
//! terminals, a learner restarted while the old one still runs) is refused
//! instead of two processes writing the same checkpoints, replay and journal.
//!
//! The lock is the kernel's (`flock` through [`std::fs::File::try_lock`]): it
//! goes with the process however that ends, `kill -9` included, so a crash
//! never leaves a stale lock behind. A process keeps what it locks until it
//! exits or [`release`]s it, and locking a directory it holds already succeeds,
//! so a run stopped and resumed inside one process (the tests do) is not
//! refused by itself.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions, TryLockError};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{LazyLock, Mutex};

use crate::error::{Result, ServiceError};

/// The lock file's name inside the directory it guards.
pub const LOCK_FILE: &str = "lock";

/// The directories this process holds, each with the open file its lock is on.
static HELD: LazyLock<Mutex<BTreeMap<PathBuf, File>>> =
    LazyLock::new(|| Mutex::new(BTreeMap::new()));

/// Takes `dir` (created if missing) for this process, for as long as it runs.
///
/// # Errors
/// [`ServiceError::FailedPrecondition`] when another process holds it (the
/// message names its pid and `role`); [`ServiceError::Io`] when the lock file
/// cannot be opened.
pub fn hold(dir: &Path, role: &str) -> Result<()> {
    match try_hold(dir, role)? {
        Held::Here => Ok(()),
        Held::Elsewhere(holder) => Err(ServiceError::FailedPrecondition(format!(
            "{} is in use by {holder} (its {role}; lock {}): one process per run \
             directory; stop that one first, or name this run differently (`--set name=...`)",
            dir.display(),
            dir.join(LOCK_FILE).display()
        ))),
    }
}

/// Who holds a directory after [`try_hold`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Held {
    /// This process (now, or from before).
    Here,
    /// Another process: "process PID" (or "another process" when it wrote no pid yet).
    Elsewhere(String),
}

/// Takes `dir` (created if missing) for this process unless another holds it.
///
/// # Errors
/// [`ServiceError::Io`] when the directory or its lock file cannot be opened.
pub fn try_hold(dir: &Path, role: &str) -> Result<Held> {
    std::fs::create_dir_all(dir).map_err(|e| ServiceError::io(dir, e))?;
    let key = dir.canonicalize().map_err(|e| ServiceError::io(dir, e))?;
    let mut held = HELD
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    if held.contains_key(&key) {
        return Ok(Held::Here);
    }
    let path = dir.join(LOCK_FILE);
    let io = |e| ServiceError::io(&path, e);
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io)?;
    match file.try_lock() {
        Ok(()) => {
            // The holder's pid, for the message a second process gets.
            file.set_len(0).map_err(io)?;
            writeln!(file, "{}", std::process::id()).map_err(io)?;
        }
        Err(TryLockError::WouldBlock) => {
            let holder = std::fs::read_to_string(&path).unwrap_or_default();
            return Ok(Held::Elsewhere(match holder.trim() {
                "" => "another process".to_string(),
                pid => format!("process {pid}"),
            }));
        }
        // A file system without locks (some network mounts): go on unguarded, and say so.
        Err(TryLockError::Error(e))
            if e.kind() == std::io::ErrorKind::Unsupported
                || e.raw_os_error() == Some(libc::ENOLCK) =>
        {
            tracing::warn!(dir = %dir.display(), "no file locks here: a second {role} would not be refused");
        }
        Err(TryLockError::Error(e)) => return Err(io(e)),
    }
    held.insert(key, file);
    Ok(Held::Here)
}

/// Gives up `dir`, taken by [`hold`] or [`try_hold`]: another process may take
/// it once every process this one passed the lock to ([`held_fd`]) has exited.
pub fn release(dir: &Path) {
    let Ok(key) = dir.canonicalize() else {
        return;
    };
    HELD.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .remove(&key);
}

/// The open file `dir`'s lock is on, when this process holds it: a child
/// given it (cleared of close-on-exec) holds the lock with this process, so
/// that it stays taken until both have exited.
#[cfg(unix)]
pub fn held_fd(dir: &Path) -> Option<std::os::fd::RawFd> {
    use std::os::fd::AsRawFd;
    let key = dir.canonicalize().ok()?;
    HELD.lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .get(&key)
        .map(AsRawFd::as_raw_fd)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_directory_held_by_this_process_can_be_taken_again_by_it() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("checkpoints").join("learner");
        hold(&dir, "learner").unwrap();
        hold(&dir, "learner").unwrap();
        let pid = std::fs::read_to_string(dir.join(LOCK_FILE)).unwrap();
        assert_eq!(pid.trim(), std::process::id().to_string());
    }

    #[test]
    fn a_directory_locked_elsewhere_is_refused_with_the_holder_named() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("arbiter");
        std::fs::create_dir_all(&dir).unwrap();
        // Another open file description is what another process would have.
        let other = File::create(dir.join(LOCK_FILE)).unwrap();
        other.try_lock().unwrap();
        std::fs::write(dir.join(LOCK_FILE), "4242\n").unwrap();
        let err = hold(&dir, "arbiter").unwrap_err();
        assert!(
            matches!(&err, ServiceError::FailedPrecondition(m) if m.contains("process 4242") && m.contains("its arbiter")),
            "{err}"
        );
        drop(other);
        hold(&dir, "arbiter").unwrap();
    }

    #[test]
    fn a_released_directory_is_free_for_others() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("cell");
        assert_eq!(try_hold(&dir, "sweep").unwrap(), Held::Here);
        assert!(held_fd(&dir).is_some());
        let other = File::open(dir.join(LOCK_FILE)).unwrap();
        assert!(matches!(other.try_lock(), Err(TryLockError::WouldBlock)));
        release(&dir);
        assert!(held_fd(&dir).is_none());
        other.try_lock().unwrap();
        assert_eq!(
            try_hold(&dir, "sweep").unwrap(),
            Held::Elsewhere(format!("process {}", std::process::id()))
        );
    }
}
