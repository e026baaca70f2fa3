//! Episodes watched on the page, kept for replay: every scene a viewer's feed
//! brings in is appended to the recording of its (worker, env), once however
//! many people watch it; when the episode ends (the next one's first scene
//! comes), or its last viewer leaves, the recording is written to one file of
//! the recordings folder (`<run dir>/recordings` unless `ts2c web
//! --recordings DIR`): a header line, then the scenes as the live view got
//! them, one JSON object a line. The page lists them and replays one in the
//! same view. The folder keeps the newest [`MAX_RECORDINGS`].

use std::collections::HashMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

use serde::{Deserialize, Serialize};

/// Recording files a folder keeps; writing one more removes the oldest.
pub const MAX_RECORDINGS: usize = 100;

/// Scenes one recording keeps; an episode longer than this is cut (the header says so).
pub const MAX_SCENES: usize = 20_000;

/// What a recording is, on the first line of its file and in the page's list.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RecordingHeader {
    /// Always `"recording"`, so the file's lines are told apart by `type`.
    #[serde(rename = "type")]
    pub kind: String,
    /// The file's name in the recordings folder.
    #[serde(default)]
    pub name: String,
    /// The run's task (`pendulum`, `driving`, ...).
    pub task: String,
    /// Worker and env watched.
    pub worker: usize,
    /// Env within the worker.
    pub env: usize,
    /// The worker's episode number (counted from its start).
    pub episode: u64,
    /// Step of the first and the last scene kept.
    pub first_step: u64,
    /// Step of the last scene kept.
    pub last_step: u64,
    /// Scenes kept (fewer than steps when the viewers' feed skipped some).
    pub scenes: usize,
    /// Scenes whose env the teacher drove.
    pub takeovers: usize,
    /// Scenes a person drove (as the teacher, or with the takeover key).
    pub human: usize,
    /// The episode's end was seen (its next episode began while watched).
    pub complete: bool,
    /// Cut at [`MAX_SCENES`].
    pub cut: bool,
    /// Unix time of the first and the last scene, in milliseconds.
    pub started_ms: u64,
    /// Unix time of the last scene, in milliseconds.
    pub ended_ms: u64,
}

/// The recording under way for one (worker, env).
#[derive(Debug)]
struct Recording {
    header: RecordingHeader,
    lines: Vec<String>,
}

impl Recording {
    fn new(task: &str, worker: usize, env: usize, episode: u64, step: u64) -> Self {
        Self {
            header: RecordingHeader {
                kind: "recording".into(),
                task: task.into(),
                worker,
                env,
                episode,
                first_step: step,
                last_step: step,
                started_ms: unix_ms(),
                ..RecordingHeader::default()
            },
            lines: Vec::new(),
        }
    }

    fn push(&mut self, step: u64, scene: &serde_json::Value, line: String) {
        let h = &mut self.header;
        if self.lines.len() >= MAX_SCENES {
            h.cut = true;
            return;
        }
        let decision = &scene["decision"];
        h.takeovers += usize::from(decision["takeover"].as_bool() == Some(true));
        let human = decision["human"].as_bool() == Some(true)
            || decision["branch"].as_str() == Some("human");
        h.human += usize::from(human);
        h.last_step = step;
        h.scenes += 1;
        h.ended_ms = unix_ms();
        self.lines.push(line);
    }
}

/// Where recordings go and the ones under way.
#[derive(Debug)]
pub struct Recordings {
    /// `None`: recording is off (the reason is in `why_off`).
    dir: Option<PathBuf>,
    why_off: String,
    task: String,
    live: Mutex<HashMap<(usize, usize), Live>>,
}

/// One watched (worker, env): its viewers and its recording.
#[derive(Debug, Default)]
struct Live {
    viewers: usize,
    recording: Option<Recording>,
}

impl Recordings {
    /// Records into `dir` (created here), or nothing with a warning when it
    /// cannot be made; `None` turns recording off.
    pub fn open(dir: Option<PathBuf>, task: &str) -> Self {
        let (dir, why_off) = match dir {
            None => (
                None,
                "recording is off (ts2c web --recordings off)".to_owned(),
            ),
            Some(dir) => match std::fs::create_dir_all(&dir) {
                Ok(()) => (Some(dir), String::new()),
                Err(e) => {
                    let why = format!("cannot make the recordings folder {}: {e}", dir.display());
                    tracing::warn!("{why}; watched episodes are not kept");
                    (None, why)
                }
            },
        };
        Self {
            dir,
            why_off,
            task: task.into(),
            live: Mutex::new(HashMap::new()),
        }
    }

    /// The folder recordings are written to, if any.
    pub fn dir(&self) -> Option<&Path> {
        self.dir.as_deref()
    }

    /// A viewer began watching (worker, env).
    pub fn joined(&self, worker: usize, env: usize) {
        if let Ok(mut live) = self.live.lock() {
            live.entry((worker, env)).or_default().viewers += 1;
        }
    }

