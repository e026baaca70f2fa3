//! Hand-written MLP (forward, backward, Adam) over a pluggable SGEMM.
//!
//! Weights are `[out, in]` row-major, `y = x W^T + b`. ReLU on hidden layers,
//! linear output. The GEMM provider is abstracted by the tiny [`Gemm`] trait so
//! the same code runs on `matrixmultiply` and on `gemm`.

use rand::{Rng, SeedableRng, rngs::SmallRng};

/// `C = A·B + beta·C`, A is m×k, B is k×n, C is m×n, arbitrary (row, col) strides.
pub trait Gemm {
    #[allow(clippy::too_many_arguments)]
    fn gemm(
        &self,
        m: usize,
        k: usize,
        n: usize,
        a: &[f32],
        rsa: isize,
        csa: isize,
        b: &[f32],
        rsb: isize,
        csb: isize,
        beta: f32,
        c: &mut [f32],
        rsc: isize,
        csc: isize,
    );
}

#[cfg(feature = "mm")]
pub struct Mm;

#[cfg(feature = "mm")]
impl Gemm for Mm {
    fn gemm(
        &self,
        m: usize,
        k: usize,
        n: usize,
        a: &[f32],
        rsa: isize,
        csa: isize,
        b: &[f32],
        rsb: isize,
        csb: isize,
        beta: f32,
        c: &mut [f32],
        rsc: isize,
        csc: isize,
    ) {
        check(m, k, n, a, rsa, csa, b, rsb, csb, c, rsc, csc);
        // SAFETY: extents checked above.
        unsafe {
            matrixmultiply::sgemm(
                m,
                k,
                n,
                1.0,
                a.as_ptr(),
                rsa,
                csa,
                b.as_ptr(),
                rsb,
                csb,
                beta,
                c.as_mut_ptr(),
                rsc,
                csc,
            )
        }
    }
}

#[cfg(feature = "gemm")]
pub struct GemmCrate(pub gemm::Parallelism);

#[cfg(feature = "gemm")]
impl GemmCrate {
    pub fn with_threads(threads: usize) -> Self {
        GemmCrate(if threads <= 1 {
            gemm::Parallelism::None
        } else {
            gemm::Parallelism::Rayon(threads)
        })
    }
}

#[cfg(feature = "gemm")]
impl Gemm for GemmCrate {
    fn gemm(
        &self,
        m: usize,
        k: usize,
        n: usize,
        a: &[f32],
        rsa: isize,
        csa: isize,
        b: &[f32],
        rsb: isize,
        csb: isize,
        beta: f32,
        c: &mut [f32],
        rsc: isize,
        csc: isize,
    ) {
        check(m, k, n, a, rsa, csa, b, rsb, csb, c, rsc, csc);
        // gemm computes dst = alpha*dst + beta*lhs*rhs.
        // SAFETY: extents checked above.
        unsafe {
            gemm::gemm(
                m,
                n,
                k,
                c.as_mut_ptr(),
                csc,
                rsc,
                beta != 0.0,
                a.as_ptr(),
                csa,
                rsa,
                b.as_ptr(),
                csb,
                rsb,
                beta,
                1.0,
                false,
                false,
                false,
                self.0,
            )
        }
    }
}

#[allow(clippy::too_many_arguments, dead_code)]
fn check(
    m: usize,
    k: usize,
    n: usize,
    a: &[f32],
    rsa: isize,
    csa: isize,
    b: &[f32],
    rsb: isize,
    csb: isize,
    c: &[f32],
    rsc: isize,
    csc: isize,
) {
    let last = |r: usize, cc: usize, rs: isize, cs: isize| (r - 1) * rs as usize + (cc - 1) * cs as usize;
    assert!(last(m, k, rsa, csa) < a.len());
    assert!(last(k, n, rsb, csb) < b.len());
    assert!(last(m, n, rsc, csc) < c.len());
}

pub struct Layer {
    pub n_in: usize,
    pub n_out: usize,
    pub w: Vec<f32>,
    pub b: Vec<f32>,
    gw: Vec<f32>,
    gb: Vec<f32>,
    mw: Vec<f32>,
    vw: Vec<f32>,
    mb: Vec<f32>,
    vb: Vec<f32>,
}

impl Layer {
    fn new(n_in: usize, n_out: usize, rng: &mut SmallRng) -> Self {
        let bound = 1.0 / (n_in as f32).sqrt();
        let w = (0..n_in * n_out).map(|_| rng.random_range(-bound..bound)).collect();
        let b = (0..n_out).map(|_| rng.random_range(-bound..bound)).collect();
        let z = |n| vec![0.0f32; n];
        Layer {
            n_in,
            n_out,
            w,
            b,
            gw: z(n_in * n_out),
            gb: z(n_out),
            mw: z(n_in * n_out),
            vw: z(n_in * n_out),
            mb: z(n_out),
            vb: z(n_out),
        }
    }

