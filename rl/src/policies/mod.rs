//! The policy families that implement the model interface (`flow_policy.rs`).

pub mod flow_mlp;
pub mod mlp;
pub mod pi0;