    /// A viewer stopped watching (worker, env); the last one's leaving ends
    /// the recording there (as not complete).
    pub async fn left(&self, worker: usize, env: usize) {
        let done = self.live.lock().ok().and_then(|mut live| {
            let entry = live.get_mut(&(worker, env))?;
            entry.viewers = entry.viewers.saturating_sub(1);
            if entry.viewers > 0 {
                return None;
            }
            live.remove(&(worker, env)).and_then(|l| l.recording)
        });
        if let Some(done) = done {
            self.write(done).await;
        }
    }

    /// Takes in one scene as a viewer's feed got it (`line` its JSON text).
    /// The same scene from a second viewer is skipped; a scene of a new
    /// episode ends the one recorded before.
    pub async fn scene(&self, scene: &serde_json::Value, line: &str) {
        if self.dir.is_none() {
            return;
        }
        let field = |k: &str| scene[k].as_u64();
        let (Some(worker), Some(env), Some(episode), Some(step)) = (
            field("worker"),
            field("env"),
            field("episode"),
            field("step"),
        ) else {
            return;
        };
        let (worker, env) = (worker as usize, env as usize);
        let done = {
            let Ok(mut live) = self.live.lock() else {
                return;
            };
            let entry = live.entry((worker, env)).or_default();
            let under_way = entry
                .recording
                .as_ref()
                .map(|r| (r.header.episode, r.header.last_step));
            let done = match under_way {
                Some((e, last)) if e == episode && step <= last => return, // another viewer's copy
                Some((e, _)) if e != episode => entry.recording.take().map(|mut r| {
                    // Its successor began: the episode ended while watched.
                    r.header.complete = episode == e + 1;
                    r
                }),
                _ => None,
            };
            let recording = entry
                .recording
                .get_or_insert_with(|| Recording::new(&self.task, worker, env, episode, step));
            recording.push(step, scene, line.to_owned());
            done
        };
        if let Some(done) = done {
            self.write(done).await;
        }
    }

    /// Ends every recording under way (the page's server is stopping).
    pub async fn finish(&self) {
        let under_way: Vec<Recording> = self
            .live
            .lock()
            .map(|mut live| live.drain().filter_map(|(_, l)| l.recording).collect())
            .unwrap_or_default();
        for r in under_way {
            self.write(r).await;
        }
    }

    async fn write(&self, mut recording: Recording) {
        let Some(dir) = self.dir.clone() else { return };
        if recording.lines.is_empty() {
            return;
        }
        let h = &mut recording.header;
        h.name = format!(
            "{}-w{}-e{}-ep{}.jsonl",
            h.started_ms, h.worker, h.env, h.episode
        );
        let name = h.name.clone();
        let written = tokio::task::spawn_blocking(move || {
            let mut text = serde_json::to_string(&recording.header).unwrap_or_default();
            text.push('\n');
            for line in &recording.lines {
                text.push_str(line);
                text.push('\n');
            }
            std::fs::write(dir.join(&recording.header.name), text)?;
            prune(&dir, MAX_RECORDINGS)
        })
        .await;
        match written {
            Ok(Ok(())) => tracing::debug!(%name, "episode recorded"),
            Ok(Err(e)) => tracing::warn!(%name, error = %e, "could not write a recording"),
            Err(e) => tracing::warn!(%name, error = %e, "could not write a recording"),
        }
    }

    /// The recordings in the folder, newest first, with why there are none
    /// when recording is off.
    pub fn list(&self) -> serde_json::Value {
        let episodes = self
            .dir
            .as_deref()
            .map(|d| read_headers(d).unwrap_or_default())
            .unwrap_or_default();
        serde_json::json!({
            "recording": self.dir.is_some(),
            "dir": self.dir.as_ref().map(|d| d.display().to_string()),
            "why": self.why_off,
            "episodes": episodes,
        })
    }

    /// The text of recording `name`, or why not: `Err(None)` when there is
    /// no such recording, `Err(Some(why))` for a name that cannot be one.
    pub async fn read(&self, name: &str) -> Result<String, Option<String>> {
        if !is_recording_name(name) {
            return Err(Some(format!(
                "{name:?} is not a recording's name (letters, digits, '-', '_', '.', ending .jsonl)"
            )));
        }
        let Some(dir) = self.dir.clone() else {
            return Err(None);
        };
        tokio::fs::read_to_string(dir.join(name))
            .await
            .map_err(|_| None)
    }
}

/// A file name of the folder, never a path: no separators, no leading dot.
fn is_recording_name(name: &str) -> bool {
    name.len() <= 128
        && name.ends_with(".jsonl")
        && !name.starts_with('.')
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.'))
}

