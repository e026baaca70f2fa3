//! burn 0.22 with the `flex` CPU backend (pure-Rust, gemm-based matmul), f32.
//! Training uses the Autodiff decorator (`Device::flex().autodiff()`).

use crate::*;
use burn::nn::{Linear, LinearConfig};
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::Distribution;
use burn::tensor::activation::relu;

#[derive(Module, Debug)]
struct Critic {
    l1: Linear,
    l2: Linear,
    l3: Linear,
}

impl Critic {
    fn new(device: &Device) -> Self {
        Critic {
            l1: LinearConfig::new(OBS_ACT, HIDDEN).init(device),
            l2: LinearConfig::new(HIDDEN, HIDDEN).init(device),
            l3: LinearConfig::new(HIDDEN, 1).init(device),
        }
    }
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let h = relu(self.l1.forward(x));
        let h = relu(self.l2.forward(h));
        self.l3.forward(h)
    }
}

fn mse(y: Tensor<2>, t: Tensor<2>) -> Tensor<1> {
    let d = y - t;
    (d.clone() * d).mean()
}

pub fn run(threads: usize) {
    // --- training step ---
    let device = Device::flex().autodiff();
    device.seed(42);
    let mut model = Critic::new(&device);
    let mut opt = AdamConfig::new().init();
    let x = Tensor::<2>::random([BATCH, OBS_ACT], Distribution::Uniform(-1.0, 1.0), &device);
    let tgt = Tensor::<2>::random([BATCH, 1], Distribution::Uniform(-1.0, 1.0), &device);
    let l0: f32 = mse(model.forward(x.clone()), tgt.clone()).into_scalar::<f32>();
    let mut slot = Some(model);
    let t = throughput(&mut || {
        let m = slot.take().unwrap();
        let loss = mse(m.forward(x.clone()), tgt.clone());
        let grads = GradientsParams::from_grads(loss.backward(), &m);
        slot = Some(opt.step(LR, m, grads));
    });
    model = slot.take().unwrap();
    let l1: f32 = mse(model.forward(x.clone()), tgt.clone()).into_scalar::<f32>();
    eprintln!("[burn] train loss {l0} -> {l1}");
    assert!(l1 < l0);
    emit_train("burn", "flex+autodiff", threads, &t);

    // --- ensemble, loop over members (plain flex device, no autodiff) ---
    let dev = Device::flex();
    let ens: Vec<Critic> = (0..ENS).map(|_| Critic::new(&dev)).collect();
    let xs = Tensor::<2>::random([ENS_BATCH, OBS_ACT], Distribution::Uniform(-1.0, 1.0), &dev);
    let l = latency(&mut || {
        let outs: Vec<Tensor<2>> = ens.iter().map(|m| m.forward(xs.clone())).collect();
        std::hint::black_box(outs);
    });
    emit_ens("burn", "loop", threads, &l);

    // --- ensemble, batched 3-D matmul (burn Linear weight is [in, out]) ---
    let stack = |f: &dyn Fn(&Critic) -> &Linear| -> (Tensor<3>, Tensor<3>) {
        let w: Vec<Tensor<3>> = ens.iter().map(|m| f(m).weight.val().unsqueeze_dim(0)).collect();
        let b: Vec<Tensor<3>> = ens
            .iter()
            .map(|m| f(m).bias.as_ref().unwrap().val().unsqueeze_dim::<2>(0).unsqueeze_dim(0))
            .collect();
        (Tensor::cat(w, 0), Tensor::cat(b, 0))
    };
    let (w1, b1) = stack(&|m| &m.l1);
    let (w2, b2) = stack(&|m| &m.l2);
    let (w3, b3) = stack(&|m| &m.l3);
    let bmm = |x: Tensor<2>| -> Tensor<3> {
        let x3: Tensor<3> = x.unsqueeze_dim::<3>(0).expand([ENS, ENS_BATCH, OBS_ACT]);
        let h = relu(x3.matmul(w1.clone()) + b1.clone());
        let h = relu(h.matmul(w2.clone()) + b2.clone());
        h.matmul(w3.clone()) + b3.clone()
    };
    let yb = bmm(xs.clone());
    for (i, m) in ens.iter().enumerate() {
        let yl = m.forward(xs.clone());
        let yi: Tensor<2> = yb.clone().slice([i..i + 1]).squeeze_dim(0);
        let d: f32 = (yi - yl).abs().max().into_scalar::<f32>();
        assert!(d < 1e-4, "burn bmm mismatch member {i}: {d}");
    }
    let l = latency(&mut || {
        std::hint::black_box(bmm(xs.clone()));
    });
    emit_ens("burn", "bmm3d", threads, &l);
}
