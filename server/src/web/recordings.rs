//! Episodes watched on the page, kept for replay: while anyone watches a
//! (worker, env), one recorder task subscribes to its scenes (apart from the
//! viewers' feeds, which skip scenes) and cuts them into episodes; when an
//! episode ends (the next one's first scene comes), or the last viewer leaves,
//! its recording is written to one file of the recordings folder (`<run dir>/recordings` unless `ts2c web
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
    /// The whole episode was seen: its first scene (step 0) and the start
    /// of the next. A recorder that joins mid-episode keeps the rest as
    /// not complete.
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

/// The scenes of one (worker, env), cut into episodes: what a recorder
/// task keeps, apart from zenoh so that it can be tested alone.
#[derive(Debug)]
pub struct EpisodeCutter {
    task: String,
    worker: usize,
    env: usize,
    current: Option<Recording>,
}

impl EpisodeCutter {
    /// Cuts the scenes of `worker`'s env `env` of a `task` run.
    pub fn new(task: &str, worker: usize, env: usize) -> Self {
        Self {
            task: task.into(),
            worker,
            env,
            current: None,
        }
    }

    /// Takes in one scene (`line` its JSON text); a scene of another episode
    /// ends the one under way, which is returned (complete when it was seen
    /// from its first step and the next episode followed it). A scene without
    /// its episode and step is skipped.
    fn take(&mut self, scene: &serde_json::Value, line: &str) -> Option<Recording> {
        let (Some(episode), Some(step)) = (scene["episode"].as_u64(), scene["step"].as_u64())
        else {
            return None;
        };
        let ended = match &self.current {
            Some(r) if r.header.episode != episode => self.current.take().map(|mut r| {
                r.header.complete = r.header.first_step == 0 && episode == r.header.episode + 1;
                r
            }),
            _ => None,
        };
        self.current
            .get_or_insert_with(|| Recording::new(&self.task, self.worker, self.env, episode, step))
            .push(step, scene, line.to_owned());
        ended
    }

    /// The episode under way, not complete (its viewers left, or the page stops).
    fn rest(&mut self) -> Option<Recording> {
        self.current.take()
    }
}

/// Scenes a recorder's subscriber holds while a recording is written.
const RECORD_QUEUE: usize = 4096;

/// Where recordings go, and a recorder per watched (worker, env).
#[derive(Debug)]
pub struct Recordings {
    /// `None`: recording is off (the reason is in `why_off`).
    dir: Option<PathBuf>,
    why_off: String,
    task: String,
    live: Mutex<HashMap<(usize, usize), Recorder>>,
}

/// One watched (worker, env): its viewers and the task recording it.
#[derive(Debug)]
struct Recorder {
    viewers: usize,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    done: Option<tokio::task::JoinHandle<()>>,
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

