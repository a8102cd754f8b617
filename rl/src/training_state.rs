//! Everything a run needs to continue exactly where it stopped, apart from the policy's weights: both
//! optimisers' moments and step counts, the value (and noise) head, the iteration, the episode counter and the
//! running reward scale's moments.
//! Random streams are derived from (seed, iteration), so no RNG state is stored. Saved as `state.safetensors`
//! (tensors, f32) + `state.json` (counters). The trainable tensors themselves are saved once, with the policy
//! (a run checkpoint's `pretrained_model/trained.safetensors`), and restored with [`Trainer::set_actor_tensors`];
//! states written before that kept them here as `actor.*`, which loading still accepts.

use crate::optim::AdamW;
use crate::trainer::Trainer;
use anyhow::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct TrainingCounters {
    pub iteration: usize,
    pub episode_counter: u64,
    pub actor_opt_step: usize,
    pub critic_opt_step: usize,
    /// Environment steps taken so far (for the x-axis of curves).
    pub env_steps: u64,
    /// RoboFFT-D's anchor: the best held-out success it was refreshed at (absent without an anchor).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub anchor_best: Option<f64>,
    /// DPPO's running reward scale: its moments (absent without `rl.critic.reward_scale_running`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reward_scale: Option<crate::gae::RunningRewardScale>,
}

impl AdamW {
    pub fn state_tensors(&self, prefix: &str) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.push((format!("{prefix}.m.{name}"), self.moments().0[i].clone()));
            out.push((format!("{prefix}.v.{name}"), self.moments().1[i].clone()));
        }
        out
    }

    pub fn load_state_tensors(&mut self, prefix: &str, t: &HashMap<String, Tensor>) -> Result<()> {
        let names: Vec<String> = self.vars.iter().map(|(n, _)| n.clone()).collect();
        for (i, name) in names.iter().enumerate() {
            for (which, slot) in [("m", 0), ("v", 1)] {
                let key = format!("{prefix}.{which}.{name}");
                let x = t.get(&key).with_context(|| format!("training state lacks `{key}`"))?;
                let want = self.vars[i].1.as_tensor().dims().to_vec();
                ensure!(x.dims() == want.as_slice(), "training state `{key}` has shape {:?}, the optimiser expects {want:?}", x.dims());
                self.set_moment(slot, i, x.clone());
            }
        }
        Ok(())
    }
}

impl Trainer {
    /// The state tensors and counters of this trainer.
    pub fn training_state(&self, env_steps: u64) -> (Vec<(String, Tensor)>, TrainingCounters) {
        let mut t: Vec<(String, Tensor)> = Vec::new();
        for (name, v) in &self.value_head.mlp.vars {
            t.push((format!("heads.{name}"), v.as_tensor().clone()));
        }
        if let Some(nh) = &self.noise_head {
            for (name, v) in &nh.mlp.vars {
                t.push((format!("heads.{name}"), v.as_tensor().clone()));
            }
        }
        t.extend(self.actor_optimizer().state_tensors("actor_opt"));
        t.extend(self.critic_optimizer().state_tensors("critic_opt"));
        if let Some(a) = &self.anchor {
            for (name, _) in &self.actor_vars {
                t.push((format!("anchor.{name}"), a.params.tensors()[name].clone()));
            }
        }
        let c = TrainingCounters {
            iteration: self.iteration,
            episode_counter: self.episode_counter(),
            actor_opt_step: self.actor_optimizer().step,
            critic_opt_step: self.critic_optimizer().step,
            env_steps,
            // −∞ (no evaluation yet) is not JSON: written as the lowest finite value, which compares the same.
            anchor_best: self.anchor.as_ref().map(|a| a.best.max(f64::MIN)),
            reward_scale: self.cfg.critic.reward_scale_running.then_some(self.reward_scale),
        };
        (t, c)
    }

