//! Every branch of every intervention rule, on ensembles whose Q-values are set by hand.

use ts2c_core::intervention::egpo_margin;
use ts2c_core::{Branch, DecisionQuery, EnsembleConfig, QEnsemble, RuleConfig, TeacherGaussian};

/// An ensemble over obs 1, act 1 whose member i computes `Q_i(s, a) = slope_i (a + 10) + offset_i`
/// (one hidden ReLU unit that is always active for a in [-1, 1]).
fn linear_ensemble(slopes: &[f64], offsets: &[f64]) -> QEnsemble<f64> {
    let config = EnsembleConfig {
        members: slopes.len(),
        hidden: vec![1],
        ..EnsembleConfig::default()
    };
    let mut ens = QEnsemble::new(1, 1, config, 0).unwrap();
    for (m, (&c, &d)) in ens.members.iter_mut().zip(slopes.iter().zip(offsets)) {
        // layer 0: w [1, 2] = [0 (obs), 1 (action)], b = 10; layer 1: w = c, b = d.
        m.net.params_mut().copy_from_slice(&[0.0, 1.0, 10.0, c, d]);
    }
    ens
}

fn query<'a>(obs: &'a [f64], student: &'a [f64], teacher: &'a [f64]) -> DecisionQuery<'a, f64> {
    DecisionQuery {
        batch: obs.len(),
        obs,
        student_action: student,
        teacher_action: teacher,
        student_samples: None,
        teacher_samples: None,
        teacher_gaussian: None,
    }
}

#[test]
fn ts2c_value_gap_uncertainty_and_student_branches() {
    let mut rule = RuleConfig::ts2c().build::<f64>().unwrap();
    let mut out = Vec::new();
    // Equal offsets: Q_t - Q_s = 10 (a_t - a_s), variance 0.
    let mut ens = linear_ensemble(&[10.0, 10.0], &[0.0, 0.0]);
    rule.decide(
        &mut ens,
        &query(&[0.0, 0.0], &[0.0, 0.1], &[0.5, 0.15]),
        &mut out,
    )
    .unwrap();
    assert_eq!(out[0].branch, Branch::ValueGap);
    assert!(out[0].takeover);
    assert!((out[0].mean_dq.unwrap() - 5.0).abs() < 1e-9);
    assert_eq!(out[1].branch, Branch::Student, "gap 0.5 < eps1");
    assert!(!out[1].takeover);
    // Offsets 0 and 10: var_i Q_i(s, a_s) = 25 > eps2 even with no value gap.
    let mut ens = linear_ensemble(&[1.0, 1.0], &[0.0, 10.0]);
    rule.decide(&mut ens, &query(&[0.0], &[0.2], &[0.2]), &mut out)
        .unwrap();
    assert_eq!(out[0].branch, Branch::Uncertainty);
    assert!((out[0].q_student_var.unwrap() - 25.0).abs() < 1e-9);
    // A student better than the teacher keeps control (negative gap).
    let mut ens = linear_ensemble(&[10.0, 10.0], &[0.0, 0.0]);
    rule.decide(&mut ens, &query(&[0.0], &[0.9], &[0.0]), &mut out)
        .unwrap();
    assert_eq!(out[0].branch, Branch::Student);
    assert!(out[0].mean_dq.unwrap() < 0.0);
}

#[test]
fn ts2c_k_sample_estimates() {
    let mut rule = RuleConfig::Ts2c {
        eps1: 1.2,
        eps2: 2.5,
        samples: 2,
    }
    .build::<f64>()
    .unwrap();
    let mut ens = linear_ensemble(&[10.0, 10.0], &[0.0, 0.0]);
    let mut out = Vec::new();
    let (teacher_samples, student_samples) = ([0.5, 0.3], [0.0, 0.2]);
    let mut q = query(&[0.0], &[0.0], &[0.0]);
    assert!(
        rule.decide(&mut ens, &q, &mut out).is_err(),
        "samples required"
    );
    q.teacher_samples = Some(&teacher_samples);
    q.student_samples = Some(&student_samples);
    rule.decide(&mut ens, &q, &mut out).unwrap();
    // E_t a = 0.4, E_s a = 0.1 -> gap 3.
    assert!((out[0].mean_dq.unwrap() - 3.0).abs() < 1e-9);
    assert_eq!(out[0].branch, Branch::ValueGap);
}

