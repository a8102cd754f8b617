//! The policy families that implement the model interface (`flow_policy.rs`).

pub mod mlp;
pub mod pi0;
