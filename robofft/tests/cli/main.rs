//! The `robofft` binary end to end on the tiny model: init → info → sample, error paths, and parity of
//! `robofft sample` with the independent float64 numpy re-derivation in `tests/reference/pi0_reference.py`.
// Tests plant and read files freely (links, FIFOs, a user's files): the std calls robofft itself avoids.
#![allow(clippy::disallowed_methods)]

mod checkpoints;
mod common;
// The longest test (its corruption cases' robofft commands, one after another); named to start early among libtest's name-ordered
// tests, so that the other thread's tests overlap it instead of leaving a core idle at the end.
mod corruption_sweep;
mod data_loss;
mod faults;
mod gpu_bench;
mod observe;
mod ownership;
mod planted;
mod runs;
mod sample;
mod sizes;
mod tokenizer;
