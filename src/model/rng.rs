//! The random masks of training (dropout and feature state dropout), drawn from a seeded generator that
//! belongs to the thread running the step, so that a training run can be replayed and resumed exactly.
//! Inference draws nothing.

use std::cell::RefCell;

use candle_core::{Device, Result, Shape, Tensor};

use crate::model::weights::Prng;

thread_local! {
    static RNG: RefCell<Prng> = RefCell::new(Prng::new(0));
}

/// Restarts this thread's mask generator from `seed` (also the way to restore a saved [`state`]).
pub fn seed(seed: u64) {
    RNG.with(|r| *r.borrow_mut() = Prng::new(seed));
}

/// The generator's state, to save with a checkpoint and pass back to [`seed`].
pub fn state() -> u64 {
    RNG.with(|r| r.borrow().state())
}

/// A tensor of uniform values in [0, 1) from this thread's generator.
pub fn uniform(shape: impl Into<Shape>, dev: &Device) -> Result<Tensor> {
    let shape = shape.into();
    let n = shape.elem_count();
    let v: Vec<f32> = RNG.with(|r| {
        let mut r = r.borrow_mut();
        (0..n).map(|_| r.uniform() as f32).collect()
    });
    Tensor::from_vec(v, shape, dev)
}

/// Inverted dropout with probability `p`, as `torch.nn.functional.dropout`: kept values are scaled by
/// 1 / (1 − p).
pub fn dropout(x: &Tensor, p: f32) -> Result<Tensor> {
    let keep = uniform(x.shape().clone(), x.device())?.ge(p)?.to_dtype(x.dtype())?;
    x.mul(&(keep * (1.0 / (1.0 - f64::from(p))))?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_masks_replay_and_restore() {
        seed(42);
        let a = uniform(100, &Device::Cpu).unwrap().to_vec1::<f32>().unwrap();
        let s = state();
        let b = uniform(10, &Device::Cpu).unwrap().to_vec1::<f32>().unwrap();
        seed(42);
        assert_eq!(uniform(100, &Device::Cpu).unwrap().to_vec1::<f32>().unwrap(), a);
        seed(s);
        assert_eq!(uniform(10, &Device::Cpu).unwrap().to_vec1::<f32>().unwrap(), b);
        assert!(a.iter().all(|v| (0.0..1.0).contains(v)));
        let x = Tensor::ones(10_000, candle_core::DType::F32, &Device::Cpu).unwrap();
        let y = dropout(&x, 0.25).unwrap().to_vec1::<f32>().unwrap();
        let kept = y.iter().filter(|&&v| v > 0.0).count();
        assert!((7200..7800).contains(&kept), "{kept}");
        assert!(y.iter().all(|&v| v == 0.0 || (v - 1.0 / 0.75).abs() < 1e-6));
    }
}
