//! The closed choices commands take, as clap `ValueEnum`s: clap lists the possible values in `--help` and in
//! the error for a value outside them, so no command keeps a hand parser. Each maps onto the type the
//! libraries use (`Precision`, `Layout`, candle's `DType`), which know nothing of clap.
//! The variants carry plain comments, not doc comments: those would switch `--help` to clap's long layout.

use candle_core::DType;
use robofft_model::weights::{Layout, Precision};

/// `--precision`: how the weights are kept and multiplied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PrecisionArg {
    // Every weight in f32.
    F32,
    // The frozen matrices kept in bf16 (half the memory), every product in f32.
    Bf16,
    // The frozen matrices kept and multiplied in bf16, as openpi runs its frozen weights.
    #[value(name = "bf16-compute")]
    Bf16Compute,
}

impl From<PrecisionArg> for Precision {
    fn from(p: PrecisionArg) -> Self {
        match p {
            PrecisionArg::F32 => Precision::F32,
            PrecisionArg::Bf16 => Precision::Bf16,
            PrecisionArg::Bf16Compute => Precision::Bf16Compute,
        }
    }
}

/// `--layout`: the tensor names a checkpoint is written with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LayoutArg {
    // lerobot's `PI0Policy.save_pretrained` (`model.` prefix).
    Lerobot,
    // openpi's JAX→PyTorch conversion (no prefix).
    #[value(alias = "openpi-converted")]
    Openpi,
    // lerobot before its transformers-4.52 module tree.
    #[value(name = "lerobot-legacy", hide = true)]
    LerobotLegacy,
}

impl From<LayoutArg> for Layout {
    fn from(l: LayoutArg) -> Self {
        match l {
            LayoutArg::Lerobot => Layout::Lerobot,
            LayoutArg::Openpi => Layout::OpenpiConverted,
            LayoutArg::LerobotLegacy => Layout::LerobotLegacy,
        }
    }
}

/// `--dtype`: what the written weights are stored as.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum DTypeArg {
    F32,
    Bf16,
    F16,
}

impl DTypeArg {
    /// As written on the command line (`f32`, `bf16`, `f16`).
    pub fn name(self) -> &'static str {
        match self {
            DTypeArg::F32 => "f32",
            DTypeArg::Bf16 => "bf16",
            DTypeArg::F16 => "f16",
        }
    }
}

impl From<DTypeArg> for DType {
    fn from(d: DTypeArg) -> Self {
        match d {
            DTypeArg::F32 => DType::F32,
            DTypeArg::Bf16 => DType::BF16,
            DTypeArg::F16 => DType::F16,
        }
    }
}
