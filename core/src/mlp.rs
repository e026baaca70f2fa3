//! Multi-layer perceptrons with ReLU hidden layers, their backward pass and torch-style init.
//!
//! Written by hand over a GEMM crate rather than on a tensor framework: a
//! measured comparison on the target machine (docs/benchmarks.md) found the
//! frameworks slower for these small nets (candle) or far slower to build
//! (burn), and SAC needs only dense layers, ReLU and their gradients.
//! Parameters of a net live in one flat vector (layer by layer: weight, then
//! bias `[out]`), so Adam, Polyak averaging and checkpoints treat a whole net
//! as one slice. Weights are stored `[in, out]` row-major, the transpose of
//! PyTorch's `[out, in]`: the forward pass is then a plain row-major GEMM,
//! which the kernel runs 2-3x faster at the small batches of inference (16
//! states) than the transposed operand; checkpoints convert to PyTorch's layout.

use std::ops::Range;

use rand::Rng;

use crate::error::{Error, Result};
use crate::linalg::{MatRef, matmul};
use crate::real::Real;

/// Layer widths of an MLP, input first: `[in, hidden.., out]`.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct MlpShape {
    sizes: Vec<usize>,
}

impl MlpShape {
    /// A shape from `input`, the hidden widths and `output`.
    ///
    /// # Errors
    /// [`Error::InvalidConfig`] when a width is zero.
    pub fn new(input: usize, hidden: &[usize], output: usize) -> Result<Self> {
        let mut sizes = Vec::with_capacity(hidden.len() + 2);
        sizes.push(input);
        sizes.extend_from_slice(hidden);
        sizes.push(output);
        if sizes.contains(&0) {
            return Err(Error::InvalidConfig(format!(
                "MLP layer widths must be positive, got {sizes:?}"
            )));
        }
        Ok(Self { sizes })
    }

    /// Widths, input first.
    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    /// Input width.
    pub fn input(&self) -> usize {
        self.sizes[0]
    }

    /// Output width.
    pub fn output(&self) -> usize {
        self.sizes[self.sizes.len() - 1]
    }

    /// Number of dense layers.
    pub fn num_layers(&self) -> usize {
        self.sizes.len() - 1
    }

    /// Total number of parameters (weights and biases).
    pub fn num_params(&self) -> usize {
        (0..self.num_layers())
            .map(|l| self.sizes[l + 1] * (self.sizes[l] + 1))
            .sum()
    }

    /// Offset of layer `l`'s weight in the flat parameter vector.
    fn layer_offset(&self, l: usize) -> usize {
        (0..l)
            .map(|j| self.sizes[j + 1] * (self.sizes[j] + 1))
            .sum()
    }

    /// Where layer `l`'s weight `[in, out]` lives in the flat parameter vector.
    pub fn weight_range(&self, l: usize) -> Range<usize> {
        let start = self.layer_offset(l);
        start..start + self.sizes[l + 1] * self.sizes[l]
    }

    /// Where layer `l`'s bias `[out]` lives in the flat parameter vector.
    pub fn bias_range(&self, l: usize) -> Range<usize> {
        let start = self.weight_range(l).end;
        start..start + self.sizes[l + 1]
    }

    /// Converts flat parameters (or gradients) from our layout to PyTorch's
    /// (every weight transposed to `[out, in]`).
    pub fn to_torch_layout<T: Real>(&self, ours: &[T]) -> Vec<T> {
        self.relayout(ours, true)
    }

    /// Converts flat parameters from PyTorch's layout (weights `[out, in]`) to ours.
    pub fn from_torch_layout<T: Real>(&self, torch: &[T]) -> Vec<T> {
        self.relayout(torch, false)
    }

    fn relayout<T: Real>(&self, src: &[T], to_torch: bool) -> Vec<T> {
        let mut dst = src.to_vec();
        for l in 0..self.num_layers() {
            let (fan_in, fan_out) = (self.sizes[l], self.sizes[l + 1]);
            let w = self.weight_range(l);
            let (rows, cols) = if to_torch {
                (fan_in, fan_out)
            } else {
                (fan_out, fan_in)
            };
            for r in 0..rows {
                for c in 0..cols {
                    dst[w.start + c * rows + r] = src[w.start + r * cols + c];
                }
            }
        }
        dst
    }

    fn max_width(&self) -> usize {
        self.sizes.iter().copied().max().unwrap_or(0)
    }
}

/// An MLP's parameters; activations live in a separate [`MlpCache`].
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp<T> {
    shape: MlpShape,
    params: Vec<T>,
}

