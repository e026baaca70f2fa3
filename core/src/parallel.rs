//! Where the learning math runs: on the caller's thread and rayon's pool, with
//! denormal floats flushed to zero.
//!
//! Late in training, Adam's moments and the smallest gradients decay into the
//! denormal range, where x86 arithmetic takes a microcode assist per operation:
//! on Pendulum, Adam alone took 42% of an update before this. Every entry point
//! of the core therefore runs under [`FlushDenormals`], and [`join`] and
//! [`for_each`] set it on whichever pool thread picks the work up (TensorFlow
//! and XLA do the same on their compute threads). The caller's floating-point
//! state is restored afterwards.

use rayon::prelude::*;

/// Sets flush-to-zero and denormals-are-zero on this thread until dropped.
pub(crate) struct FlushDenormals {
    #[cfg(target_arch = "x86_64")]
    saved: u32,
}

#[cfg(target_arch = "x86_64")]
const FTZ_DAZ: u32 = (1 << 15) | (1 << 6);

impl FlushDenormals {
    /// Enters the mode on the current thread.
    #[allow(deprecated)] // _mm_getcsr/_mm_setcsr: the stable way to reach MXCSR without asm.
    pub(crate) fn new() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            // SAFETY: reading and writing MXCSR only changes this thread's
            // rounding of subnormal results; SSE is always present on x86_64.
            let saved = unsafe { std::arch::x86_64::_mm_getcsr() };
            unsafe { std::arch::x86_64::_mm_setcsr(saved | FTZ_DAZ) };
            Self { saved }
        }
        #[cfg(not(target_arch = "x86_64"))]
        Self {}
    }
}

impl Drop for FlushDenormals {
    #[allow(deprecated)]
    fn drop(&mut self) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: restores the value read in `new` on the same thread.
        unsafe {
            std::arch::x86_64::_mm_setcsr(self.saved)
        };
    }
}

/// Runs `f` on a thread of rayon's pool (at once when the caller is one), denormals flushed.
///
/// A caller outside the pool (the learner's own thread, a test) otherwise sends
/// each [`join`] inside `f` to the pool and sleeps until it is done: a SAC update
/// makes a dozen such hand-offs, and its working set moves between the caller's
/// core and the pool's with each. Measured on a 2-core host (one pool thread,
/// batch 256, nets 256x256): SAC updates at Hopper's sizes 1.11-1.25x and at the
/// driving scenes' 1.37-1.58x faster run whole on the pool than from outside it.
pub(crate) fn on_math_threads<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    // From outside any pool, `scope` runs its body on the global pool and waits;
    // on a pool thread (the global pool's or one a caller installed), in place.
    rayon::scope(|_| {
        let _flush = FlushDenormals::new();
        f()
    })
}

/// `rayon::join` with denormals flushed on both sides.
pub(crate) fn join<A, B, RA, RB>(a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA + Send,
    B: FnOnce() -> RB + Send,
    RA: Send,
    RB: Send,
{
    rayon::join(
        || {
            let _flush = FlushDenormals::new();
            a()
        },
        || {
            let _flush = FlushDenormals::new();
            b()
        },
    )
}

/// Runs `f` on every item in parallel with denormals flushed, collecting results in order.
///
/// Items are split into one contiguous chunk per pool thread, run in order
/// within a chunk, so each core keeps its own members' weights in its cache.
pub(crate) fn map<I: Send, R: Send>(
    items: &mut [I],
    f: impl Fn(&mut I) -> R + Sync + Send,
) -> Vec<R> {
    let chunk = items
        .len()
        .div_ceil(rayon::current_num_threads().max(1))
        .max(1);
    let parts: Vec<Vec<R>> = items
        .par_chunks_mut(chunk)
        .map(|part| {
            let _flush = FlushDenormals::new();
            part.iter_mut().map(&f).collect()
        })
        .collect();
    parts.into_iter().flatten().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn math_from_a_plain_thread_runs_on_the_pool_and_in_place_on_a_pool_thread() {
        let from_plain = std::thread::spawn(|| on_math_threads(rayon::current_thread_index))
            .join()
            .expect("no panic");
        assert!(from_plain.is_some(), "sent to the global pool");
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .expect("a pool");
        let (caller, ran) = pool.install(|| {
            (
                rayon::current_thread_index(),
                on_math_threads(rayon::current_thread_index),
            )
        });
        assert_eq!(
            (caller, ran),
            (Some(0), Some(0)),
            "in place on the caller's pool"
        );
    }

    #[test]
    fn a_sac_update_is_the_same_from_a_plain_thread_and_from_a_pool_thread() {
        let update = || {
            let mut sac: crate::Sac<f32> =
                crate::Sac::new(5, 2, crate::SacConfig::default(), 7).expect("a student");
            let mut batch = crate::Batch::zeros(32, 5, 2);
            for (i, v) in batch
                .obs
                .iter_mut()
                .chain(batch.action.iter_mut())
                .enumerate()
            {
                *v = ((i * 37) % 19) as f32 / 9.5 - 1.0;
            }
            for _ in 0..3 {
                sac.update(&batch).expect("an update");
            }
            sac.policy_checkpoint().to_bytes().expect("its bytes")
        };
        let plain = std::thread::spawn(update).join().expect("no panic");
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .expect("a pool");
        assert!(plain == pool.install(update), "the same weights either way");
    }

    #[test]
    fn flushes_inside_and_restores_outside() {
        let tiny = std::hint::black_box(1e-40f32); // a denormal
        assert!(tiny > 0.0 && !tiny.is_normal());
        {
            let _g = FlushDenormals::new();
            let (a, b) = join(
                || std::hint::black_box(tiny) * 1.0,
                || std::hint::black_box(tiny) + 0.0,
            );
            if cfg!(target_arch = "x86_64") {
                assert_eq!((a, b), (0.0, 0.0), "denormal inputs read as zero");
            }
        }
        assert!(
            std::hint::black_box(tiny) * 1.0 > 0.0,
            "caller's mode restored"
        );
    }
}