    pub fn save_training_state(&self, dir: &Path, env_steps: u64) -> Result<()> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let (tensors, counters) = self.training_state(env_steps);
        let map: HashMap<String, Tensor> = tensors.into_iter().collect();
        // robofft's own streamed writer (a new temp file, then a rename; its errors name the file and the OS
        // error once), not candle's, which writes through a link at the name and repeats the OS error in its
        // chain. The names are prefixed (`heads.`, `actor_opt.`…), so the canonical layout leaves them as they are.
        robofft_model::weights::save(&map, &dir.join("state.safetensors"), robofft_model::weights::Layout::OpenpiConverted, candle_core::DType::F32)?;
        robofft_model::fsio::write_atomic(&dir.join("state.json"), &serde_json::to_vec_pretty(&counters)?)?;
        Ok(())
    }

    /// Restores a state written by `save_training_state` into a trainer built from the same config and
    /// the same initial policy. Returns the counters.
    pub fn load_training_state(&mut self, dir: &Path, device: &Device) -> Result<TrainingCounters> {
        let sp = dir.join("state.safetensors");
        // Checked to be a regular file first: a FIFO or a device in its place must not block or spin the read.
        robofft_model::fsio::check_regular(&sp)?;
        let t = candle_core::safetensors::load(&sp, device).with_context(|| format!("reading {}", sp.display()))?;
        let jp = dir.join("state.json");
        let c: TrainingCounters =
            serde_json::from_slice(&robofft_model::fsio::read_regular(&jp, 1 << 20)?).with_context(|| format!("parsing {}", jp.display()))?;
        let set = |prefix: &str, vars: &[(String, candle_core::Var)]| -> Result<()> {
            for (name, v) in vars {
                let key = format!("{prefix}.{name}");
                let x = t.get(&key).with_context(|| format!("{} lacks `{key}` (was it written by another config or train scope?)", sp.display()))?;
                if x.dims() != v.as_tensor().dims() {
                    bail!("{}: `{key}` has shape {:?}, the model expects {:?}", sp.display(), x.dims(), v.as_tensor().dims());
                }
                v.set(x)?;
            }
            Ok(())
        };
        if self.actor_vars.iter().any(|(name, _)| t.contains_key(&format!("actor.{name}"))) {
            set("actor", &self.actor_vars)?;
        }
        set("heads", &self.value_head.mlp.vars)?;
        if let Some(nh) = &self.noise_head {
            set("heads", &nh.mlp.vars)?;
        }
        self.actor_optimizer_mut().load_state_tensors("actor_opt", &t)?;
        self.critic_optimizer_mut().load_state_tensors("critic_opt", &t)?;
        self.actor_optimizer_mut().step = c.actor_opt_step;
        self.critic_optimizer_mut().step = c.critic_opt_step;
        if self.anchor.is_some() {
            let best =
                c.anchor_best.with_context(|| format!("{} has no anchor (was it written by a run without rl.surrogate.anchor_weight?)", jp.display()))?;
            let anchor: HashMap<String, Tensor> = t.iter().filter_map(|(k, v)| Some((k.strip_prefix("anchor.")?.to_string(), v.clone()))).collect();
            self.restore_anchor(&anchor, best)?;
        }
        if self.cfg.critic.reward_scale_running {
            let r = c
                .reward_scale
                .with_context(|| format!("{} has no running reward scale (was it written by a run without rl.critic.reward_scale_running?)", jp.display()))?;
            ensure!(
                r.mean.is_finite() && r.var.is_finite() && r.var >= 0.0 && r.count.is_finite() && r.count > 0.0,
                "{}: the running reward scale {r:?} is not finite and positive",
                jp.display()
            );
            self.reward_scale = r;
        }
        self.iteration = c.iteration;
        self.set_episode_counter(c.episode_counter);
        Ok(c)
    }

    /// Sets every trainable tensor from `tensors` (canonical names; extra entries are ignored): what a resume
    /// reads from the checkpoint's policy.
    pub fn set_actor_tensors(&mut self, tensors: &HashMap<String, Tensor>, from: &Path) -> Result<()> {
        for (name, v) in &self.actor_vars {
            let x = tensors
                .get(name)
                .with_context(|| format!("{} lacks the trainable tensor `{name}` (was it written by another config or train scope?)", from.display()))?;
            if x.dims() != v.as_tensor().dims() {
                bail!("{}: `{name}` has shape {:?}, the model expects {:?}", from.display(), x.dims(), v.as_tensor().dims());
            }
            v.set(x)?;
        }
        Ok(())
    }
}