/// Activations of one forward pass, kept for the backward pass; reused across calls.
///
/// Separate from [`Mlp`] so one set of weights can serve several concurrent
/// batches (e.g. obs and next obs) and so no pass allocates once warmed up.
#[derive(Clone, Debug, Default)]
pub struct MlpCache<T> {
    batch: usize,
    input: Vec<T>,
    /// Output of each layer, post-ReLU for hidden layers.
    acts: Vec<Vec<T>>,
    delta: Vec<T>,
    delta_prev: Vec<T>,
    /// First-layer observation part per state, in [`Mlp::forward_shared_obs`].
    obs_part: Vec<T>,
}

impl<T: Real> MlpCache<T> {
    /// Sizes the buffers for `batch` rows of `shape` and returns the input buffer to fill.
    pub fn input_mut(&mut self, shape: &MlpShape, batch: usize) -> &mut [T] {
        self.batch = batch;
        self.input.resize(batch * shape.input(), T::zero());
        self.acts.resize_with(shape.num_layers(), Vec::new);
        for (l, act) in self.acts.iter_mut().enumerate() {
            act.resize(batch * shape.sizes()[l + 1], T::zero());
        }
        &mut self.input
    }

    /// Output of the last forward pass, `[batch, out]`.
    pub fn output(&self) -> &[T] {
        self.acts.last().map_or(&[], |a| a.as_slice())
    }

    /// Rows in the last forward pass.
    pub fn batch(&self) -> usize {
        self.batch
    }
}

impl<T: Real> Mlp<T> {
    /// A net initialised like PyTorch's `nn.Linear`: weights and biases uniform
    /// in `[-1/sqrt(fan_in), 1/sqrt(fan_in)]`.
    pub fn new(shape: MlpShape, rng: &mut impl Rng) -> Self {
        let mut params = vec![T::zero(); shape.num_params()];
        for l in 0..shape.num_layers() {
            let bound = 1.0 / (shape.sizes()[l] as f64).sqrt();
            for range in [shape.weight_range(l), shape.bias_range(l)] {
                for p in &mut params[range] {
                    *p = T::of(rng.random_range(-bound..bound));
                }
            }
        }
        Self { shape, params }
    }

    /// A net with the given flat parameters.
    ///
    /// # Errors
    /// [`Error::Shape`] when `params` does not have `shape.num_params()` entries.
    pub fn from_params(shape: MlpShape, params: Vec<T>) -> Result<Self> {
        if params.len() != shape.num_params() {
            return Err(Error::Shape(format!(
                "MLP {:?} needs {} parameters, got {}",
                shape.sizes(),
                shape.num_params(),
                params.len()
            )));
        }
        Ok(Self { shape, params })
    }

    /// The layer widths.
    pub fn shape(&self) -> &MlpShape {
        &self.shape
    }

    /// The flat parameter vector.
    pub fn params(&self) -> &[T] {
        &self.params
    }

    /// The flat parameter vector, for optimisers and Polyak averaging.
    pub fn params_mut(&mut self) -> &mut [T] {
        &mut self.params
    }

