//! The replay store: a preallocated ring of transitions with uniform sampling
//! into reused batch buffers, saved to and restored from safetensors files.
//!
//! Bytes per transition for scalar size `s` (4 for `f32`):
//! `s * (2 obs_dim + 4 act_dim + 2) + 1` — observations and next observations,
//! behaviour, student and teacher actions, the teacher's action at `s'`, reward
//! and cost, plus one byte of flags. With the driving task (obs 259, act 2,
//! f32) that is 2,113 bytes, so the default capacity of 1e6 takes 2.1 GB;
//! Pendulum (obs 3, act 1) takes 49 bytes.

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::Path;

use rand::Rng;
use safetensors::tensor::{Dtype, View};

use crate::batch::Batch;
use crate::error::{Error, Result};
use crate::real::Real;

/// Default capacity of the ring.
pub const DEFAULT_CAPACITY: usize = 1_000_000;

/// One transition `(s, a_b, r, s')` with the intervention bookkeeping of TS2C.
#[derive(Clone, Copy, Debug)]
pub struct Transition<'a, T> {
    /// Observation `s`.
    pub obs: &'a [T],
    /// Next observation `s'`.
    pub next_obs: &'a [T],
    /// Action actually applied, `a_b`.
    pub behavior_action: &'a [T],
    /// The student's proposal `a_s`.
    pub student_action: &'a [T],
    /// The teacher's proposal `a_t`.
    pub teacher_action: &'a [T],
    /// The teacher's proposal at `s'` (known one step later, with `takeover_next`):
    /// the ensemble's target action when the teacher cannot be queried.
    pub next_teacher_action: &'a [T],
    /// Reward `r`.
    pub reward: T,
    /// Safety cost.
    pub cost: T,
    /// `s'` is terminal.
    pub terminated: bool,
    /// The episode was cut at `s'` (time limit); bootstrapping continues.
    pub truncated: bool,
    /// The teacher took over at `s`.
    pub takeover: bool,
    /// The teacher took over at `s'`: the intervention penalty's indicator.
    pub takeover_next: bool,
    /// A takeover began at `s` (taken over at `s`, not at the step before in the
    /// same episode): EGPO counts these as its intervention cost.
    pub takeover_start: bool,
    /// The teacher's action at `s` is a person's (a human teacher), not a program's.
    pub human_action: bool,
    /// A person took `s` over with the takeover key, whatever the rule said (the
    /// human-gated mode of HACO and PVP), not the value rule.
    pub human_takeover: bool,
}

/// Fixed-capacity ring of transitions in column layout.
#[derive(Clone, Debug)]
pub struct ReplayStore<T> {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    len: usize,
    head: usize,
    pushed: u64,
    obs: Vec<T>,
    next_obs: Vec<T>,
    behavior_action: Vec<T>,
    student_action: Vec<T>,
    teacher_action: Vec<T>,
    next_teacher_action: Vec<T>,
    reward: Vec<T>,
    cost: Vec<T>,
    /// Bit 0 terminated, 1 truncated, 2 takeover, 3 takeover_next, 4 takeover_start,
    /// 5 human_action, 6 human_takeover.
    flags: Vec<u8>,
}

const TERMINATED: u8 = 1;
const TRUNCATED: u8 = 2;
const TAKEOVER: u8 = 4;
const TAKEOVER_NEXT: u8 = 8;
const TAKEOVER_START: u8 = 16;
const HUMAN_ACTION: u8 = 32;
const HUMAN_TAKEOVER: u8 = 64;

impl<T: Real> ReplayStore<T> {
    /// An empty store; all memory is allocated here, none later.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] on zero capacity or dimensions.
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> Result<Self> {
        if capacity == 0 || obs_dim == 0 || act_dim == 0 {
            return Err(Error::InvalidConfig(format!(
                "replay store needs positive capacity and dimensions, got {capacity} / {obs_dim} / {act_dim}"
            )));
        }
        Ok(Self {
            obs_dim,
            act_dim,
            capacity,
            len: 0,
            head: 0,
            pushed: 0,
            obs: vec![T::zero(); capacity * obs_dim],
            next_obs: vec![T::zero(); capacity * obs_dim],
            behavior_action: vec![T::zero(); capacity * act_dim],
            student_action: vec![T::zero(); capacity * act_dim],
            teacher_action: vec![T::zero(); capacity * act_dim],
            next_teacher_action: vec![T::zero(); capacity * act_dim],
            reward: vec![T::zero(); capacity],
            cost: vec![T::zero(); capacity],
            flags: vec![0; capacity],
        })
    }

