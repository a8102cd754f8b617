//! Device → host copies, counted. On a GPU each one is a synchronisation; the RL loop should make a fixed few
//! per policy call (what the environment needs: the actions, and the values and log-probs stored with them)
//! and per micro-batch (the loss figures it logs), whatever the batch, the number of denoising steps or the
//! number of trainable tensors. Every copy on those paths goes through these functions, so a test can count
//! them (`copies`, per thread: the counted code runs on the calling thread).

use candle_core::{DType, Result, Tensor, WithDType};
use std::cell::Cell;

thread_local! {
    static COPIES: Cell<u64> = const { Cell::new(0) };
}

fn count() {
    COPIES.with(|c| c.set(c.get() + 1));
}

/// Device → host copies made on this thread so far.
pub fn copies() -> u64 {
    COPIES.with(|c| c.get())
}

pub fn to_vec1<T: WithDType>(t: &Tensor) -> Result<Vec<T>> {
    count();
    t.to_vec1()
}

pub fn to_vec2<T: WithDType>(t: &Tensor) -> Result<Vec<Vec<T>>> {
    count();
    t.to_vec2()
}

pub fn to_vec3<T: WithDType>(t: &Tensor) -> Result<Vec<Vec<Vec<T>>>> {
    count();
    t.to_vec3()
}

/// A scalar tensor of any float dtype as f64.
pub fn scalar(t: &Tensor) -> Result<f64> {
    count();
    t.to_dtype(DType::F64)?.to_scalar::<f64>()
}
