//! Checkpoints restore bit-identical students and ensembles, training included.

use ts2c_core::{Batch, Checkpoint, EnsembleConfig, NextAction, QEnsemble, Sac, SacConfig};

fn small_sac() -> SacConfig {
    SacConfig {
        hidden: vec![16, 16],
        batch_size: 8,
        ..SacConfig::default()
    }
}

fn batch() -> Batch<f32> {
    let mut b = Batch::zeros(8, 3, 1);
    for (i, v) in b.obs.iter_mut().enumerate() {
        *v = (i as f32 * 0.37).sin();
    }
    for (i, v) in b.next_obs.iter_mut().enumerate() {
        *v = (i as f32 * 0.21).cos();
    }
    for (i, v) in b.action.iter_mut().enumerate() {
        *v = (i as f32 * 0.5).sin();
    }
    for (i, v) in b.reward.iter_mut().enumerate() {
        *v = -(i as f32) * 0.1;
    }
    b.takeover_next[3] = 1.0;
    b
}

#[test]
fn sac_checkpoint_round_trip_is_bit_identical() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("student.safetensors");
    let b = batch();
    let mut sac: Sac<f32> = Sac::new(3, 1, small_sac(), 7).unwrap();
    for _ in 0..5 {
        sac.update(&b).unwrap();
    }
    let mut ck = Checkpoint::default();
    sac.save_into(&mut ck, "student");
    ck.save(&path).unwrap();

    let mut restored: Sac<f32> = Sac::new(3, 1, small_sac(), 999).unwrap();
    restored
        .restore_from(&Checkpoint::load(&path).unwrap(), "student")
        .unwrap();
    assert_eq!(restored.updates, 5);
    assert_eq!(restored.actor.net.params(), sac.actor.net.params());
    // Continuing training from the checkpoint reproduces the original run exactly.
    for _ in 0..3 {
        let s1 = sac.update(&b).unwrap();
        let s2 = restored.update(&b).unwrap();
        assert_eq!(s1, s2);
    }
    assert_eq!(restored.actor.net.params(), sac.actor.net.params());
    for i in 0..2 {
        assert_eq!(
            restored.critics[i].target.params(),
            sac.critics[i].target.params()
        );
    }
    // A student of another shape is refused.
    let mut other: Sac<f32> = Sac::new(4, 1, small_sac(), 0).unwrap();
    assert!(other.restore_from(&ck, "student").is_err());
}

#[test]
fn policy_file_holds_layers_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("policy.safetensors");
    let sac: Sac<f32> = Sac::new(3, 1, small_sac(), 1).unwrap();
    sac.save_policy(&path).unwrap();
    let ck = Checkpoint::load(&path).unwrap();
    let names: Vec<&str> = ck.names().collect();
    assert_eq!(
        names,
        [
            "policy.0.bias",
            "policy.0.weight",
            "policy.1.bias",
            "policy.1.weight",
            "policy.2.bias",
            "policy.2.weight"
        ]
    );
    let w: Vec<f32> = ck.get("policy.2.weight", 2 * 16).unwrap();
    let loaded: ts2c_core::SquashedGaussian<f32> =
        ts2c_core::SquashedGaussian::load(&path).unwrap();
    assert_eq!(loaded.net, sac.actor.net, "load_policy gives the same net");
    let shape = sac.actor.net.shape();
    assert_eq!(
        &w[..],
        &shape.to_torch_layout(sac.actor.net.params())[shape.weight_range(2)]
    );
}

#[test]
fn ensemble_checkpoint_round_trip_is_bit_identical() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ensemble.safetensors");
    let config = EnsembleConfig {
        members: 3,
        hidden: vec![8],
        ..EnsembleConfig::default()
    };
    let b = batch();
    let mut teacher = |_: &[f32], n: usize, out: &mut [f32]| out[..n].fill(0.25);
    let mut ens: QEnsemble<f32> = QEnsemble::new(3, 1, config.clone(), 3).unwrap();
    ens.update(&b, NextAction::Teacher(&mut teacher)).unwrap();
    let mut ck = Checkpoint::default();
    ens.save_into(&mut ck, "teacher_q");
    ck.save(&path).unwrap();
    let mut back: QEnsemble<f32> = QEnsemble::new(3, 1, config, 11).unwrap();
    back.restore_from(&Checkpoint::load(&path).unwrap(), "teacher_q")
        .unwrap();
    let s1 = ens.update(&b, NextAction::Teacher(&mut teacher)).unwrap();
    let s2 = back.update(&b, NextAction::Teacher(&mut teacher)).unwrap();
    assert_eq!(s1, s2, "same noise and weights after restore");
}