    /// Forward pass over `batch` rows of `x`; the output is `cache.output()`.
    pub fn forward<'c>(&self, x: &[T], batch: usize, cache: &'c mut MlpCache<T>) -> &'c [T] {
        cache
            .input_mut(&self.shape, batch)
            .copy_from_slice(&x[..batch * self.shape.input()]);
        self.forward_cached(cache)
    }

    /// Forward pass over the input already written with [`MlpCache::input_mut`].
    pub fn forward_cached<'c>(&self, cache: &'c mut MlpCache<T>) -> &'c [T] {
        self.forward_layers(0, cache)
    }

    /// Forward pass of the rows `[obs[state_of_row[r]], act[r]]` (observation
    /// columns first), computing the first layer's observation part once per
    /// state: a critic asked about several actions in the same states (the
    /// teacher's and the student's) does that GEMM once instead of per action.
    /// Equal to [`Mlp::forward`] on the concatenated rows up to float rounding;
    /// inference only: the cache does not hold the input for a backward pass.
    ///
    /// # Panics
    /// When the slices do not match `states`, the row count or the input width.
    pub fn forward_shared_obs<'c>(
        &self,
        obs: &[T],
        states: usize,
        act: &[T],
        state_of_row: &[usize],
        cache: &'c mut MlpCache<T>,
    ) -> &'c [T] {
        let rows = state_of_row.len();
        let (fan_in, h) = (self.shape.input(), self.shape.sizes()[1]);
        let od = obs.len() / states.max(1);
        let ad = fan_in - od;
        assert!(obs.len() == states * od && act.len() == rows * ad && od <= fan_in);
        cache.input_mut(&self.shape, rows);
        let w = &self.params[self.shape.weight_range(0)];
        let bias = &self.params[self.shape.bias_range(0)];
        cache.obs_part.clear();
        cache.obs_part.resize(states * h, T::zero());
        // Weights are [in, out]: the observation rows of W1 come first and are contiguous.
        matmul(
            &mut cache.obs_part,
            MatRef::row_major(obs, states, od),
            MatRef::row_major(&w[..od * h], od, h),
            false,
        );
        let y = &mut cache.acts[0];
        for (r, row) in y.chunks_exact_mut(h).enumerate() {
            let state = state_of_row[r];
            assert!(state < states, "row {r} names state {state} of {states}");
            row.copy_from_slice(&cache.obs_part[state * h..(state + 1) * h]);
            for (v, b) in row.iter_mut().zip(bias) {
                *v = *v + *b;
            }
            for j in 0..ad {
                let a = act[r * ad + j];
                let wj = &w[(od + j) * h..(od + j + 1) * h];
                for (v, wv) in row.iter_mut().zip(wj) {
                    *v = *v + a * *wv;
                }
            }
            if self.shape.num_layers() > 1 {
                for v in row.iter_mut() {
                    *v = v.max(T::zero());
                }
            }
        }
        self.forward_layers(1, cache)
    }

    /// Layers `first..` of a forward pass whose earlier layers are in `cache`.
    fn forward_layers<'c>(&self, first: usize, cache: &'c mut MlpCache<T>) -> &'c [T] {
        let batch = cache.batch;
        let sizes = self.shape.sizes();
        let last = self.shape.num_layers() - 1;
        for l in first..=last {
            let (fan_in, fan_out) = (sizes[l], sizes[l + 1]);
            let (before, rest) = cache.acts.split_at_mut(l);
            let x: &[T] = if l == 0 { &cache.input } else { &before[l - 1] };
            let y = &mut rest[0];
            let bias = &self.params[self.shape.bias_range(l)];
            for row in y.chunks_exact_mut(fan_out) {
                row.copy_from_slice(bias);
            }
            let w = MatRef::row_major(&self.params[self.shape.weight_range(l)], fan_in, fan_out);
            matmul(y, MatRef::row_major(x, batch, fan_in), w, true);
            if l < last {
                for v in y.iter_mut() {
                    *v = v.max(T::zero());
                }
            }
        }
        cache.output()
    }

    /// Backward pass of the last forward pass in `cache`, given `d_out = dL/d output`.
    ///
    /// Writes `dL/d params` into `grads` (overwriting) when given, and the input
    /// gradient of the columns `cols` into `d_input` (`[batch, cols.len()]`) when
    /// given; skipping either saves its GEMMs (the actor's pass through the
    /// critics needs only the action columns, no weight gradients).
    pub fn backward(
        &self,
        cache: &mut MlpCache<T>,
        d_out: &[T],
        mut grads: Option<&mut [T]>,
        mut d_input: Option<(&mut [T], Range<usize>)>,
    ) {
        let batch = cache.batch;
        let sizes = self.shape.sizes();
        let width = batch * self.shape.max_width();
        cache.delta.resize(width, T::zero());
        cache.delta_prev.resize(width, T::zero());
        let last = self.shape.num_layers() - 1;
        cache.delta[..batch * sizes[last + 1]].copy_from_slice(&d_out[..batch * sizes[last + 1]]);
        for l in (0..=last).rev() {
            let (fan_in, fan_out) = (sizes[l], sizes[l + 1]);
            let dy = MatRef::row_major(&cache.delta, batch, fan_out);
            let x: &[T] = if l == 0 {
                &cache.input
            } else {
                &cache.acts[l - 1]
            };
            let w_range = self.shape.weight_range(l);
            if let Some(g) = grads.as_deref_mut() {
                matmul(
                    &mut g[w_range.clone()],
                    MatRef::row_major(x, batch, fan_in).t(),
                    dy,
                    false,
                );
                let db = &mut g[self.shape.bias_range(l)];
                db.fill(T::zero());
                for row in cache.delta[..batch * fan_out].chunks_exact(fan_out) {
                    for (d, &v) in db.iter_mut().zip(row) {
                        *d = *d + v;
                    }
                }
            }
            let w = &self.params[w_range];
            if l > 0 {
                let dx = &mut cache.delta_prev[..batch * fan_in];
                matmul(dx, dy, MatRef::row_major(w, fan_in, fan_out).t(), false);
                // A select, not a conditional store, so the loop vectorises.
                for (d, &a) in dx.iter_mut().zip(&cache.acts[l - 1]) {
                    *d = if a > T::zero() { *d } else { T::zero() };
                }
                std::mem::swap(&mut cache.delta, &mut cache.delta_prev);
            } else if let Some((d_in, cols)) = d_input.take() {
                assert!(
                    cols.end <= fan_in,
                    "input columns {cols:?} beyond width {fan_in}"
                );
                let w_rows = MatRef::row_major(&w[cols.start * fan_out..], cols.len(), fan_out);
                matmul(&mut d_in[..batch * cols.len()], dy, w_rows.t(), false);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// Loss used for the finite-difference checks: a fixed linear functional of the output.
    fn probe_loss(out: &[f64]) -> f64 {
        out.iter()
            .enumerate()
            .map(|(i, v)| v * (0.3 + 0.1 * i as f64).sin())
            .sum()
    }

    #[test]
    fn gradients_match_finite_differences() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let shape = MlpShape::new(5, &[7, 6], 3).unwrap();
        let mut net: Mlp<f64> = Mlp::new(shape.clone(), &mut rng);
        let batch = 4;
        let x: Vec<f64> = (0..batch * 5)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let mut cache = MlpCache::default();
        let out = net.forward(&x, batch, &mut cache).to_vec();
        let d_out: Vec<f64> = (0..out.len())
            .map(|i| (0.3 + 0.1 * i as f64).sin())
            .collect();
        let mut grads = vec![0.0; shape.num_params()];
        let mut d_in = vec![0.0; batch * 3];
        net.backward(
            &mut cache,
            &d_out,
            Some(&mut grads),
            Some((&mut d_in, 2..5)),
        );

        let h = 1e-6;
        let mut max_err: f64 = 0.0;
        for (p, &g) in grads.iter().enumerate() {
            let orig = net.params()[p];
            net.params_mut()[p] = orig + h;
            let up = probe_loss(net.forward(&x, batch, &mut cache));
            net.params_mut()[p] = orig - h;
            let down = probe_loss(net.forward(&x, batch, &mut cache));
            net.params_mut()[p] = orig;
            max_err = max_err.max(((up - down) / (2.0 * h) - g).abs());
        }
        assert!(max_err < 1e-7, "param grad error {max_err}");

        let mut xp = x.clone();
        for b in 0..batch {
            for c in 2..5 {
                let i = b * 5 + c;
                xp[i] = x[i] + h;
                let up = probe_loss(net.forward(&xp, batch, &mut cache));
                xp[i] = x[i] - h;
                let down = probe_loss(net.forward(&xp, batch, &mut cache));
                xp[i] = x[i];
                let fd = (up - down) / (2.0 * h);
                let got = d_in[b * 3 + (c - 2)];
                assert!(
                    (fd - got).abs() < 1e-7,
                    "input grad [{b},{c}]: fd {fd} vs {got}"
                );
            }
        }
    }

    #[test]
    fn forward_matches_hand_computation() {
        // in 2 -> hidden 2 -> out 1, weights chosen so one hidden unit is cut by ReLU.
        // PyTorch layout: W1 = [[1, -1], [0.5, 2]], b1 = [0.1, -3], W2 = [[2, -1]], b2 = 0.25.
        let shape = MlpShape::new(2, &[2], 1).unwrap();
        let torch = vec![1.0, -1.0, 0.5, 2.0, 0.1, -3.0, 2.0, -1.0, 0.25];
        let params = shape.from_torch_layout(&torch);
        assert_eq!(shape.to_torch_layout(&params), torch);
        let net = Mlp::from_params(shape, params).unwrap();
        let mut cache = MlpCache::default();
        let out = net.forward(&[1.0f64, 0.5], 1, &mut cache);
        // h1 = relu(1 - 0.5 + 0.1) = 0.6, h2 = relu(0.5 + 1 - 3) = 0 -> y = 1.2 + 0.25
        assert!((out[0] - 1.45).abs() < 1e-12);
    }

    #[test]
    fn rejects_wrong_parameter_count() {
        let shape = MlpShape::new(2, &[3], 1).unwrap();
        assert!(Mlp::<f32>::from_params(shape, vec![0.0; 3]).is_err());
        assert!(MlpShape::new(0, &[3], 1).is_err());
    }
}
