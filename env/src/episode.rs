//! Episode bookkeeping, in one place: what a finished episode records (the rollouts, the evaluation loop
//! and the LIBERO bridge all fill it through [`EpisodeRecord::record_step`]), and the episode ids of
//! benchmarks with fixed init states per task (encoded by the evaluation, decoded by the environment).

use crate::StepOutcome;

/// What a rollout records of one finished episode.
#[derive(Debug, Clone, Default)]
pub struct EpisodeRecord {
    pub episode: u64,
    pub success: bool,
    pub length: usize,
    pub ret: f32,
    pub infra_failure: bool,
}

impl EpisodeRecord {
    /// Counts one environment step of the episode.
    pub fn record_step(&mut self, out: &StepOutcome) {
        self.length += 1;
        self.ret += out.reward;
        self.success |= out.success;
        self.infra_failure |= out.infra_failure;
    }
}

/// Success rate over the episodes that count (infrastructure failures do not); 0 when none does.
pub fn success_rate(records: &[EpisodeRecord]) -> f64 {
    let counted: Vec<&EpisodeRecord> = records.iter().filter(|r| !r.infra_failure).collect();
    if counted.is_empty() {
        return 0.0;
    }
    counted.iter().filter(|r| r.success).count() as f64 / counted.len() as f64
}

/// Episode ids of a benchmark whose tasks each have `per_task` fixed init states (LIBERO: 50): episode `e`
/// runs the task at index `(e / per_task) % num_tasks` of the episode's task list, from init state
/// `e % per_task`, so ids `0..per_task·n` cover every (task, init state) pair once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TaskEpisodes {
    pub per_task: usize,
}

impl TaskEpisodes {
    /// The id of init state `init_state` of the task at index `task_index`.
    pub fn encode(self, task_index: usize, init_state: usize) -> u64 {
        (task_index * self.per_task.max(1) + init_state) as u64
    }

    /// (task index, init state) of an episode id, over a task list of `num_tasks`.
    pub fn decode(self, episode: u64, num_tasks: usize) -> (usize, usize) {
        let per = self.per_task.max(1) as u64;
        (((episode / per) % num_tasks.max(1) as u64) as usize, (episode % per) as usize)
    }
}
