//! LIBERO suites and their episode limits. The limits are not in any LIBERO package: openpi's evaluation
//! script sets them from the longest training demo of each suite (193/254/270/505/373 steps), RLinf's
//! training configs use their own.

use anyhow::{bail, Result};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Suite {
    Spatial,
    Object,
    Goal,
    Long,
    Ninety,
}

/// Which episode limit applies.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepLimit {
    /// openpi's evaluation: 220 / 280 / 300 / 520 / 400.
    Eval,
    /// RLinf's training rollouts: 240 / 240 / 320 / 480 (libero_90 has none there; the eval limit is used).
    Train,
    Custom(usize),
}

impl Suite {
    pub const ALL: [Suite; 5] = [Suite::Spatial, Suite::Object, Suite::Goal, Suite::Long, Suite::Ninety];

    pub fn parse(name: &str) -> Result<Self> {
        Ok(match name {
            "libero_spatial" | "spatial" => Suite::Spatial,
            "libero_object" | "object" => Suite::Object,
            "libero_goal" | "goal" => Suite::Goal,
            "libero_10" | "long" | "libero_long" => Suite::Long,
            "libero_90" | "90" => Suite::Ninety,
            _ => bail!("unknown LIBERO suite `{name}`; choose one of libero_spatial, libero_object, libero_goal, libero_10, libero_90"),
        })
    }

    /// The benchmark's own name, as LIBERO's `get_benchmark_dict` knows it.
    pub fn name(self) -> &'static str {
        match self {
            Suite::Spatial => "libero_spatial",
            Suite::Object => "libero_object",
            Suite::Goal => "libero_goal",
            Suite::Long => "libero_10",
            Suite::Ninety => "libero_90",
        }
    }

    pub fn num_tasks(self) -> usize {
        match self {
            Suite::Ninety => 90,
            _ => 10,
        }
    }

    pub fn max_steps(self, limit: StepLimit) -> usize {
        match (limit, self) {
            (StepLimit::Custom(n), _) => n,
            (StepLimit::Eval, Suite::Spatial) => 220,
            (StepLimit::Eval, Suite::Object) => 280,
            (StepLimit::Eval, Suite::Goal) => 300,
            (StepLimit::Eval, Suite::Long) => 520,
            (StepLimit::Eval | StepLimit::Train, Suite::Ninety) => 400,
            (StepLimit::Train, Suite::Spatial | Suite::Object) => 240,
            (StepLimit::Train, Suite::Goal) => 320,
            (StepLimit::Train, Suite::Long) => 480,
        }
    }
}