/// The headers of the folder's recordings, newest first; files that do not
/// start with one are left out.
fn read_headers(dir: &Path) -> std::io::Result<Vec<RecordingHeader>> {
    let mut headers = Vec::new();
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if !is_recording_name(&name) {
            continue;
        }
        let Ok(file) = std::fs::File::open(entry.path()) else {
            continue;
        };
        let mut first = String::new();
        if std::io::BufReader::new(file).read_line(&mut first).is_err() {
            continue;
        }
        if let Ok(mut h) = serde_json::from_str::<RecordingHeader>(&first)
            && h.kind == "recording"
        {
            h.name = name;
            headers.push(h);
        }
    }
    // Newest first; episodes begun in the same millisecond by their number.
    headers.sort_by(|a, b| {
        (b.started_ms, b.ended_ms, b.episode, &b.name).cmp(&(
            a.started_ms,
            a.ended_ms,
            a.episode,
            &a.name,
        ))
    });
    Ok(headers)
}

/// Removes the oldest recordings beyond `keep`.
fn prune(dir: &Path, keep: usize) -> std::io::Result<()> {
    for old in read_headers(dir)?.iter().skip(keep) {
        std::fs::remove_file(dir.join(&old.name))?;
    }
    Ok(())
}

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(episode: u64, step: u64, takeover: bool) -> (serde_json::Value, String) {
        let v = serde_json::json!({
            "type": "scene", "task": "pendulum", "worker": 1, "env": 2,
            "episode": episode, "step": step,
            "decision": {"takeover": takeover, "branch": if takeover { "human" } else { "student" },
                         "human": takeover},
        });
        let line = v.to_string();
        (v, line)
    }

    async fn feed(r: &Recordings, episode: u64, steps: std::ops::Range<u64>) {
        for step in steps {
            let (v, line) = scene(episode, step, step % 4 == 0);
            r.scene(&v, &line).await;
        }
    }

    fn names(r: &Recordings) -> Vec<RecordingHeader> {
        serde_json::from_value(r.list()["episodes"].clone()).unwrap()
    }

    #[tokio::test]
    async fn an_episode_is_written_once_when_the_next_begins_however_many_watch() {
        let dir = tempfile::tempdir().unwrap();
        let r = Recordings::open(Some(dir.path().join("rec")), "pendulum");
        r.joined(1, 2);
        r.joined(1, 2);
        feed(&r, 3, 5..10).await;
        feed(&r, 3, 5..10).await; // the second viewer's copies
        assert!(names(&r).is_empty(), "nothing is written mid-episode");
        feed(&r, 4, 0..2).await;
        let list = names(&r);
        assert_eq!(list.len(), 1);
        let h = &list[0];
        assert_eq!((h.worker, h.env, h.episode, h.scenes), (1, 2, 3, 5));
        assert_eq!((h.first_step, h.last_step), (5, 9));
        assert_eq!((h.takeovers, h.human), (1, 1), "step 8 only");
        assert!(h.complete && !h.cut);
        let text = r.read(&h.name).await.unwrap();
        let lines: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len(), 6, "the header, then the scenes");
        assert_eq!(lines[0]["type"], "recording");
        let steps: Vec<u64> = lines[1..]
            .iter()
            .map(|l| l["step"].as_u64().unwrap())
            .collect();
        assert_eq!(steps, [5, 6, 7, 8, 9]);
        // One viewer leaving keeps it going; the last one ends it, not complete.
        r.left(1, 2).await;
        assert_eq!(names(&r).len(), 1);
        r.left(1, 2).await;
        let list = names(&r);
        assert_eq!(list.len(), 2);
        assert!(
            list.iter()
                .any(|h| h.episode == 4 && !h.complete && h.scenes == 2)
        );
    }

    #[tokio::test]
    async fn names_that_are_paths_are_refused_and_missing_ones_are_not_found() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("secret.txt"), "no").unwrap();
        let r = Recordings::open(Some(dir.path().join("rec")), "pendulum");
        for bad in [
            "../secret.txt",
            "..%2Fsecret.jsonl",
            ".hidden.jsonl",
            "a/b.jsonl",
            "x.txt",
        ] {
            assert!(matches!(r.read(bad).await, Err(Some(_))), "{bad}");
        }
        assert_eq!(r.read("nothing.jsonl").await, Err(None));
        // A file without a recording's header is not listed.
        std::fs::write(dir.path().join("rec/other.jsonl"), "{\"type\":\"scene\"}\n").unwrap();
        assert!(names(&r).is_empty());
    }

    #[tokio::test]
    async fn the_folder_keeps_the_newest_and_off_keeps_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let r = Recordings::open(Some(dir.path().to_path_buf()), "pendulum");
        r.joined(1, 2);
        for episode in 0..(MAX_RECORDINGS as u64 + 3) {
            feed(&r, episode, 0..2).await;
        }
        let list = names(&r);
        assert_eq!(list.len(), MAX_RECORDINGS);
        assert!(list.iter().all(|h| h.episode >= 2), "the oldest went first");
        let off = Recordings::open(None, "pendulum");
        feed(&off, 0, 0..3).await;
        off.finish().await;
        assert_eq!(off.list()["recording"], false);
        assert!(off.list()["why"].as_str().unwrap().contains("off"));
    }
}
