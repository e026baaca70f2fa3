//! The learner's journal of acknowledged transitions: what it stored since its
//! last checkpoint, made durable before any of it is acknowledged, so that a
//! learner killed without warning (SIGKILL, power loss) and restarted from its
//! checkpoint gets back every transition a worker was told is stored, and the
//! workers, which drop what is acknowledged, lose nothing.
//!
//! An append-only file `acked.journal` in the learner's checkpoint directory:
//! one record per stored batch, `[len: u32 LE][crc32: u32 LE][PushTransitionsRequest]`
//! (the wire encoding). Records are written, then synced once for every batch
//! the learner thread took in one go (group commit), then acknowledged. A
//! checkpoint holds all of them, so the journal is emptied after each one; a
//! crash between the two only leaves records the checkpoint already holds,
//! which the learner drops as duplicates by their seqs when it replays them.
//! A record cut short by a crash was never acknowledged: it is dropped on open.

use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use prost::Message;
use ts2c_proto::v1 as pb;

use crate::error::{Result, ServiceError};
use crate::roles::transition::OwnedTransition;
use crate::service::Limits;

/// File name of the journal inside the learner's checkpoint directory.
pub const JOURNAL_FILE: &str = "acked.journal";

/// Bytes of a record's header: payload length and its CRC-32.
const HEADER: usize = 8;

/// The open journal of one learner.
#[derive(Debug)]
pub struct AckJournal {
    file: File,
    path: PathBuf,
    run_id: String,
    limits: Limits,
    /// Bytes written since the last sync.
    unsynced: bool,
}

/// What an opened journal held: the batches to store again, in order.
#[derive(Debug, Default)]
pub struct Replayed {
    /// Intact records, as the learner stored them.
    pub batches: Vec<Vec<OwnedTransition>>,
    /// Bytes of a record cut short at the end (never acknowledged), dropped.
    pub torn_bytes: u64,
}

impl AckJournal {
    /// Opens (or creates) the journal in `dir` and reads back its intact
    /// records; a torn last record is cut off so that new records follow the
    /// intact ones. `run_id` and `limits` check the records as any push is checked.
    ///
    /// # Errors
    /// [`ServiceError::Io`] when the file cannot be opened, read or cut;
    /// [`ServiceError::Core`] when an intact record does not decode (a journal
    /// of another run or shape: refused, never skipped).
    pub fn open(dir: &Path, run_id: &str, limits: Limits) -> Result<(Self, Replayed)> {
        std::fs::create_dir_all(dir).map_err(|e| ServiceError::io(dir, e))?;
        let path = dir.join(JOURNAL_FILE);
        let mut file = OpenOptions::new()
            .read(true)
            .append(true)
            .create(true)
            .open(&path)
            .map_err(|e| ServiceError::io(&path, e))?;
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes)
            .map_err(|e| ServiceError::io(&path, e))?;
        let (batches, intact) = records(&bytes, &path, run_id, limits)?;
        let torn_bytes = (bytes.len() - intact) as u64;
        if torn_bytes > 0 {
            file.set_len(intact as u64)
                .and_then(|()| file.sync_all())
                .map_err(|e| ServiceError::io(&path, e))?;
        }
        file.seek(SeekFrom::End(0))
            .map_err(|e| ServiceError::io(&path, e))?;
        let journal = Self {
            file,
            path,
            run_id: run_id.into(),
            limits,
            unsynced: false,
        };
        Ok((
            journal,
            Replayed {
                batches,
                torn_bytes,
            },
        ))
    }

    /// Where the journal lives.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one stored batch; durable only after [`AckJournal::sync`].
    ///
    /// # Errors
    /// [`ServiceError::Io`] when the write fails (a full disk among others).
    pub fn append(&mut self, batch: &[OwnedTransition]) -> Result<()> {
        let payload =
            crate::wire::transitions::push_request(&self.run_id, "", batch).encode_to_vec();
        let len = u32::try_from(payload.len()).map_err(|_| {
            ServiceError::Internal(format!("a journal record of {} bytes", payload.len()))
        })?;
        let mut record = Vec::with_capacity(HEADER + payload.len());
        record.extend_from_slice(&len.to_le_bytes());
        record.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        record.extend_from_slice(&payload);
        self.file
            .write_all(&record)
            .map_err(|e| ServiceError::io(&self.path, e))?;
        self.unsynced = true;
        Ok(())
    }

    /// Makes every appended record durable (fdatasync); a no-op when none is new.
    ///
    /// # Errors
    /// [`ServiceError::Io`] when the sync fails.
    pub fn sync(&mut self) -> Result<()> {
        if self.unsynced {
            self.file
                .sync_data()
                .map_err(|e| ServiceError::io(&self.path, e))?;
            self.unsynced = false;
        }
        Ok(())
    }

    /// Empties the journal once a checkpoint holds everything in it.
    ///
    /// # Errors
    /// [`ServiceError::Io`] when the file cannot be cut or synced.
    pub fn clear(&mut self) -> Result<()> {
        self.file
            .set_len(0)
            .and_then(|()| self.file.sync_all())
            .map_err(|e| ServiceError::io(&self.path, e))?;
        self.unsynced = false;
        Ok(())
    }

    /// The run the journal's records belong to.
    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    /// What its records must fit.
    pub fn limits(&self) -> Limits {
        self.limits
    }
}