    /// Bytes one transition occupies.
    pub fn bytes_per_transition(obs_dim: usize, act_dim: usize) -> usize {
        std::mem::size_of::<T>() * (2 * obs_dim + 4 * act_dim + 2) + 1
    }

    /// Transitions held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// No transitions held.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Maximum transitions held.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Transitions ever pushed (including overwritten ones).
    pub fn pushed(&self) -> u64 {
        self.pushed
    }

    /// Observation width.
    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    /// Action width.
    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// Appends a transition, overwriting the oldest when full.
    ///
    /// # Errors
    /// [`Error::Shape`] on a wrong length, [`Error::NonFinite`] on NaN or inf;
    /// a rejected transition leaves the store unchanged.
    pub fn push(&mut self, t: &Transition<'_, T>) -> Result<()> {
        let (od, ad) = (self.obs_dim, self.act_dim);
        for (name, v, want) in [
            ("obs", t.obs, od),
            ("next_obs", t.next_obs, od),
            ("behavior_action", t.behavior_action, ad),
            ("student_action", t.student_action, ad),
            ("teacher_action", t.teacher_action, ad),
            ("next_teacher_action", t.next_teacher_action, ad),
        ] {
            if v.len() != want {
                return Err(Error::Shape(format!(
                    "transition {name}: {} values, expected {want}",
                    v.len()
                )));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(Error::NonFinite(format!("transition {name}[{i}]")));
            }
        }
        if !t.reward.is_finite() || !t.cost.is_finite() {
            return Err(Error::NonFinite("transition reward or cost".into()));
        }
        let i = self.head;
        self.obs[i * od..(i + 1) * od].copy_from_slice(t.obs);
        self.next_obs[i * od..(i + 1) * od].copy_from_slice(t.next_obs);
        self.behavior_action[i * ad..(i + 1) * ad].copy_from_slice(t.behavior_action);
        self.student_action[i * ad..(i + 1) * ad].copy_from_slice(t.student_action);
        self.teacher_action[i * ad..(i + 1) * ad].copy_from_slice(t.teacher_action);
        self.next_teacher_action[i * ad..(i + 1) * ad].copy_from_slice(t.next_teacher_action);
        self.reward[i] = t.reward;
        self.cost[i] = t.cost;
        self.flags[i] = [
            (t.terminated, TERMINATED),
            (t.truncated, TRUNCATED),
            (t.takeover, TAKEOVER),
            (t.takeover_next, TAKEOVER_NEXT),
            (t.takeover_start, TAKEOVER_START),
            (t.human_action, HUMAN_ACTION),
            (t.human_takeover, HUMAN_TAKEOVER),
        ]
        .iter()
        .filter(|(on, _)| *on)
        .fold(0, |acc, (_, bit)| acc | bit);
        self.head = (self.head + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
        self.pushed += 1;
        Ok(())
    }

    /// The transition at ring slot `i` (0 = oldest), for inspection.
    pub fn get(&self, i: usize) -> Option<Transition<'_, T>> {
        (i < self.len).then(|| self.slot(self.chronological(i)))
    }

    fn chronological(&self, i: usize) -> usize {
        if self.len < self.capacity {
            i
        } else {
            (self.head + i) % self.capacity
        }
    }

