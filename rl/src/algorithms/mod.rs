//! One file per policy objective, each implementing `algorithm::PolicyObjective`.

pub mod dppo;
pub mod drwr;
pub mod flow_noise;
pub mod flow_sde;
pub mod reinflow;
pub mod surrogate_ppo;
