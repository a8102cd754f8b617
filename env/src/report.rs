//! The typed evaluation report: per task, per episode, infrastructure failures, videos. Its figures are
//! read as fields ([`EvalReport::success`], …); `eval_info.json` is written from it in lerobot's layout
//! (`protocol`, `per_task`, `per_group`, `overall`).

use crate::EpisodeRecord;
use anyhow::Result;
use robofft_model::preprocess::RgbImage;
use serde_json::json;
use std::path::{Path, PathBuf};

/// The protocol an evaluation ran, as recorded in its report.
#[derive(Debug, Clone, PartialEq)]
pub struct ProtocolInfo {
    /// The benchmark group (LIBERO: the suite's name).
    pub group: String,
    pub trials_per_task: usize,
    pub num_steps_wait: usize,
    pub replan_steps: usize,
    pub denoise_steps: usize,
    pub max_steps: usize,
    pub seed: u64,
    pub fast_render: bool,
}

/// One evaluated episode.
#[derive(Debug, Clone)]
pub struct EpisodeReport {
    pub record: EpisodeRecord,
    pub init_state: usize,
    /// Frames kept for a video, until [`EvalReport::write_videos`] writes it.
    pub frames: Vec<RgbImage>,
    pub video: Option<PathBuf>,
}

/// One task's episodes, in init-state order.
#[derive(Debug, Clone)]
pub struct TaskReport {
    pub task_id: usize,
    pub name: String,
    pub language: String,
    pub episodes: Vec<EpisodeReport>,
}

impl TaskReport {
    /// Episodes that count (not lost to infrastructure failures).
    pub fn n_episodes(&self) -> usize {
        self.episodes.iter().filter(|e| !e.record.infra_failure).count()
    }
    pub fn successes(&self) -> usize {
        self.episodes.iter().filter(|e| !e.record.infra_failure && e.record.success).count()
    }
    pub fn infra_failures(&self) -> usize {
        self.episodes.len() - self.n_episodes()
    }
    /// Success rate (a fraction) over the episodes that count.
    pub fn success(&self) -> f64 {
        frac(self.successes(), self.n_episodes())
    }
    /// Success rate in percent over the episodes that count.
    pub fn pc_success(&self) -> f64 {
        pct(self.successes(), self.n_episodes())
    }
}

/// An evaluation's results.
#[derive(Debug, Clone)]
pub struct EvalReport {
    /// `None` for an env whose evaluation records only its success rate and episode count (the arena).
    pub protocol: Option<ProtocolInfo>,
    pub tasks: Vec<TaskReport>,
    /// Wall time of the episodes.
    pub eval_s: f64,
}

impl EvalReport {
    /// The arena's held-out evaluation: its episodes as one untitled task, no protocol record.
    pub fn untitled(records: Vec<EpisodeRecord>, eval_s: f64) -> Self {
        let episodes = records.into_iter().map(|record| EpisodeReport { record, init_state: 0, frames: vec![], video: None }).collect();
        Self { protocol: None, tasks: vec![TaskReport { task_id: 0, name: String::new(), language: String::new(), episodes }], eval_s }
    }

    fn episodes(&self) -> impl Iterator<Item = &EpisodeReport> {
        self.tasks.iter().flat_map(|t| &t.episodes)
    }
    pub fn n_episodes(&self) -> usize {
        self.tasks.iter().map(TaskReport::n_episodes).sum()
    }
    pub fn successes(&self) -> usize {
        self.tasks.iter().map(TaskReport::successes).sum()
    }
    pub fn infra_failures(&self) -> usize {
        self.tasks.iter().map(TaskReport::infra_failures).sum()
    }
    /// Success rate (a fraction) over the episodes that count; 0 when none does.
    pub fn success(&self) -> f64 {
        frac(self.successes(), self.n_episodes())
    }
    pub fn pc_success(&self) -> f64 {
        pct(self.successes(), self.n_episodes())
    }
    /// Mean length of every episode, lost ones included.
    pub fn episode_len_mean(&self) -> f64 {
        let n = self.episodes().count();
        if n == 0 {
            0.0
        } else {
            self.episodes().map(|e| e.record.length as f64).sum::<f64>() / n as f64
        }
    }
    pub fn video_paths(&self) -> Vec<String> {
        self.episodes().filter_map(|e| e.video.as_ref().map(|p| p.display().to_string())).collect()
    }