/// Decodes the intact records at the start of `bytes`; returns them and the
/// length of the intact prefix.
pub(crate) fn records(
    bytes: &[u8],
    path: &Path,
    run_id: &str,
    limits: Limits,
) -> Result<(Vec<Vec<OwnedTransition>>, usize)> {
    let mut batches = Vec::new();
    let mut at = 0;
    while bytes.len() - at >= HEADER {
        let len = u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes")) as usize;
        let crc = u32::from_le_bytes(bytes[at + 4..at + 8].try_into().expect("4 bytes"));
        let Some(payload) = bytes.get(at + HEADER..at + HEADER + len) else {
            break;
        };
        if crc32fast::hash(payload) != crc {
            break;
        }
        let damaged = |what: String| {
            ServiceError::Core(ts2c_core::Error::Format(format!(
                "{}: record at byte {at}: {what}",
                path.display()
            )))
        };
        let req =
            pb::PushTransitionsRequest::decode(payload).map_err(|e| damaged(e.to_string()))?;
        let batch = crate::wire::transitions::transitions(&req, run_id, limits)
            .map_err(|e| damaged(e.to_string()))?;
        batches.push(batch);
        at += HEADER + len;
    }
    Ok((batches, at))
}

#[cfg(test)]
mod tests {
    use super::*;

    const LIMITS: Limits = Limits {
        obs_dim: 2,
        act_dim: 1,
        max_batch: 64,
    };

    fn batch(first_seq: u64, n: u64) -> Vec<OwnedTransition> {
        (first_seq..first_seq + n)
            .map(|seq| OwnedTransition {
                worker_id: "w-0".into(),
                env_id: 1,
                seq,
                obs: vec![seq as f32, 0.5],
                next_obs: vec![seq as f32 + 1.0, 0.5],
                behavior_action: vec![0.25],
                student_action: vec![0.25],
                teacher_action: vec![-0.5],
                reward: -(seq as f32),
                takeover: seq % 2 == 0,
                ..OwnedTransition::default()
            })
            .collect()
    }

    #[test]
    fn synced_records_come_back_in_order_and_a_torn_tail_is_dropped() {
        let dir = tempfile::tempdir().unwrap();
        let (mut j, replayed) = AckJournal::open(dir.path(), "r", LIMITS).unwrap();
        assert!(replayed.batches.is_empty());
        j.append(&batch(0, 3)).unwrap();
        j.append(&batch(3, 2)).unwrap();
        j.sync().unwrap();
        drop(j);
        // A crash in the middle of the third record's write.
        let path = dir.path().join(JOURNAL_FILE);
        let whole = std::fs::read(&path).unwrap();
        let (mut j, _) = AckJournal::open(dir.path(), "r", LIMITS).unwrap();
        j.append(&batch(5, 4)).unwrap();
        j.sync().unwrap();
        drop(j);
        let longer = std::fs::read(&path).unwrap();
        std::fs::write(&path, &longer[..whole.len() + 11]).unwrap();

        let (mut j, replayed) = AckJournal::open(dir.path(), "r", LIMITS).unwrap();
        assert_eq!(replayed.batches, vec![batch(0, 3), batch(3, 2)]);
        assert_eq!(replayed.torn_bytes, 11);
        assert_eq!(
            std::fs::read(&path).unwrap(),
            whole,
            "the torn record is cut"
        );
        // New records follow the intact ones.
        j.append(&batch(5, 1)).unwrap();
        j.sync().unwrap();
        drop(j);
        let (mut j, replayed) = AckJournal::open(dir.path(), "r", LIMITS).unwrap();
        assert_eq!(replayed.batches.len(), 3);
        assert_eq!(replayed.batches[2], batch(5, 1));
        j.clear().unwrap();
        drop(j);
        let (_, replayed) = AckJournal::open(dir.path(), "r", LIMITS).unwrap();
        assert!(replayed.batches.is_empty() && replayed.torn_bytes == 0);
    }

    #[test]
    fn a_damaged_record_ends_the_journal_and_a_foreign_one_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let (mut j, _) = AckJournal::open(dir.path(), "r", LIMITS).unwrap();
        j.append(&batch(0, 2)).unwrap();
        j.append(&batch(2, 2)).unwrap();
        j.sync().unwrap();
        drop(j);
        let path = dir.path().join(JOURNAL_FILE);
        let mut bytes = std::fs::read(&path).unwrap();
        let last = bytes.len() - 3;
        bytes[last] ^= 0xff;
        std::fs::write(&path, &bytes).unwrap();
        let (_, replayed) = AckJournal::open(dir.path(), "r", LIMITS).unwrap();
        assert_eq!(replayed.batches, vec![batch(0, 2)], "the bad CRC ends it");

        let e = AckJournal::open(dir.path(), "another-run", LIMITS).unwrap_err();
        assert!(
            e.to_string().contains("acked.journal") && e.to_string().contains("another-run"),
            "{e}"
        );
    }
}
