//! Replay store: wraparound, uniform sampling, validation, save/restore.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ts2c_core::{Batch, ReplayStore, Transition};

/// Pushes transition number `i` (obs = [i, -i], reward = i, takeover_next on odd i,
/// takeover on even i, a takeover start every sixth, a person's action every
/// fourth and a person's takeover every eighth, student action i / 100).
fn push(store: &mut ReplayStore<f32>, i: usize) {
    let x = i as f32;
    store
        .push(&Transition {
            obs: &[x, -x],
            next_obs: &[x + 1.0, -x - 1.0],
            behavior_action: &[x * 0.01],
            student_action: &[x * 0.01 + 0.5],
            teacher_action: &[0.2],
            next_teacher_action: &[x * 0.02],
            reward: x,
            cost: if i.is_multiple_of(3) { 1.0 } else { 0.0 },
            terminated: i.is_multiple_of(5),
            truncated: i.is_multiple_of(7),
            takeover: i.is_multiple_of(2),
            takeover_next: !i.is_multiple_of(2),
            takeover_start: i.is_multiple_of(6),
            human_action: i.is_multiple_of(4),
            human_takeover: i.is_multiple_of(8),
        })
        .unwrap();
}

#[test]
fn ring_wraps_and_keeps_the_newest() {
    let mut store = ReplayStore::new(2, 1, 4).unwrap();
    for i in 0..10 {
        push(&mut store, i);
    }
    assert_eq!(store.len(), 4);
    assert_eq!(store.pushed(), 10);
    let rewards: Vec<f32> = (0..4).map(|i| store.get(i).unwrap().reward).collect();
    assert_eq!(
        rewards,
        [6.0, 7.0, 8.0, 9.0],
        "oldest first after wraparound"
    );
    assert!(store.get(4).is_none());
    let t = store.get(3).unwrap();
    assert_eq!(t.obs, &[9.0, -9.0]);
    assert!(t.takeover_next && !t.takeover && t.truncated == (9usize.is_multiple_of(7)));
}

#[test]
fn sampling_is_uniform_chi_square() {
    let n = 50;
    let mut store = ReplayStore::new(2, 1, n).unwrap();
    for i in 0..n + 17 {
        push(&mut store, i); // wraps: holds 17..67
    }
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let mut batch = Batch::zeros(1000, 2, 1);
    let mut counts = vec![0usize; n];
    for _ in 0..100 {
        store.sample(&mut rng, &mut batch).unwrap();
        for r in 0..batch.size {
            let i = batch.reward[r] as usize;
            assert!(
                (17..17 + n).contains(&i),
                "sampled an overwritten transition {i}"
            );
            assert_eq!(
                batch.obs[2 * r],
                i as f32,
                "columns of one row stay together"
            );
            assert_eq!(batch.next_teacher_action[r], i as f32 * 0.02);
            assert_eq!(
                batch.takeover_next[r],
                if !i.is_multiple_of(2) { 1.0 } else { 0.0 }
            );
            assert_eq!(
                batch.terminated[r],
                if i.is_multiple_of(5) { 1.0 } else { 0.0 }
            );
            let flag = |on: bool| if on { 1.0 } else { 0.0 };
            assert_eq!(batch.takeover[r], flag(i.is_multiple_of(2)));
            assert_eq!(batch.takeover_start[r], flag(i.is_multiple_of(6)));
            assert_eq!(batch.student_action[r], i as f32 * 0.01 + 0.5);
            counts[i - 17] += 1;
        }
    }
    let expected = 100_000.0 / n as f64;
    let chi2: f64 = counts
        .iter()
        .map(|&c| (c as f64 - expected).powi(2) / expected)
        .sum();
    // 49 degrees of freedom: the 0.999 quantile is 85.35.
    assert!(chi2 < 85.35, "chi-square {chi2} rejects uniform sampling");
}

