//! Model crate tests on the tiny π0: masks, cache ≡ joint forward, gradients vs finite differences, weight
//! round trips and every bad-weights error, configs, tokenizer, preprocessing, samplers, loss.

mod attention;
mod common;
mod flow;
mod gradients;
mod io;
mod reading;
mod weight_files;
