//! The policy families that implement the model interface (`flow_policy.rs`).

pub mod diffusion_mlp;
pub mod flow_mlp;
pub mod mlp;
pub mod pi0;

use crate::flow_policy::PolicyArchitecture;
use robofft_policy::loaded_policy::PolicyArch;

/// A loaded bundle's architecture as the trainer builds and trains it.
pub fn architecture(arch: &PolicyArch) -> &dyn PolicyArchitecture {
    match arch {
        PolicyArch::Pi0(c) => c,
        PolicyArch::FlowMlp(b) => b,
    }
}
