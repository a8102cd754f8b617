//! π0 (Black et al., 2024) in candle: SigLIP + PaliGemma prefix expert + Gemma action expert with one
//! shared attention per layer, flow-matching velocity, cached sampling, and the flow-matching loss.
//! Numerics follow openpi (`models/pi0.py`); see `shared/docs/pi0.md` for every convention.

pub mod attention;
pub mod checkpoint;
pub mod config;
pub mod ddpm;
pub mod delta;
pub mod error;
pub mod flow;
pub mod flow_mlp;
pub mod fsio;
pub mod gemma;
pub mod host;
pub mod init;
pub mod kernels;
pub mod layers;
pub mod lerobot_processor;
pub mod lora;
pub mod norm_stats;
pub mod owned;
pub mod params;
pub mod pi0;
pub mod preprocess;
pub mod sentencepiece;
pub mod siglip;
pub mod tokenizer;
pub mod weights;

pub use config::Pi0Config;
pub use error::{Error, Result};
pub use flow::{sample_actions, Sampler};
pub use params::{all_finite, Params};
pub use pi0::{Observation, Pi0, PrefixCache};