    /// Writes the kept frames as `dir/<group>_<task>/eval_episode_<init state>_<success|failure>` with
    /// `write` (which picks the container and returns the file), records the paths, and frees the frames.
    /// `dir` lies inside `root`, an output directory robofft owns: every level from `root` down is made as a
    /// real directory, and a link found at any of them is refused.
    pub fn write_videos(&mut self, root: &Path, dir: &Path, write: &dyn Fn(&Path, &[RgbImage]) -> Result<PathBuf>) -> Result<()> {
        let group = self.protocol.as_ref().map(|p| p.group.clone()).unwrap_or_default();
        let rel = dir.strip_prefix(root).map_err(|_| anyhow::anyhow!("{} is not inside {}", dir.display(), root.display()))?.to_path_buf();
        for t in &mut self.tasks {
            for e in t.episodes.iter_mut().filter(|e| !e.frames.is_empty()) {
                let outcome = if e.record.success { "success" } else { "failure" };
                let task_dir = robofft_model::fsio::create_dirs_below(root, &rel.join(format!("{group}_{}", t.task_id)))?;
                let stem = task_dir.join(format!("eval_episode_{}_{outcome}", e.init_state));
                e.video = Some(write(&stem, &e.frames)?);
                e.frames = vec![];
            }
        }
        Ok(())
    }

    /// lerobot's `eval_info.json` layout.
    pub fn to_json(&self) -> serde_json::Value {
        let group = self.protocol.as_ref().map(|p| p.group.clone()).unwrap_or_default();
        let per_task: Vec<serde_json::Value> = self
            .tasks
            .iter()
            .map(|t| {
                let eps = &t.episodes;
                let rewards: Vec<f64> = eps.iter().map(|e| if e.record.success { 1.0 } else { 0.0 }).collect();
                json!({
                    "task_group": group,
                    "task_id": t.task_id,
                    "task_name": t.name,
                    "language": t.language,
                    "pc_success": t.pc_success(),
                    "n_episodes": t.n_episodes(),
                    "infra_failures": t.infra_failures(),
                    "metrics": {
                        "init_states": eps.iter().map(|e| e.init_state).collect::<Vec<_>>(),
                        "successes": eps.iter().map(|e| e.record.success).collect::<Vec<_>>(),
                        "episode_lengths": eps.iter().map(|e| e.record.length).collect::<Vec<_>>(),
                        "infra_failure": eps.iter().map(|e| e.record.infra_failure).collect::<Vec<_>>(),
                        "sum_rewards": rewards,
                        "max_rewards": rewards,
                        "video_paths": eps.iter().filter_map(|e| e.video.as_ref().map(|p| p.display().to_string())).collect::<Vec<_>>(),
                    }
                })
            })
            .collect();
        let (succ, n, videos, mean_len) = (self.successes(), self.n_episodes(), self.video_paths(), self.episode_len_mean());
        let group_info = json!({ "pc_success": pct(succ, n), "n_episodes": n, "avg_sum_reward": frac(succ, n), "avg_max_reward": frac(succ, n), "episode_len_mean": mean_len, "video_paths": videos });
        let protocol = match &self.protocol {
            Some(p) => {
                json!({ "suite": p.group, "trials_per_task": p.trials_per_task, "num_steps_wait": p.num_steps_wait, "replan_steps": p.replan_steps, "denoise_steps": p.denoise_steps, "sampler": "ode", "max_steps": p.max_steps, "seed": p.seed, "fast_render": p.fast_render })
            }
            None => serde_json::Value::Null,
        };
        let infra = self.infra_failures();
        json!({
            "protocol": protocol,
            "per_task": per_task,
            "per_group": { group: group_info },
            "overall": { "pc_success": pct(succ, n), "n_episodes": n, "infra_failures": infra, "avg_sum_reward": frac(succ, n), "avg_max_reward": frac(succ, n), "episode_len_mean": mean_len, "eval_s": self.eval_s, "eval_ep_s": self.eval_s / (n + infra).max(1) as f64, "video_paths": videos },
        })
    }

    /// The per-task success table `robofft eval` prints.
    pub fn table(&self) -> Vec<String> {
        let mut lines = vec!["| task | instruction | success | episodes |".to_string(), "|---:|---|---:|---:|".to_string()];
        for t in &self.tasks {
            lines.push(format!("| {} | {} | {:.1}% | {} |", t.task_id, t.language, t.pc_success(), t.n_episodes()));
        }
        lines.push(format!("| all | | **{:.1}%** | {} |", self.pc_success(), self.n_episodes()));
        if self.infra_failures() > 0 {
            lines.push(format!("({} episodes lost to infrastructure failures are not counted)", self.infra_failures()));
        }
        lines
    }
}

fn frac(a: usize, n: usize) -> f64 {
    if n == 0 {
        0.0
    } else {
        a as f64 / n as f64
    }
}

fn pct(a: usize, n: usize) -> f64 {
    100.0 * frac(a, n)
}
