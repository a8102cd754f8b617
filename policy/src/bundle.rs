//! A policy's bundle read without its weights: the opened checkpoint (architecture, weights file, tokenizer
//! and norm stats found beside them) and its I/O conventions. Loading a policy starts here
//! ([`crate::LoadedPolicy`]); commands that only describe one (`info`, `tokenize`) stop here.

use crate::conventions::ResolvedIo;
use anyhow::Result;
use robofft_model::checkpoint::Checkpoint;
use robofft_model::tokenizer::PromptTokenizer;
use std::path::{Path, PathBuf};

pub struct Bundle {
    /// The architecture and the files of the directory (nothing read but config, headers' names, norm stats).
    pub checkpoint: Checkpoint,
    pub conventions: ResolvedIo,
}

impl Bundle {
    /// A checkpoint directory: its config, files and I/O conventions; the weights stay on disk.
    pub fn open(dir: &Path) -> Result<Self> {
        let checkpoint = Checkpoint::open(dir)?;
        let conventions = ResolvedIo::of(&checkpoint)?;
        Ok(Self { checkpoint, conventions })
    }

    /// The tokenizer file in force (`explicit`, else the one beside the weights, else openpi's cache) and the
    /// tokenizer it holds.
    pub fn tokenizer(&self, explicit: Option<&Path>) -> Result<(PathBuf, PromptTokenizer)> {
        let path = self.checkpoint.find_tokenizer(explicit)?;
        let tok = PromptTokenizer::from_file(&path)?;
        Ok((path, tok))
    }
}

/// A spec (a checkpoint directory or a hub id, as [`crate::load`] takes) as its [`Bundle`], without the weights.
pub fn inspect(spec: &str, revision: &str) -> Result<(PathBuf, Bundle)> {
    let dir = crate::resolve::resolve_checkpoint_dir(spec, revision)?;
    let bundle = Bundle::open(&dir)?;
    Ok((dir, bundle))
}