#[test]
fn action_rule_branches() {
    let mut rule = RuleConfig::action().build::<f64>().unwrap();
    let mut ens = linear_ensemble(&[1.0], &[0.0]);
    let mut out = Vec::new();
    rule.decide(
        &mut ens,
        &query(&[0.0, 0.0], &[0.3, 0.3], &[0.3, -0.7]),
        &mut out,
    )
    .unwrap();
    let peak = 1.0 / (0.2 * (2.0 * std::f64::consts::PI).sqrt());
    assert_eq!(out[0].branch, Branch::Student);
    assert!((out[0].action_density.unwrap() - peak).abs() < 1e-12);
    assert_eq!(out[1].branch, Branch::ActionUnlikely, "5 std away");
    assert!(out[1].takeover);
    // A wide stochastic teacher tolerates the same gap.
    let (mean, std) = ([0.0, 0.0], [2.0, 2.0]);
    let mut q = query(&[0.0, 0.0], &[0.3, 0.3], &[0.3, -0.7]);
    q.teacher_gaussian = Some(TeacherGaussian {
        mean: &mean,
        std: &std,
    });
    rule.decide(&mut ens, &q, &mut out).unwrap();
    assert_eq!(out[1].branch, Branch::Student);
}

#[test]
fn egpo_rule_judges_the_student_under_the_teachers_own_gaussian() {
    let mut rule = RuleConfig::egpo().build::<f64>().unwrap();
    let mut ens = linear_ensemble(&[1.0], &[0.0]);
    let mut out = Vec::new();
    // Student actions tanh(0.1) and tanh(1.5); the teacher's Gaussian N(0, 0.5^2)
    // before its squash; the teacher's sampled action plays no part.
    let student = [0.1f64.tanh(), 1.5f64.tanh()];
    let mut q = query(&[0.0, 0.0], &student, &[0.9, 0.9]);
    assert!(
        rule.decide(&mut ens, &q, &mut out).is_err(),
        "the teacher's distribution is required"
    );
    let (mean, std) = ([0.0, 0.0], [0.5, 0.5]);
    q.teacher_gaussian = Some(TeacherGaussian {
        mean: &mean,
        std: &std,
    });
    rule.decide(&mut ens, &q, &mut out).unwrap();
    let pdf =
        |u: f64| (-0.5 * (u / 0.5).powi(2)).exp() / (0.5 * (2.0 * std::f64::consts::PI).sqrt());
    assert!((out[0].action_density.unwrap() - pdf(0.1)).abs() < 1e-9);
    assert!((out[1].action_density.unwrap() - pdf(1.5)).abs() < 1e-9);
    assert_eq!(out[0].branch, Branch::Student, "density 0.78 >= 0.05");
    assert_eq!(
        out[1].branch,
        Branch::ActionUnlikely,
        "density 0.009 < 0.05"
    );
    assert!(out[1].takeover && !out[0].takeover);
}

#[test]
fn egpos_margin_is_where_the_teachers_density_meets_the_threshold() {
    let mut rule = RuleConfig::egpo().build::<f64>().unwrap();
    // Two action dims; EGPO's switch never evaluates the ensemble.
    let config = EnsembleConfig {
        members: 1,
        hidden: vec![1],
        ..EnsembleConfig::default()
    };
    let mut ens = QEnsemble::<f64>::new(1, 2, config, 0).unwrap();
    let mut out = Vec::new();
    for std in [[0.3, 0.5], [0.1, 0.9], [0.6, 0.6]] {
        let d = egpo_margin(&std, 0.95).expect("a peak above 0.05");
        // A student at the teacher's mean + d in both dims sits on the threshold
        // (a hair inside: not unlikely; a hair outside: unlikely).
        let mean = [0.2, -0.4];
        for (shift, unlikely) in [(d * (1.0 - 1e-6), false), (d * (1.0 + 1e-6), true)] {
            let student = [(mean[0] + shift).tanh(), (mean[1] + shift).tanh()];
            let mut q = query(&[0.0], &student, &[0.0, 0.0]);
            q.teacher_gaussian = Some(TeacherGaussian {
                mean: &mean,
                std: &std,
            });
            rule.decide(&mut ens, &q, &mut out).unwrap();
            assert!(
                (out[0].action_density.unwrap() - 0.05).abs() < 1e-4,
                "{std:?}"
            );
            assert_eq!(out[0].takeover, unlikely, "{std:?} shift {shift}");
        }
    }
    // Two dims of std 1.0: the peak density 1 / (2 pi) = 0.16 leaves room; of std
    // 1.8, 0.049 < 0.05: even the teacher's own mean action is taken over.
    assert!(egpo_margin(&[1.0, 1.0], 0.95).is_some());
    assert_eq!(egpo_margin(&[1.8, 1.8], 0.95), None);
}