    /// A viewer begins watching (worker, env) on `key`: the first one starts
    /// a recorder there with a subscriber of its own (declared before this
    /// returns, so before the viewer's token brings the first scene).
    pub async fn joined(&self, session: &zenoh::Session, key: &str, worker: usize, env: usize) {
        let Some(dir) = self.dir.clone() else { return };
        let first = self.live.lock().is_ok_and(|mut live| {
            let r = live.entry((worker, env)).or_insert(Recorder {
                viewers: 0,
                stop: None,
                done: None,
            });
            r.viewers += 1;
            r.viewers == 1
        });
        if !first {
            return;
        }
        let scenes = match session
            .declare_subscriber(key)
            .with(zenoh::handlers::RingChannel::new(RECORD_QUEUE))
            .await
        {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(%key, error = %e, "cannot record the watched env");
                return;
            }
        };
        let (stop, mut stopped) = tokio::sync::oneshot::channel();
        let mut cutter = EpisodeCutter::new(&self.task, worker, env);
        let done = tokio::spawn(async move {
            let mut take = |sample: zenoh::sample::Sample| {
                let bytes = sample.payload().to_bytes();
                match (
                    std::str::from_utf8(&bytes),
                    serde_json::from_slice::<serde_json::Value>(&bytes),
                ) {
                    (Ok(line), Ok(scene)) => cutter.take(&scene, line),
                    _ => None,
                }
            };
            loop {
                tokio::select! {
                    _ = &mut stopped => break,
                    sample = scenes.recv_async() => {
                        let Ok(sample) = sample else { break };
                        if let Some(ended) = take(sample) {
                            write(&dir, ended).await;
                        }
                    }
                }
            }
            // What came before the stop is kept too.
            while let Ok(Some(sample)) = scenes.try_recv() {
                if let Some(ended) = take(sample) {
                    write(&dir, ended).await;
                }
            }
            if let Some(rest) = cutter.rest() {
                write(&dir, rest).await;
            }
        });
        if let Ok(mut live) = self.live.lock()
            && let Some(r) = live.get_mut(&(worker, env))
        {
            r.stop = Some(stop);
            r.done = Some(done);
        }
    }

    /// A viewer stopped watching (worker, env); the last one's leaving stops
    /// the recorder, which writes the episode under way (not complete).
    pub async fn left(&self, worker: usize, env: usize) {
        let gone = self.live.lock().ok().and_then(|mut live| {
            let r = live.get_mut(&(worker, env))?;
            r.viewers = r.viewers.saturating_sub(1);
            if r.viewers > 0 {
                return None;
            }
            live.remove(&(worker, env))
        });
        if let Some(r) = gone {
            stop_recorder(r).await;
        }
    }

    /// Stops every recorder, each writing its episode under way (the page's
    /// server is stopping).
    pub async fn finish(&self) {
        let all: Vec<Recorder> = self
            .live
            .lock()
            .map(|mut live| live.drain().map(|(_, r)| r).collect())
            .unwrap_or_default();
        for r in all {
            stop_recorder(r).await;
        }
    }

    /// The recordings in the folder, newest first, with why there are none
    /// when recording is off.
    pub async fn list(&self) -> serde_json::Value {
        let dir = self.dir.clone();
        let episodes = tokio::task::spawn_blocking(move || {
            dir.as_deref()
                .map(|d| read_headers(d).unwrap_or_default())
                .unwrap_or_default()
        })
        .await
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

async fn stop_recorder(mut r: Recorder) {
    if let Some(stop) = r.stop.take() {
        let _ = stop.send(());
    }
    if let Some(done) = r.done.take() {
        let _ = done.await;
    }
}

/// Writes `recording` into `dir` (to a hidden file first, then renamed, so a
/// reader never sees half of it) and prunes the folder to [`MAX_RECORDINGS`].
async fn write(dir: &Path, mut recording: Recording) {
    if recording.lines.is_empty() {
        return;
    }
    let h = &mut recording.header;
    h.name = format!(
        "{}-w{}-e{}-ep{}.jsonl",
        h.started_ms, h.worker, h.env, h.episode
    );
    let name = h.name.clone();
    let dir = dir.to_path_buf();
    let written = tokio::task::spawn_blocking(move || {
        let mut text = serde_json::to_string(&recording.header).unwrap_or_default();
        text.push('\n');
        for line in &recording.lines {
            text.push_str(line);
            text.push('\n');
        }
        let partial = dir.join(format!(".{}.part", recording.header.name));
        std::fs::write(&partial, text)?;
        std::fs::rename(&partial, dir.join(&recording.header.name))?;
        prune(&dir, MAX_RECORDINGS)
    })
    .await;
    match written {
        Ok(Ok(())) => tracing::debug!(%name, "episode recorded"),
        Ok(Err(e)) => tracing::warn!(%name, error = %e, "could not write a recording"),
        Err(e) => tracing::warn!(%name, error = %e, "could not write a recording"),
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
        match std::fs::remove_file(dir.join(&old.name)) {
            // Pruned by another recorder's write meanwhile.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            other => other?,
        }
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

    fn scene(episode: u64, step: u64) -> (serde_json::Value, String) {
        let takeover = step.is_multiple_of(4);
        let v = serde_json::json!({
            "type": "scene", "task": "pendulum", "worker": 1, "env": 2,
            "episode": episode, "step": step,
            "decision": {"takeover": takeover, "branch": if takeover { "human" } else { "student" },
                         "human": takeover},
        });
        let line = v.to_string();
        (v, line)
    }

    async fn headers(r: &Recordings) -> Vec<RecordingHeader> {
        serde_json::from_value(r.list().await["episodes"].clone()).unwrap()
    }

    #[tokio::test]
    async fn scenes_are_cut_into_episodes_and_written_whole() {
        let mut cutter = EpisodeCutter::new("pendulum", 1, 2);
        for step in 5..10 {
            let (v, line) = scene(3, step);
            assert!(cutter.take(&v, &line).is_none(), "nothing ends mid-episode");
        }
        let (v, line) = scene(4, 0);
        let joined_late = cutter.take(&v, &line).expect("episode 3 ended");
        let h = &joined_late.header;
        assert_eq!((h.worker, h.env, h.episode, h.scenes), (1, 2, 3, 5));
        assert_eq!((h.first_step, h.last_step), (5, 9));
        assert_eq!((h.takeovers, h.human), (1, 1), "step 8 only");
        assert!(!h.complete, "seen from step 5 only: its start was missed");
        for step in 1..4 {
            let (v, line) = scene(4, step);
            assert!(cutter.take(&v, &line).is_none());
        }
        let (v, line) = scene(5, 0);
        let ended = cutter.take(&v, &line).expect("episode 4 ended");
        let h = &ended.header;
        assert_eq!(
            (h.episode, h.scenes, h.first_step, h.last_step),
            (4, 4, 0, 3)
        );
        assert!(
            h.complete && !h.cut,
            "seen from its first step to the next episode"
        );
        let rest = cutter.rest().expect("episode 5 under way");
        assert!(!rest.header.complete && rest.header.scenes == 1);
        let dir = tempfile::tempdir().unwrap();
        write(dir.path(), joined_late).await;
        write(dir.path(), ended).await;
        write(dir.path(), rest).await;
        let r = Recordings::open(Some(dir.path().to_path_buf()), "pendulum");
        let list = headers(&r).await;
        assert_eq!(
            list.iter().map(|h| h.episode).collect::<Vec<_>>(),
            [5, 4, 3],
            "newest first"
        );
        let text = r.read(&list[2].name).await.unwrap();
        let lines: Vec<serde_json::Value> = text
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines[0]["type"], "recording", "the header, then the scenes");
        let steps: Vec<u64> = lines[1..]
            .iter()
            .map(|l| l["step"].as_u64().unwrap())
            .collect();
        assert_eq!(steps, [5, 6, 7, 8, 9]);
        let hidden = std::fs::read_dir(dir.path())
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .starts_with('.')
            })
            .count();
        assert_eq!(hidden, 0, "no partial file is left behind");
    }

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn two_viewers_share_one_recorder_that_the_last_one_stops() {
        let session = crate::zenoh::open_session(&[], &[]).await.unwrap();
        let dir = tempfile::tempdir().unwrap();
        let r = Recordings::open(Some(dir.path().to_path_buf()), "pendulum");
        let key = "ts2c/recordings-test/scene/1/2";
        r.joined(&session, key, 1, 2).await;
        r.joined(&session, key, 1, 2).await;
        let publisher = session.declare_publisher(key).await.unwrap();
        for (episode, steps) in [(3, 0..6), (4, 0..3)] {
            for step in steps {
                publisher.put(scene(episode, step).1).await.unwrap();
            }
        }
        // Episode 3 is written once, when episode 4 begins.
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        while headers(&r).await.is_empty() && std::time::Instant::now() < deadline {
            tokio::time::sleep(std::time::Duration::from_millis(20)).await;
        }
        r.left(1, 2).await;
        assert_eq!(headers(&r).await.len(), 1, "one viewer is still there");
        r.left(1, 2).await;
        let list = headers(&r).await;
        let got: Vec<(u64, usize, bool)> = list
            .iter()
            .map(|h| (h.episode, h.scenes, h.complete))
            .collect();
        assert_eq!(got, [(4, 3, false), (3, 6, true)]);
        session.close().await.unwrap();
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
        assert!(headers(&r).await.is_empty());
    }

    #[tokio::test]
    async fn the_folder_keeps_the_newest_and_off_keeps_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let mut cutter = EpisodeCutter::new("pendulum", 1, 2);
        for episode in 0..(MAX_RECORDINGS as u64 + 3) {
            for step in 0..2 {
                let (v, line) = scene(episode, step);
                if let Some(ended) = cutter.take(&v, &line) {
                    write(dir.path(), ended).await;
                }
            }
        }
        let r = Recordings::open(Some(dir.path().to_path_buf()), "pendulum");
        let list = headers(&r).await;
        assert_eq!(list.len(), MAX_RECORDINGS);
        assert!(list.iter().all(|h| h.episode >= 2), "the oldest went first");
        let off = Recordings::open(None, "pendulum");
        off.finish().await;
        let listed = off.list().await;
        assert_eq!(listed["recording"], false);
        assert!(listed["why"].as_str().unwrap().contains("off"));
    }
}
