//! candle-core + candle-nn, CPU, f32.

use crate::*;
use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{AdamW, Linear, Optimizer, ParamsAdamW, VarBuilder, VarMap};

struct Critic {
    l1: Linear,
    l2: Linear,
    l3: Linear,
}

impl Critic {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.l1.forward(x)?.relu()?;
        let h = self.l2.forward(&h)?.relu()?;
        self.l3.forward(&h)
    }
}

/// Trainable critic (weights are `Var`s in a VarMap).
fn critic_vars(vb: VarBuilder) -> Result<Critic> {
    Ok(Critic {
        l1: candle_nn::linear(OBS_ACT, HIDDEN, vb.pp("l1"))?,
        l2: candle_nn::linear(HIDDEN, HIDDEN, vb.pp("l2"))?,
        l3: candle_nn::linear(HIDDEN, 1, vb.pp("l3"))?,
    })
}

fn uniform(shape: &[usize], fan_in: usize, dev: &Device) -> Result<Tensor> {
    let b = 1.0 / (fan_in as f32).sqrt();
    Tensor::rand(-b, b, shape, dev)
}

/// Inference-only critic with plain (non-Var) tensors, so no autograd graph is recorded.
fn critic_plain(dev: &Device) -> Result<Critic> {
    let lin = |i: usize, o: usize| -> Result<Linear> {
        Ok(Linear::new(uniform(&[o, i], i, dev)?, Some(uniform(&[o], i, dev)?)))
    };
    Ok(Critic { l1: lin(OBS_ACT, HIDDEN)?, l2: lin(HIDDEN, HIDDEN)?, l3: lin(HIDDEN, 1)? })
}

fn run_inner(threads: usize) -> Result<()> {
    eprintln!("[candle] candle_core::utils::get_num_threads()={}", candle_core::utils::get_num_threads());
    let dev = Device::Cpu;

    // --- training step ---
    let varmap = VarMap::new();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let model = critic_vars(vb)?;
    let mut opt = AdamW::new(
        varmap.all_vars(),
        ParamsAdamW { lr: LR, weight_decay: 0.0, ..Default::default() },
    )?;
    let x = Tensor::rand(-1f32, 1f32, (BATCH, OBS_ACT), &dev)?;
    let tgt = Tensor::rand(-1f32, 1f32, (BATCH, 1), &dev)?;
    let mut step = || -> Result<()> {
        let y = model.forward(&x)?;
        let loss = candle_nn::loss::mse(&y, &tgt)?;
        opt.backward_step(&loss)
    };
    let l0 = candle_nn::loss::mse(&model.forward(&x)?, &tgt)?.to_scalar::<f32>()?;
    let t = throughput(&mut || step().unwrap());
    let l1 = candle_nn::loss::mse(&model.forward(&x)?, &tgt)?.to_scalar::<f32>()?;
    eprintln!("[candle] train loss {l0} -> {l1}");
    assert!(l1 < l0);
    emit_train("candle", "candle-nn", threads, &t);

    // --- ensemble, loop over members ---
    let ens: Vec<Critic> = (0..ENS).map(|_| critic_plain(&dev)).collect::<Result<_>>()?;
    let xs = Tensor::rand(-1f32, 1f32, (ENS_BATCH, OBS_ACT), &dev)?;
    let l = latency(&mut || {
        let outs: Vec<Tensor> = ens.iter().map(|m| m.forward(&xs).unwrap()).collect();
        std::hint::black_box(outs);
    });
    emit_ens("candle", "loop", threads, &l);

    // --- ensemble, batched 3-D matmul over stacked weights (W^T stored contiguous [E, in, out]) ---
    let stack_t = |f: &dyn Fn(&Critic) -> &Linear| -> Result<(Tensor, Tensor)> {
        let w: Vec<Tensor> = ens.iter().map(|m| f(m).weight().t()).collect::<Result<_>>()?;
        let b: Vec<Tensor> = ens.iter().map(|m| f(m).bias().unwrap().unsqueeze(0)).collect::<Result<_>>()?;
        Ok((Tensor::stack(&w, 0)?.contiguous()?, Tensor::stack(&b, 0)?.contiguous()?))
    };
    let (w1, b1) = stack_t(&|m| &m.l1)?;
    let (w2, b2) = stack_t(&|m| &m.l2)?;
    let (w3, b3) = stack_t(&|m| &m.l3)?;
    let bmm = |x: &Tensor| -> Result<Tensor> {
        let x3 = x.unsqueeze(0)?.broadcast_as((ENS, ENS_BATCH, OBS_ACT))?;
        let h = x3.matmul(&w1)?.broadcast_add(&b1)?.relu()?;
        let h = h.matmul(&w2)?.broadcast_add(&b2)?.relu()?;
        h.matmul(&w3)?.broadcast_add(&b3) // [E, B, 1]
    };
    // correctness: batched == loop
    let yb = bmm(&xs)?;
    for (i, m) in ens.iter().enumerate() {
        let yl = m.forward(&xs)?;
        let d = (yb.get(i)? - yl)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(d < 1e-4, "bmm mismatch member {i}: {d}");
    }
    let l = latency(&mut || {
        std::hint::black_box(bmm(&xs).unwrap());
    });
    emit_ens("candle", "bmm3d", threads, &l);
    Ok(())
}

pub fn run(threads: usize) {
    run_inner(threads).unwrap()
}