#[test]
fn importance_rule_branches() {
    let mut rule = RuleConfig::importance().build::<f64>().unwrap();
    let mut ens = linear_ensemble(&[10.0, 10.0], &[0.0, 0.0]);
    let mut out = Vec::new();
    let mut q = query(&[0.0, 0.0], &[0.0, 0.0], &[0.0, 0.0]);
    assert!(
        rule.decide(&mut ens, &q, &mut out).is_err(),
        "samples required"
    );
    // State 0: teacher samples 0.0 and 0.5 (range 5); state 1: 0.0 and 0.1 (range 1).
    let samples = [0.0, 0.5, 0.0, 0.1];
    q.teacher_samples = Some(&samples);
    rule.decide(&mut ens, &q, &mut out).unwrap();
    assert_eq!(out[0].branch, Branch::ValueRange);
    assert!((out[0].q_range.unwrap() - 5.0).abs() < 1e-9);
    assert_eq!(out[1].branch, Branch::Student);
}

#[test]
fn none_and_always_rules() {
    let mut ens = linear_ensemble(&[1.0], &[0.0]);
    let mut out = Vec::new();
    let q = query(&[0.0, 1.0], &[0.0, 0.0], &[1.0, 1.0]);
    RuleConfig::None
        .build::<f64>()
        .unwrap()
        .decide(&mut ens, &q, &mut out)
        .unwrap();
    assert!(
        out.iter()
            .all(|d| !d.takeover && d.branch == Branch::Student)
    );
    RuleConfig::Always
        .build::<f64>()
        .unwrap()
        .decide(&mut ens, &q, &mut out)
        .unwrap();
    assert!(out.iter().all(|d| d.takeover && d.branch == Branch::Always));
}

#[test]
fn malformed_queries_are_rejected() {
    let mut rule = RuleConfig::ts2c().build::<f64>().unwrap();
    let mut ens = linear_ensemble(&[1.0], &[0.0]);
    let mut out = Vec::new();
    assert!(
        rule.decide(&mut ens, &query(&[0.0, 0.0], &[0.0], &[0.0, 0.0]), &mut out)
            .is_err()
    );
    assert!(
        RuleConfig::Ts2c {
            eps1: f64::NAN,
            eps2: 1.0,
            samples: 0
        }
        .build::<f64>()
        .is_err()
    );
}

/// A batch is decided as its states would be one by one: the arbiter decides a
/// worker's envs together, the analysis of a run (`ts2c teacher values`) one state
/// at a time, and the two must agree.
#[test]
fn a_batch_is_decided_as_its_states_one_by_one() {
    use rand::{Rng, SeedableRng};
    let (obs_dim, act_dim, batch) = (7, 2, 9);
    let config = EnsembleConfig {
        members: 5,
        hidden: vec![32, 32],
        ..EnsembleConfig::default()
    };
    let mut ens = QEnsemble::<f32>::new(obs_dim, act_dim, config, 3).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut draw = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0..1.0)).collect() };
    let (obs, student, teacher) = (
        draw(batch * obs_dim),
        draw(batch * act_dim),
        draw(batch * act_dim),
    );
    // Thresholds at the batch's medians, so both branches and the student's occur.
    let mut probe = RuleConfig::ts2c().build::<f32>().unwrap();
    let mut all = Vec::new();
    let whole = DecisionQuery {
        batch,
        obs: &obs,
        student_action: &student,
        teacher_action: &teacher,
        student_samples: None,
        teacher_samples: None,
        teacher_gaussian: None,
    };
    probe.decide(&mut ens, &whole, &mut all).unwrap();
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let config = RuleConfig::Ts2c {
        eps1: median(all.iter().map(|d| d.mean_dq.unwrap()).collect()),
        eps2: median(all.iter().map(|d| d.q_student_var.unwrap()).collect()),
        samples: 0,
    };
    let mut rule = config.build::<f32>().unwrap();
    rule.decide(&mut ens, &whole, &mut all).unwrap();
    let mut one = Vec::new();
    for (i, b) in all.iter().enumerate() {
        let (o, a) = (
            i * obs_dim..(i + 1) * obs_dim,
            i * act_dim..(i + 1) * act_dim,
        );
        let single = DecisionQuery {
            batch: 1,
            obs: &obs[o],
            student_action: &student[a.clone()],
            teacher_action: &teacher[a],
            ..whole
        };
        rule.decide(&mut ens, &single, &mut one).unwrap();
        let s = &one[0];
        assert_eq!(b.branch, s.branch, "state {i}");
        for (x, y) in [
            (b.mean_dq, s.mean_dq),
            (b.q_student_var, s.q_student_var),
            (b.q_teacher_mean, s.q_teacher_mean),
        ] {
            let (x, y) = (x.unwrap(), y.unwrap());
            assert!(
                (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
                "state {i}: {x} vs {y}"
            );
        }
    }
    let branches: std::collections::BTreeSet<_> =
        all.iter().map(|d| format!("{:?}", d.branch)).collect();
    assert!(branches.len() >= 2, "{branches:?}");
}