    /// out[batch, n_out] = x[batch, n_in] W^T + b
    fn forward<G: Gemm>(&self, g: &G, x: &[f32], batch: usize, out: &mut [f32]) {
        for row in out[..batch * self.n_out].chunks_exact_mut(self.n_out) {
            row.copy_from_slice(&self.b);
        }
        let (ni, no) = (self.n_in as isize, self.n_out as isize);
        // B = W^T: element (k, n) = W[n, k] -> rs = 1, cs = n_in
        g.gemm(batch, self.n_in, self.n_out, x, ni, 1, &self.w, 1, ni, 1.0, out, no, 1);
    }
}

pub struct Mlp {
    pub layers: Vec<Layer>,
    /// acts[0] = input, acts[l+1] = output of layer l (post-ReLU for hidden layers).
    acts: Vec<Vec<f32>>,
    /// scratch for dL/d(output of layer) per layer
    grads: Vec<Vec<f32>>,
    batch: usize,
    t: i32,
}

pub struct Adam {
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
}

impl Default for Adam {
    fn default() -> Self {
        Adam { lr: 1e-4, beta1: 0.9, beta2: 0.999, eps: 1e-8 }
    }
}

impl Mlp {
    pub fn new(sizes: &[usize], batch: usize, seed: u64) -> Self {
        let mut rng = SmallRng::seed_from_u64(seed);
        let layers: Vec<Layer> = sizes.windows(2).map(|s| Layer::new(s[0], s[1], &mut rng)).collect();
        let acts = sizes.iter().map(|&n| vec![0.0; n * batch]).collect();
        let grads = sizes.iter().map(|&n| vec![0.0; n * batch]).collect();
        Mlp { layers, acts, grads, batch, t: 0 }
    }

    /// Forward pass for `batch <= self.batch` rows; returns the output slice.
    pub fn forward<G: Gemm>(&mut self, g: &G, x: &[f32], batch: usize) -> &[f32] {
        assert!(batch <= self.batch);
        let n0 = self.layers[0].n_in;
        self.acts[0][..batch * n0].copy_from_slice(&x[..batch * n0]);
        let nl = self.layers.len();
        for l in 0..nl {
            let (lo, hi) = self.acts.split_at_mut(l + 1);
            let layer = &self.layers[l];
            let out = &mut hi[0][..batch * layer.n_out];
            layer.forward(g, &lo[l], batch, out);
            if l + 1 < nl {
                for v in out.iter_mut() {
                    *v = v.max(0.0);
                }
            }
        }
        &self.acts[nl][..batch * self.layers[nl - 1].n_out]
    }

    /// One training step: forward, MSE loss, backward, Adam. Returns the loss (before the update).
    pub fn train_step<G: Gemm>(&mut self, g: &G, x: &[f32], target: &[f32], opt: &Adam) -> f32 {
        let batch = self.batch;
        let nl = self.layers.len();
        self.forward(g, x, batch);
        // MSE: L = mean((y - t)^2) over all output elements; dL/dy = 2 (y - t) / N
        let n = batch * self.layers[nl - 1].n_out;
        let y = &self.acts[nl][..n];
        let dy = &mut self.grads[nl][..n];
        let mut loss = 0.0f32;
        let scale = 2.0 / n as f32;
        for i in 0..n {
            let d = y[i] - target[i];
            loss += d * d;
            dy[i] = scale * d;
        }
        loss /= n as f32;

        for l in (0..nl).rev() {
            let (glo, ghi) = self.grads.split_at_mut(l + 1);
            let dout = &ghi[0][..batch * self.layers[l].n_out];
            let layer = &mut self.layers[l];
            let (ni, no) = (layer.n_in as isize, layer.n_out as isize);
            let a_in = &self.acts[l][..batch * layer.n_in];
            // gW[out, in] = dout^T [out, batch] · a_in [batch, in]
            g.gemm(layer.n_out, batch, layer.n_in, dout, 1, no, a_in, ni, 1, 0.0, &mut layer.gw, ni, 1);
            // gb = column sums of dout
            layer.gb.fill(0.0);
            for row in dout.chunks_exact(layer.n_out) {
                for (gb, d) in layer.gb.iter_mut().zip(row) {
                    *gb += d;
                }
            }
            if l > 0 {
                // d a_in [batch, in] = dout [batch, out] · W [out, in], then ReLU mask
                let din = &mut glo[l][..batch * layer.n_in];
                g.gemm(batch, layer.n_out, layer.n_in, dout, no, 1, &layer.w, ni, 1, 0.0, din, ni, 1);
                for (d, a) in din.iter_mut().zip(a_in) {
                    if *a <= 0.0 {
                        *d = 0.0;
                    }
                }
            }
        }

        self.t += 1;
        let bc1 = 1.0 - opt.beta1.powi(self.t);
        let bc2 = 1.0 - opt.beta2.powi(self.t);
        let step = opt.lr / bc1;
        let inv_sqrt_bc2 = 1.0 / bc2.sqrt();
        let upd = |p: &mut [f32], gr: &[f32], m: &mut [f32], v: &mut [f32]| {
            for i in 0..p.len() {
                let gi = gr[i];
                m[i] = opt.beta1 * m[i] + (1.0 - opt.beta1) * gi;
                v[i] = opt.beta2 * v[i] + (1.0 - opt.beta2) * gi * gi;
                p[i] -= step * m[i] / (v[i].sqrt() * inv_sqrt_bc2 + opt.eps);
            }
        };
        for layer in &mut self.layers {
            upd(&mut layer.w, &layer.gw, &mut layer.mw, &mut layer.vw);
            upd(&mut layer.b, &layer.gb, &mut layer.mb, &mut layer.vb);
        }
        loss
    }
}

