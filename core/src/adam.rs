//! Adam, with torch.optim.Adam's exact order of operations.

use crate::real::Real;

/// Adam hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamConfig {
    /// Learning rate. Default 1e-4 (the paper's table).
    pub lr: f64,
    /// First-moment decay beta1. Default 0.9.
    pub beta1: f64,
    /// Second-moment decay beta2. Default 0.999.
    pub beta2: f64,
    /// Denominator epsilon. Default 1e-8.
    pub eps: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam state for one flat parameter vector: moments `m`, `v` and step count `t`.
#[derive(Clone, Debug, PartialEq)]
pub struct Adam<T> {
    /// Hyper-parameters.
    pub config: AdamConfig,
    /// Steps taken so far.
    pub t: u64,
    /// First moment estimate.
    pub m: Vec<T>,
    /// Second moment estimate.
    pub v: Vec<T>,
}

impl<T: Real> Adam<T> {
    /// Fresh state (zero moments) for `n` parameters.
    pub fn new(config: AdamConfig, n: usize) -> Self {
        Self {
            config,
            t: 0,
            m: vec![T::zero(); n],
            v: vec![T::zero(); n],
        }
    }

    /// One step: `m = lerp(m, g, 1-b1)`, `v = b2 v + (1-b2) g^2`,
    /// `p -= lr/(1-b1^t) * m / (sqrt(v)/sqrt(1-b2^t) + eps)`, as torch computes it.
    pub fn step(&mut self, params: &mut [T], grads: &[T]) {
        assert_eq!(
            params.len(),
            self.m.len(),
            "Adam state sized for another net"
        );
        assert_eq!(
            params.len(),
            grads.len(),
            "gradient length differs from parameters"
        );
        self.t += 1;
        let c = &self.config;
        let t = self.t as i32;
        let w1 = T::of(1.0 - c.beta1);
        let b2 = T::of(c.beta2);
        let one_minus_b2 = T::of(1.0 - c.beta2);
        let step_size = T::of(c.lr / (1.0 - c.beta1.powi(t)));
        let bc2_sqrt = T::of((1.0 - c.beta2.powi(t)).sqrt());
        let eps = T::of(c.eps);
        for (((p, &g), m), v) in params
            .iter_mut()
            .zip(grads)
            .zip(&mut self.m)
            .zip(&mut self.v)
        {
            *m = *m + w1 * (g - *m);
            *v = *v * b2 + one_minus_b2 * g * g;
            let denom = v.sqrt() / bc2_sqrt + eps;
            *p = *p - step_size * (*m / denom);
        }
    }
}
