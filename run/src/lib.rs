//! A finetuning run as a library: the run's phases ([`runner`]), its directory ([`run_dir`]), its config
//! ([`run_config`]), the console's progress lines ([`progress`]), studies of arms × seeds ([`study`]), the
//! figures it writes ([`plots`], [`video`]) and the LIBERO evaluation it runs ([`eval`]). The `robofft`
//! binary parses arguments (the closed choices as [`choices`], a device as [`device::DeviceSpec`]) and calls
//! in here; no benchmark code is part of a run.

pub mod choices;
pub mod device;
pub mod eval;
pub mod finetune;
pub mod log;
pub mod memory;
pub mod plots;
pub mod progress;
pub mod provenance;
pub mod run_config;
pub mod run_dir;
pub mod runner;
pub mod study;
pub mod tensorboard;
pub mod video;