    fn slot(&self, s: usize) -> Transition<'_, T> {
        let (od, ad) = (self.obs_dim, self.act_dim);
        let f = self.flags[s];
        Transition {
            obs: &self.obs[s * od..(s + 1) * od],
            next_obs: &self.next_obs[s * od..(s + 1) * od],
            behavior_action: &self.behavior_action[s * ad..(s + 1) * ad],
            student_action: &self.student_action[s * ad..(s + 1) * ad],
            teacher_action: &self.teacher_action[s * ad..(s + 1) * ad],
            next_teacher_action: &self.next_teacher_action[s * ad..(s + 1) * ad],
            reward: self.reward[s],
            cost: self.cost[s],
            terminated: f & TERMINATED != 0,
            truncated: f & TRUNCATED != 0,
            takeover: f & TAKEOVER != 0,
            takeover_next: f & TAKEOVER_NEXT != 0,
            takeover_start: f & TAKEOVER_START != 0,
            human_action: f & HUMAN_ACTION != 0,
            human_takeover: f & HUMAN_TAKEOVER != 0,
        }
    }

    /// Fills `batch` (its `size` rows; buffers resized only if too small) with
    /// transitions drawn uniformly with replacement.
    ///
    /// # Errors
    /// [`Error::Shape`] when the store is empty.
    pub fn sample(&self, rng: &mut impl Rng, batch: &mut Batch<T>) -> Result<()> {
        if self.len == 0 {
            return Err(Error::Shape("cannot sample an empty replay store".into()));
        }
        let (od, ad, n) = (self.obs_dim, self.act_dim, batch.size);
        if batch.obs_dim != od || batch.act_dim != ad || batch.obs.len() != n * od {
            *batch = Batch::zeros(n, od, ad);
        }
        for r in 0..n {
            // Draw a position in age order, so a restored (linearised) store
            // samples exactly what the original would have.
            let s = self.chronological(rng.random_range(0..self.len));
            batch.obs[r * od..(r + 1) * od].copy_from_slice(&self.obs[s * od..(s + 1) * od]);
            batch.next_obs[r * od..(r + 1) * od]
                .copy_from_slice(&self.next_obs[s * od..(s + 1) * od]);
            batch.action[r * ad..(r + 1) * ad]
                .copy_from_slice(&self.behavior_action[s * ad..(s + 1) * ad]);
            batch.next_teacher_action[r * ad..(r + 1) * ad]
                .copy_from_slice(&self.next_teacher_action[s * ad..(s + 1) * ad]);
            batch.student_action[r * ad..(r + 1) * ad]
                .copy_from_slice(&self.student_action[s * ad..(s + 1) * ad]);
            batch.reward[r] = self.reward[s];
            batch.cost[r] = self.cost[s];
            let f = self.flags[s];
            let flag = |bit: u8| if f & bit != 0 { T::one() } else { T::zero() };
            batch.terminated[r] = flag(TERMINATED);
            batch.takeover_next[r] = flag(TAKEOVER_NEXT);
            batch.takeover[r] = flag(TAKEOVER);
            batch.takeover_start[r] = flag(TAKEOVER_START);
        }
        Ok(())
    }

    /// Writes the held transitions, oldest first, to a safetensors file (atomically).
    ///
    /// # Errors
    /// [`Error::Io`] / [`Error::Format`] when the file cannot be written.
    pub fn save(&self, path: &Path) -> Result<()> {
        let (od, ad) = (self.obs_dim, self.act_dim);
        let columns = [
            self.column("obs", &self.obs, od, T::DTYPE),
            self.column("next_obs", &self.next_obs, od, T::DTYPE),
            self.column("behavior_action", &self.behavior_action, ad, T::DTYPE),
            self.column("student_action", &self.student_action, ad, T::DTYPE),
            self.column("teacher_action", &self.teacher_action, ad, T::DTYPE),
            self.column(
                "next_teacher_action",
                &self.next_teacher_action,
                ad,
                T::DTYPE,
            ),
            self.column("reward", &self.reward, 1, T::DTYPE),
            self.column("cost", &self.cost, 1, T::DTYPE),
            self.column("flags", &self.flags, 1, Dtype::U8),
        ];
        let meta = HashMap::from([
            ("format".to_string(), "ts2c-replay-v1".to_string()),
            ("obs_dim".to_string(), od.to_string()),
            ("act_dim".to_string(), ad.to_string()),
            ("pushed".to_string(), self.pushed.to_string()),
        ]);
        let tmp = path.with_extension("tmp");
        safetensors::serialize_to_file(columns.iter().map(|c| (c.name, c)), Some(meta), &tmp)
            .map_err(|e| crate::checkpoint::write_error(&tmp, e))?;
        // The same transitions make the same file, as checkpoints do.
        if let Err(e) = crate::checkpoint::sort_metadata_in_file(&tmp) {
            let _ = std::fs::remove_file(&tmp);
            return Err(e);
        }
        std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
    }

    fn column<'a, U: bytemuck::Pod>(
        &self,
        name: &'static str,
        data: &'a [U],
        width: usize,
        dtype: Dtype,
    ) -> Column<'a> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let row = width * std::mem::size_of::<U>();
        let (first, second) = if self.len < self.capacity {
            (&bytes[..self.len * row], &bytes[..0])
        } else {
            (&bytes[self.head * row..], &bytes[..self.head * row])
        };
        Column {
            name,
            dtype,
            shape: if width == 1 {
                vec![self.len]
            } else {
                vec![self.len, width]
            },
            parts: [first, second],
        }
    }

    /// Restores a file written by [`ReplayStore::save`] into a store of `capacity`;
    /// when the file holds more, the newest `capacity` transitions are kept.
    ///
    /// # Errors
    /// [`Error::Io`] when unreadable, [`Error::Format`] when malformed or of another dtype.
    pub fn load(path: &Path, capacity: usize) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
        Self::from_bytes(&bytes, capacity, &path.display().to_string())
    }

    /// Restores the bytes of a file written by [`ReplayStore::save`] (named
    /// `what` in errors) into a store of `capacity`.
    ///
    /// # Errors
    /// [`Error::Format`] when malformed or of another dtype.
    pub fn from_bytes(bytes: &[u8], capacity: usize, what: &str) -> Result<Self> {
        let bad = |msg: String| Error::Format(format!("{what}: {msg}"));
        let (_, header) =
            safetensors::SafeTensors::read_metadata(bytes).map_err(|e| bad(e.to_string()))?;
        let meta = header.metadata().clone().unwrap_or_default();
        if meta.get("format").map(String::as_str) != Some("ts2c-replay-v1") {
            return Err(bad("not a ts2c replay file".into()));
        }
        let num = |k: &str| -> Result<usize> {
            meta.get(k)
                .and_then(|v| v.parse().ok())
                .ok_or_else(|| bad(format!("metadata {k} missing")))
        };
        let (od, ad) = (num("obs_dim")?, num("act_dim")?);
        let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| bad(e.to_string()))?;
        let mut store = Self::new(od, ad, capacity)?;
        let read =
            |name: &str, dtype: Dtype, width: usize, elem: usize| -> Result<(usize, Vec<u8>)> {
                let t = st.tensor(name).map_err(|e| bad(format!("{name}: {e}")))?;
                if t.dtype() != dtype {
                    return Err(bad(format!(
                        "{name} is {:?}, expected {dtype:?}",
                        t.dtype()
                    )));
                }
                let rows = t.data().len() / (width * elem);
                if rows * width * elem != t.data().len() {
                    return Err(bad(format!("{name} is not whole rows of {width}")));
                }
                Ok((rows, t.data().to_vec()))
            };
        let s = std::mem::size_of::<T>();
        let (rows, _) = read("reward", T::DTYPE, 1, s)?;
        let keep = rows.min(capacity);
        let skip = rows - keep;
        let fill =
            |name: &str, dst: &mut [u8], width: usize, dtype: Dtype, elem: usize| -> Result<()> {
                let (r, data) = read(name, dtype, width, elem)?;
                if r != rows {
                    return Err(bad(format!("{name} has {r} rows, reward has {rows}")));
                }
                let row = width * elem;
                dst[..keep * row].copy_from_slice(&data[skip * row..]);
                Ok(())
            };
        fill(
            "obs",
            bytemuck::cast_slice_mut(&mut store.obs),
            od,
            T::DTYPE,
            s,
        )?;
        fill(
            "next_obs",
            bytemuck::cast_slice_mut(&mut store.next_obs),
            od,
            T::DTYPE,
            s,
        )?;
        fill(
            "behavior_action",
            bytemuck::cast_slice_mut(&mut store.behavior_action),
            ad,
            T::DTYPE,
            s,
        )?;
        fill(
            "student_action",
            bytemuck::cast_slice_mut(&mut store.student_action),
            ad,
            T::DTYPE,
            s,
        )?;
        fill(
            "teacher_action",
            bytemuck::cast_slice_mut(&mut store.teacher_action),
            ad,
            T::DTYPE,
            s,
        )?;
        fill(
            "next_teacher_action",
            bytemuck::cast_slice_mut(&mut store.next_teacher_action),
            ad,
            T::DTYPE,
            s,
        )?;
        fill(
            "reward",
            bytemuck::cast_slice_mut(&mut store.reward),
            1,
            T::DTYPE,
            s,
        )?;
        fill(
            "cost",
            bytemuck::cast_slice_mut(&mut store.cost),
            1,
            T::DTYPE,
            s,
        )?;
        fill("flags", &mut store.flags, 1, Dtype::U8, 1)?;
        store.len = keep;
        store.head = keep % capacity;
        store.pushed = num("pushed")? as u64;
        Ok(store)
    }
}

/// A column in chronological order, as up to two slices of the ring; joined only
/// when the writer asks for its bytes, so saving holds one column's copy at a time.
struct Column<'a> {
    name: &'static str,
    dtype: Dtype,
    shape: Vec<usize>,
    parts: [&'a [u8]; 2],
}

impl View for &Column<'_> {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        if self.parts[1].is_empty() {
            Cow::Borrowed(self.parts[0])
        } else {
            Cow::Owned([self.parts[0], self.parts[1]].concat())
        }
    }
    fn data_len(&self) -> usize {
        self.parts[0].len() + self.parts[1].len()
    }
}
