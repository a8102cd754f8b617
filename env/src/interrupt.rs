//! A stop request (Ctrl-C, SIGTERM) honoured at the next safe point: the CLI's signal handler records the
//! signal, and the long loops — every policy call of a rollout or an evaluation, every micro-batch of an
//! update, every behaviour-cloning step — check it and return [`Interrupted`], so that a run stops within
//! seconds, saves nothing half-updated, and its command exits with 128 + the signal (130, 143).

use std::sync::atomic::{AtomicI32, Ordering};

static SIGNAL: AtomicI32 = AtomicI32::new(0);

/// Records a stop request (async-signal-safe: one atomic store).
pub fn request(signal: i32) {
    SIGNAL.store(signal, Ordering::SeqCst);
}

/// The signal of a pending stop request, if any.
pub fn requested() -> Option<i32> {
    Some(SIGNAL.load(Ordering::SeqCst)).filter(|&s| s != 0)
}

/// `Err(Interrupted)` once a stop was requested: call it at each safe point.
pub fn check() -> Result<(), Interrupted> {
    match requested() {
        Some(signal) => Err(Interrupted { signal }),
        None => Ok(()),
    }
}

/// A run stopped on request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Interrupted {
    pub signal: i32,
}

impl Interrupted {
    /// The exit status a shell gives a process this signal killed.
    pub fn exit_code(self) -> i32 {
        128 + self.signal
    }

    pub fn name(self) -> &'static str {
        match self.signal {
            2 => "SIGINT",
            15 => "SIGTERM",
            1 => "SIGHUP",
            _ => "a signal",
        }
    }
}

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "interrupted ({})", self.name())
    }
}

impl std::error::Error for Interrupted {}

/// The interruption behind an error, looking through its context layers.
pub fn cause(e: &anyhow::Error) -> Option<Interrupted> {
    e.chain().find_map(|c| c.downcast_ref::<Interrupted>()).copied()
}
