//! One error type for the model crate. Every variant names what the user has to fix: the file, the key,
//! the shape or the value — never just "invalid input".

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The OS error is part of the message and deliberately not a `source`: a chained report would print it
    /// twice.
    #[error("{path}: {io}")]
    Io { path: PathBuf, io: std::io::Error },

    #[error("{path}: not a readable safetensors file ({msg}); is it truncated or corrupt?")]
    Safetensors { path: PathBuf, msg: String },

    #[error("{path}: the weights do not match the architecture\n{report}")]
    Keys { path: PathBuf, report: String },

    #[error("{path}: tensor `{key}` has dtype {dtype}, which robofft cannot read (f32, f16, bf16, f64 are supported)")]
    Dtype { path: PathBuf, key: String, dtype: String },

    #[error("{path}: bad config: {msg}")]
    Config { path: PathBuf, msg: String },

    #[error("tokenizer {path}: {msg}")]
    Tokenizer { path: PathBuf, msg: String },

    #[error("bad input: {0}")]
    Input(String),

    #[error(transparent)]
    Candle(#[from] candle_core::Error),
}

pub type Result<T> = std::result::Result<T, Error>;

pub(crate) fn io_err(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> Error {
    let path = path.into();
    move |io| Error::Io { path, io }
}
