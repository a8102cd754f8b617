//! Model crate tests on the tiny π0: masks, cache ≡ joint forward, gradients vs finite differences, weight
//! round trips and every bad-weights error, configs, tokenizer, preprocessing, samplers, loss.
// Tests plant and read files freely (links, FIFOs, a user's files): the std calls robofft itself avoids.
#![allow(clippy::disallowed_methods)]

mod attention;
mod common;
mod flow;
mod gradients;
mod io;
mod reading;
mod weight_files;