#[test]
fn rejects_bad_transitions_and_stays_clean() {
    let mut store: ReplayStore<f32> = ReplayStore::new(2, 1, 4).unwrap();
    let good = Transition {
        obs: &[0.0, 0.0],
        next_obs: &[0.0, 0.0],
        behavior_action: &[0.0],
        student_action: &[0.0],
        teacher_action: &[0.0],
        next_teacher_action: &[0.0],
        reward: 0.0,
        cost: 0.0,
        terminated: false,
        truncated: false,
        takeover: false,
        takeover_next: false,
        takeover_start: false,
        human_action: false,
        human_takeover: false,
    };
    assert!(
        store
            .push(&Transition {
                obs: &[f32::NAN, 0.0],
                ..good
            })
            .is_err()
    );
    assert!(
        store
            .push(&Transition {
                reward: f32::INFINITY,
                ..good
            })
            .is_err()
    );
    assert!(
        store
            .push(&Transition {
                behavior_action: &[0.0, 1.0],
                ..good
            })
            .is_err()
    );
    assert!(store.is_empty());
    assert!(
        store
            .sample(
                &mut ChaCha8Rng::seed_from_u64(0),
                &mut Batch::zeros(1, 2, 1)
            )
            .is_err()
    );
    store.push(&good).unwrap();
    assert_eq!(store.len(), 1);
}

#[test]
fn the_same_transitions_save_to_the_same_bytes() {
    // The safetensors crate writes metadata in a `HashMap`'s random order, a
    // new one per save: eight saves agree only when the order is fixed.
    let dir = tempfile::tempdir().unwrap();
    let mut store = ReplayStore::new(2, 1, 6).unwrap();
    for i in 0..9 {
        push(&mut store, i);
    }
    let saved: Vec<Vec<u8>> = (0..8)
        .map(|k| {
            let path = dir.path().join(format!("replay-{k}.safetensors"));
            store.save(&path).unwrap();
            std::fs::read(&path).unwrap()
        })
        .collect();
    assert!(saved.iter().all(|bytes| bytes == &saved[0]));
    let header_len = u64::from_le_bytes(saved[0][..8].try_into().unwrap()) as usize;
    let header = std::str::from_utf8(&saved[0][8..8 + header_len]).unwrap();
    assert!(
        header.starts_with(
            r#"{"__metadata__":{"act_dim":"1","format":"ts2c-replay-v1","obs_dim":"2","pushed":"9"},"#
        ),
        "{header}"
    );
    let back: ReplayStore<f32> = ReplayStore::from_bytes(&saved[0], 6, "the first save").unwrap();
    assert_eq!((back.len(), back.pushed()), (6, 9));
}

#[test]
fn save_and_restore_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("replay.safetensors");
    let mut store = ReplayStore::new(2, 1, 6).unwrap();
    for i in 0..9 {
        push(&mut store, i);
    }
    store.save(&path).unwrap();
    let back: ReplayStore<f32> = ReplayStore::load(&path, 6).unwrap();
    assert_eq!(back.len(), 6);
    assert_eq!(back.pushed(), 9);
    for i in 0..6 {
        let (a, b) = (store.get(i).unwrap(), back.get(i).unwrap());
        assert_eq!(
            (a.obs, a.next_obs, a.behavior_action),
            (b.obs, b.next_obs, b.behavior_action)
        );
        assert_eq!(
            (
                a.reward,
                a.cost,
                a.terminated,
                a.truncated,
                a.takeover,
                a.takeover_next
            ),
            (
                b.reward,
                b.cost,
                b.terminated,
                b.truncated,
                b.takeover,
                b.takeover_next
            )
        );
        // The marks of a person's part survive too (stored as pushed: i = i + 3).
        assert_eq!(
            (b.human_action, b.human_takeover),
            ((i + 3).is_multiple_of(4), (i + 3).is_multiple_of(8))
        );
        assert_eq!(
            (a.human_action, a.human_takeover),
            (b.human_action, b.human_takeover)
        );
    }
    // Sampling a restored store with the same seed gives the same batch.
    let (mut b1, mut b2) = (Batch::zeros(8, 2, 1), Batch::zeros(8, 2, 1));
    store
        .sample(&mut ChaCha8Rng::seed_from_u64(1), &mut b1)
        .unwrap();
    back.sample(&mut ChaCha8Rng::seed_from_u64(1), &mut b2)
        .unwrap();
    assert_eq!(b1, b2);
    // A smaller store keeps the newest; an f64 store refuses an f32 file.
    let small: ReplayStore<f32> = ReplayStore::load(&path, 2).unwrap();
    assert_eq!(
        (small.get(0).unwrap().reward, small.get(1).unwrap().reward),
        (7.0, 8.0)
    );
    assert!(ReplayStore::<f64>::load(&path, 6).is_err());
    assert_eq!(ReplayStore::<f32>::bytes_per_transition(259, 2), 2113);
    assert_eq!(ReplayStore::<f32>::bytes_per_transition(3, 1), 49);
}
