//! `robofft bench`: each benchmark prints ratios measured side by side in one run. The `robofft` binary
//! parses `bench`'s arguments into [`bench::BenchArgs`] and calls [`bench::run`]; nothing here is part of a run.

pub mod bench;
mod bench_device;
mod bench_libero;
mod bench_memory;
mod bench_precision;
mod bench_robomimic;
mod bench_update;