pub fn random_vec(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = SmallRng::seed_from_u64(seed);
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Naive reference: C = A·B + beta C
    struct Naive;
    impl Gemm for Naive {
        fn gemm(
            &self,
            m: usize,
            k: usize,
            n: usize,
            a: &[f32],
            rsa: isize,
            csa: isize,
            b: &[f32],
            rsb: isize,
            csb: isize,
            beta: f32,
            c: &mut [f32],
            rsc: isize,
            csc: isize,
        ) {
            for i in 0..m {
                for j in 0..n {
                    let mut s = 0.0;
                    for p in 0..k {
                        s += a[i * rsa as usize + p * csa as usize] * b[p * rsb as usize + j * csb as usize];
                    }
                    let ci = &mut c[i * rsc as usize + j * csc as usize];
                    *ci = s + beta * *ci;
                }
            }
        }
    }

    fn loss_decreases<G: Gemm>(g: &G) -> (f32, f32) {
        let (batch, sizes) = (256, [259, 256, 256, 1]);
        let mut mlp = Mlp::new(&sizes, batch, 7);
        let x = random_vec(batch * 259, 1);
        let t = random_vec(batch, 2);
        let opt = Adam::default(); // lr 1e-4, as in the benchmark
        let first = mlp.train_step(g, &x, &t, &opt);
        let mut last = first;
        for _ in 1..50 {
            last = mlp.train_step(g, &x, &t, &opt);
        }
        assert!(last.is_finite());
        assert!(last < 0.9 * first, "loss did not decrease: {first} -> {last}");
        (first, last)
    }

    #[test]
    fn gradient_matches_finite_difference() {
        // tiny net, f64-free check with central differences on a few weights
        let (batch, sizes) = (4, [5, 6, 3]);
        let mut mlp = Mlp::new(&sizes, batch, 3);
        let x = random_vec(batch * 5, 4);
        let t = random_vec(batch * 3, 5);
        let opt = Adam { lr: 0.0, ..Adam::default() };
        mlp.train_step(&Naive, &x, &t, &opt); // fills gw with analytic gradient (lr 0: no change)
        let loss = |m: &mut Mlp| {
            let y = m.forward(&Naive, &x, batch).to_vec();
            y.iter().zip(&t).map(|(a, b)| (a - b) * (a - b)).sum::<f32>() / y.len() as f32
        };
        for (l, idx) in [(0, 0), (0, 7), (1, 4), (1, 17)] {
            let analytic = mlp.layers[l].gw[idx];
            let h = 1e-3;
            mlp.layers[l].w[idx] += h;
            let lp = loss(&mut mlp);
            mlp.layers[l].w[idx] -= 2.0 * h;
            let lm = loss(&mut mlp);
            mlp.layers[l].w[idx] += h;
            let numeric = (lp - lm) / (2.0 * h);
            assert!((analytic - numeric).abs() < 1e-3, "layer {l} idx {idx}: {analytic} vs {numeric}");
        }
    }

    #[cfg(feature = "mm")]
    #[test]
    fn mm_loss_decreases_50_steps() {
        let (a, b) = loss_decreases(&Mm);
        eprintln!("matrixmultiply: loss {a} -> {b}");
    }

    #[cfg(feature = "gemm")]
    #[test]
    fn gemm_loss_decreases_50_steps() {
        let (a, b) = loss_decreases(&GemmCrate::with_threads(1));
        eprintln!("gemm: loss {a} -> {b}");
    }

    #[cfg(all(feature = "mm", feature = "gemm"))]
    #[test]
    fn mm_and_gemm_agree() {
        let (batch, sizes) = (16, [259, 256, 256, 1]);
        let x = random_vec(batch * 259, 9);
        let mut a = Mlp::new(&sizes, batch, 11);
        let mut b = Mlp::new(&sizes, batch, 11);
        let ya = a.forward(&Mm, &x, batch).to_vec();
        let yb = b.forward(&GemmCrate::with_threads(2), &x, batch).to_vec();
        for (p, q) in ya.iter().zip(&yb) {
            assert!((p - q).abs() < 1e-4, "{p} vs {q}");
        }
    }
}
