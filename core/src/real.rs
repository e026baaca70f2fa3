//! The floating-point element type of every net: `f32` for training, `f64` for reference tests.

use std::fmt::Debug;
use std::iter::Sum;

use num_traits::{Float, FromPrimitive};

/// A scalar the nets can be built over.
///
/// Training runs in `f32`; the numerical tests run the very same code in `f64`
/// so it can be compared to the torch / Stable-Baselines3 reference at 1e-9.
pub trait Real:
    Float + FromPrimitive + Sum + Default + Debug + Send + Sync + bytemuck::Pod + 'static
{
    /// The safetensors dtype this scalar is stored as.
    const DTYPE: safetensors::Dtype;

    /// Converts an `f64` constant (a hyper-parameter, a reference value).
    fn of(x: f64) -> Self;

    /// Widens to `f64` for statistics and reports.
    fn to_f64_lossy(self) -> f64;
}

impl Real for f32 {
    const DTYPE: safetensors::Dtype = safetensors::Dtype::F32;
    fn of(x: f64) -> Self {
        x as f32
    }
    fn to_f64_lossy(self) -> f64 {
        f64::from(self)
    }
}

impl Real for f64 {
    const DTYPE: safetensors::Dtype = safetensors::Dtype::F64;
    fn of(x: f64) -> Self {
        x
    }
    fn to_f64_lossy(self) -> f64 {
        self
    }
}
