//! A finetuning run as a library component: its phases as functions, called in order by [`Run::run`]
//! (CleanRL's loop, one level up): open (start policy, envs, trainer) → resume or baseline evaluation →
//! per iteration: collect → update → evaluate (on its cadence) → record (metrics.jsonl, console) →
//! checkpoint (on its cadence) — until the last iteration or a stop request. The CLI (`finetune.rs`) only
//! parses arguments, prepares the run directory and turns Ctrl-C into a stop request.

use crate::run_config::RunConfig;
use crate::run_dir::RunDir;
use crate::{say, say_err};
use anyhow::{bail, Context, Result};
use candle_core::{DType, Device};
use robofft_env::arena::Demonstrator;
use robofft_env::evaluation::EvalRequest;
use robofft_env::RunEnv;
use robofft_model::checkpoint::Checkpoint;
use robofft_model::delta::BaseRef;
use robofft_model::weights::Layout;
use robofft_model::Pi0Config;
use robofft_policy::loaded_policy::LoadedPolicy;
use robofft_policy::{load, LoadOptions};
use robofft_rl::builtin::pretrain_builtin_with_progress;
use robofft_rl::metrics::{self as key, Metrics};
use robofft_rl::pretrain::PretrainConfig;
use robofft_rl::Trainer;
use serde_json::json;

/// Builds the policy RL starts from, writing it to `initial_policy/` when the run made it (so a resume
/// neither re-pretrains nor depends on a random seed).
fn start_policy(cfg: &RunConfig, rd: &RunDir, dev: &Device) -> Result<LoadedPolicy> {
    let scope = cfg.rl.train_scope;
    let trains = |n: &str| scope.trains(n);
    let opts = LoadOptions {
        revision: &cfg.policy.revision,
        tokenizer: cfg.policy.tokenizer.as_deref(),
        seed: cfg.rl.seed,
        device: dev,
        precision: cfg.policy.precision,
        trains: &trains,
    };
    let init_dir = rd.root.join("initial_policy");
    if init_dir.join("model.safetensors").is_file() {
        return robofft_policy::resolve::load_dir(&init_dir, &LoadOptions { tokenizer: None, ..opts });
    }
    let made = if let Some(p) = &cfg.pretrain {
        if cfg.policy.checkpoint != "builtin:tiny" {
            bail!("[pretrain] starts from policy.checkpoint = \"builtin:tiny\", not `{}`", cfg.policy.checkpoint);
        }
        say!("[pretrain] behaviour cloning the tiny π0 on {} built-in demonstrations, {} steps", p.demos, p.steps);
        let t0 = std::time::Instant::now();
        let pcfg = PretrainConfig { steps: p.steps, batch_size: p.batch_size, lr: p.lr, seed: cfg.rl.seed, ..Default::default() };
        let bar = crate::progress::steps_bar(p.steps as u64, "BC");
        let (pre, curve) = pretrain_builtin_with_progress(&Pi0Config::tiny(), None, &Demonstrator::default(), p.demos, &pcfg, dev, &|s, loss| {
            bar.set_position(s as u64);
            bar.set_message(format!("loss {loss:.3}"));
        })?;
        bar.finish_and_clear();
        say!("[pretrain] loss {:.3} → {:.3} in {:.0} s", curve[0], curve.last().copied().unwrap_or(f32::NAN), t0.elapsed().as_secs_f64());
        let mut pre = LoadedPolicy { source: "builtin:tiny + behaviour cloning".into(), ..pre };
        // Made in memory in f32: kept in the run's precision as a loaded policy is.
        robofft_policy::resolve::apply_precision(&mut pre.params, cfg.policy.precision, &trains)?;
        Some(pre)
    } else if cfg.policy.checkpoint == "builtin:tiny" {
        Some(load("builtin:tiny", &LoadOptions { revision: "", tokenizer: None, ..opts })?)
    } else {
        None
    };
    let mut policy = match made {
        Some(p) => p,
        None => load(&cfg.policy.checkpoint, &opts)?,
    };
    if policy.base_weights.is_none() {
        // Made in memory (or compiled in): written once, atomically, so a resume finds the whole initial policy
        // or none, and the run's checkpoints have a file to refer to for the tensors they do not train.
        policy.write(&init_dir, &policy.params, Layout::Lerobot, DType::F32, "robofft", cfg.rl.rollout.replan_steps, false)?;
        policy.base_weights = Some(init_dir.join("model.safetensors"));
    }
    Ok(policy)
}

/// Whether `policy` can act in an env of `kind` (`task` for Robomimic), checked before any simulator starts:
/// the policy's observation and action widths against the task's, its family against the env's inputs.
pub fn check_policy_fits_env(
    policy: &LoadedPolicy,
    kind: &robofft_libero_bridge::EnvKind,
    task: Option<robofft_libero_bridge::robomimic_env::Task>,
) -> Result<()> {
    use robofft_libero_bridge::EnvKind;
    use robofft_policy::loaded_policy::PolicyArch;
    match (&policy.arch, kind, task) {
        (PolicyArch::FlowMlp(b), EnvKind::Robomimic, Some(t)) => {
            let a = &b.architecture;
            if (a.obs_dim, a.action_dim) != (t.obs_dim(), t.action_dim()) {
                bail!(
                    "{} is a flow MLP for {}-D states and {}-D actions; Robomimic {} has {}-D states and {}-D actions (a policy of another task?)",
                    policy.source,
                    a.obs_dim,
                    a.action_dim,
                    t.name(),
                    t.obs_dim(),
                    t.action_dim()
                );
            }
            if let Some(made_for) = b.env.as_ref().and_then(|e| e.get("task")).and_then(|t| t.as_str()) {
                if made_for != t.name() {
                    bail!("{} was made for Robomimic {made_for}, the run's env.task is {}", policy.source, t.name());
                }
            }
            if a.action_horizon < t.act_steps() {
                bail!("{} makes chunks of {} actions, Robomimic {} executes {} per call", policy.source, a.action_horizon, t.name(), t.act_steps());
            }
            Ok(())
        }
        (PolicyArch::Pi0(_), EnvKind::Robomimic, _) => {
            bail!(
                "{} is a π0 policy, which reads camera images; Robomimic runs state-only here: use a flow MLP bundle (`robofft pretrain --robomimic …`)",
                policy.source
            )
        }
        (PolicyArch::FlowMlp(_), EnvKind::Libero | EnvKind::Arena, _) => {
            bail!("{} is a Robomimic flow MLP (state input); env.kind = {kind:?} needs a π0 policy", policy.source)
        }
        _ => Ok(()),
    }
}

/// An open run: everything its phases share.
pub struct Run {
    pub cfg: RunConfig,
    pub rd: RunDir,
    pub start: LoadedPolicy,
    pub trainer: Trainer,
    envs: Box<dyn RunEnv>,
    device: Device,
    /// Environment steps of the run so far (the x-axis of its curves).
    pub env_steps: u64,
    rollout_bar: crate::progress::Progress,
    /// The file of the start policy's weights and its content hash: what every checkpoint refers to for the
    /// tensors the run does not train.
    pub base: BaseRef,
    /// The run's TensorBoard event files, (re)written from metrics.jsonl once resume has settled it.
    board: Option<crate::tensorboard::Board>,
    /// When this process started the run, and the iteration it started from (elapsed time and ETA).
    session_start: (std::time::Instant, usize),
}

/// How a run ended.
#[derive(Debug, PartialEq, Eq)]
pub enum Ended {
    /// Every iteration done.
    Done,
    /// Stopped on request after saving the iteration it was in.
    Stopped,
}

impl Run {
    /// The start policy, the environments and the trainer of the run in `rd`, on `cfg.run.device`.
    pub fn open(cfg: RunConfig, rd: RunDir) -> Result<Self> {
        let device = crate::device::parse(&cfg.run.device)?;
        rd.check_no_links()?;
        let mut start = start_policy(&cfg, &rd, &device)?;
        cfg.policy.apply(&mut start.io);
        say!(
            "[finetune] run {} — policy {}, {:?} on {:?} with {} envs, {} iterations, {}",
            rd.root.display(),
            start.source,
            cfg.rl.algorithm,
            cfg.env.kind,
            cfg.rl.rollout.num_envs,
            cfg.rl.iterations,
            cfg.run.device
        );
        say!("[finetune] {}", start.io_report);
        let base_path = start.base_weights.clone().context("the start policy has no weights file")?;
        let t0 = std::time::Instant::now();
        let base = BaseRef::of(&base_path)?;
        say!(
            "[finetune] base weights {} ({:.2} GB, blake3 {}…, hashed in {:.1} s)",
            base.weights.display(),
            base.bytes as f64 / 1e9,
            &base.blake3[..16],
            t0.elapsed().as_secs_f64()
        );
        let task = match cfg.env.kind {
            robofft_libero_bridge::EnvKind::Robomimic => Some(cfg.env.robomimic_task()?),
            _ => None,
        };
        check_policy_fits_env(&start, &cfg.env.kind, task)?;
        robofft_rl::algorithm::check_policy_family(&cfg.rl, start.arch.family(), &start.source)?;
        let envs = robofft_libero_bridge::make_env_for(&cfg.env, cfg.rl.rollout.num_envs, start.arch.cameras(), cfg.eval.videos > 0)?;
        let mut trainer = Trainer::new(cfg.rl.clone(), robofft_rl::policies::architecture(&start.arch), start.params.clone(), &device)?;
        // Decided again at every iteration's start (the free memory moves); this is the first decision.
        say!("[finetune] prefix: {}", trainer.prefix_plan().why);
        let update_bar = crate::progress::steps_bar(0, "update");
        trainer.on_update_step = Some(Box::new(move |done, planned| {
            update_bar.set_length(planned as u64);
            update_bar.set_position(done as u64);
            if done == planned {
                update_bar.reset();
            }
        }));
        let rollout_bar = crate::progress::bar(0, "rollout");
        let bar = rollout_bar.clone();
        trainer.on_rollout_episode = Some(Box::new(move |done, planned| {
            bar.set_length(planned as u64);
            bar.set_position(done as u64);
        }));
        Ok(Self { cfg, rd, start, trainer, envs, device, env_steps: 0, rollout_bar, base, board: None, session_start: (std::time::Instant::now(), 0) })
    }

    /// With `resume`, continues from the newest checkpoint that verifies (training state, env steps,
    /// metrics cut back to it), setting unusable newer ones aside with a message; otherwise — or when there
    /// is no checkpoint yet — starts at iteration 0 with a baseline evaluation when evaluations are on.
    /// Leftovers of a killed process that carry robofft's marker are removed first; others are only named.
    pub fn resume_or_start(&mut self, resume: bool) -> Result<()> {
        let (removed, left) = self.rd.clean_leftovers()?;
        for p in removed {
            say!("[finetune] removed {}, left half-written by an interrupted process", p.display());
        }
        if !left.is_empty() {
            say_err!(
                "warning: {} look like temp files of an interrupted write but carry no proof that robofft made them; left as they are (remove them yourself if they are leftovers)",
                robofft_model::owned::describe(&left)
            );
        }
        if resume {
            let (found, unusable) = self.rd.newest_valid_checkpoint()?;
            for (dir, why) in &unusable {
                let aside = self.rd.set_aside(dir)?;
                say!("[finetune] checkpoint {} is unusable ({why}); moved it to {}", dir.display(), aside.display());
            }
            match found {
                Some((it, dir)) => {
                    let restored = self
                        .trainer
                        .load_training_state(&dir.join("training_state"), &self.device)
                        .and_then(|c| self.restore_trained(&dir.join("pretrained_model")).map(|_| c));
                    let c = restored.with_context(|| {
                        // The header checks passed but the contents did not load: name the older checkpoints that
                        // verify, so the user can choose to go back to one (robofft does not do it silently).
                        let older: Vec<String> = self
                            .rd
                            .checkpoint_dirs()
                            .unwrap_or_default()
                            .into_iter()
                            .filter(|(i, d)| *i < it && crate::run_dir::verify_checkpoint(d, *i).is_ok())
                            .map(|(i, _)| format!("{i:06}"))
                            .collect();
                        format!(
                            "resuming from {} (iteration {it}){}",
                            dir.display(),
                            if older.is_empty() {
                                " — no older checkpoint verifies either".to_string()
                            } else {
                                format!(
                                    "; older checkpoints that verify: {} — to resume from {}, move {} aside yourself (e.g. `mv {} {}.bad`)",
                                    older.join(", "),
                                    older[0],
                                    dir.display(),
                                    dir.display(),
                                    dir.display()
                                )
                            }
                        )
                    })?;
                    self.env_steps = c.env_steps;
                    self.rd.truncate_metrics(Some(c.iteration))?;
                    self.open_board()?;
                    say!("[finetune] resumed from {} (iteration {it}, {} env steps)", dir.display(), self.env_steps);
                    return Ok(());
                }
                None => say!("[finetune] {} has no usable checkpoint yet: starting at iteration 0", self.rd.root.display()),
            }
        }
        self.rd.truncate_metrics(None)?;
        self.open_board()?;
        if self.cfg.eval.every > 0 {
            let ev = self.evaluate(0)?;
            say!("[eval] iteration 0: success {:.1}%", 100.0 * ev[0].1);
            let mut rec = json!({ key::ITERATION: 0, key::ENV_STEPS: 0 });
            for (k, v) in ev {
                rec[k] = json!(v);
            }
            self.append_record(rec)?;
        }
        Ok(())
    }

    /// Writes the event files whole from metrics.jsonl as resume left it (see [`crate::tensorboard`]).
    fn open_board(&mut self) -> Result<()> {
        self.session_start = (std::time::Instant::now(), self.trainer.iteration);
        self.board = Some(crate::tensorboard::Board::rebuild(&self.rd, &self.rd.read_metrics()?, &self.cfg.to_resolved_toml()?)?);
        Ok(())
    }

    /// Stamps a record with its wall-clock time and appends it to metrics.jsonl and the event files.
    fn append_record(&mut self, mut rec: serde_json::Value) -> Result<()> {
        rec[crate::tensorboard::WALL_TIME] = json!((crate::tensorboard::now_unix() * 1e3).round() / 1e3);
        self.rd.append_metrics(&rec)?;
        if let Some(b) = self.board.as_mut() {
            b.append(&rec)?;
        }
        Ok(())
    }

    /// Rollout of the current policy and its advantages.
    pub fn collect(&mut self) -> Result<robofft_rl::trainer::Rollout> {
        let r = self.trainer.collect(&self.start.io, self.envs.vec_env());
        self.rollout_bar.reset();
        let r = r?;
        self.env_steps += r.metrics.get(key::ENV_STEPS_ITER).copied().unwrap_or(0.0) as u64;
        Ok(r)
    }

    /// The update epochs on a rollout; the iteration's metrics.
    pub fn update(&mut self, rollout: robofft_rl::trainer::Rollout) -> Result<Metrics> {
        self.trainer.update(rollout)
    }

    /// Held-out evaluation of the current policy with the ODE sampler: `eval/success` (fraction) and friends.
    pub fn evaluate(&mut self, iteration: usize) -> Result<Vec<(String, f64)>> {
        let (cfg, rl) = (&self.cfg, &self.cfg.rl);
        let request = EvalRequest {
            episodes: cfg.eval.episodes,
            tasks: cfg.eval.tasks.clone(),
            videos_per_task: cfg.eval.videos,
            max_steps: cfg.eval.max_steps,
            rollout_denoise_steps: rl.rollout.denoise_steps,
            replan_steps: rl.rollout.replan_steps,
            run_seed: rl.seed,
        };
        let protocol = self.envs.eval_protocol(&request);
        let mut actor = robofft_rl::eval_actor::trainer_actor(&*self.trainer.model, &self.start.io, protocol.denoise_steps, protocol.replan_steps);
        let mut report = self.envs.evaluate(&mut actor, &protocol, &mut |_| {})?;
        let mut metrics = vec![(key::EVAL_SUCCESS.into(), report.success()), (key::EVAL_EPISODES.into(), report.n_episodes() as f64)];
        if let Some(refreshed) = self.trainer.record_evaluation(report.success())? {
            metrics.push((key::ANCHOR_REFRESHED.into(), if refreshed { 1.0 } else { 0.0 }));
        }
        // An env with a protocol record (LIBERO) also keeps its eval_info.json, videos, episode lengths and
        // infrastructure failures; the arena's evaluation records its success and episode count only.
        if report.protocol.is_some() {
            // Every level below the run directory is made (or checked) as a real directory, refusing links.
            let videos = self.rd.root.join("videos").join(format!("iteration_{iteration:06}"));
            report.write_videos(&self.rd.root, &videos, &crate::video::write_video)?;
            let out = self.rd.subdir(&format!("eval/iteration_{iteration:06}"))?;
            robofft_model::fsio::write_atomic(&out.join("eval_info.json"), serde_json::to_string_pretty(&report.to_json())?.as_bytes())?;
            metrics.push((key::EVAL_EPISODE_LEN.into(), report.episode_len_mean()));
            metrics.push((key::EVAL_INFRA_FAILURES.into(), report.infra_failures() as f64));
            // A multi-task suite: each task's success too, `eval/success/<suite>_<task>` (the videos' group
            // name), so TensorBoard draws one curve per task beside the mean.
            if report.tasks.len() > 1 {
                let group = report.protocol.as_ref().map_or(String::new(), |p| p.group.clone());
                for t in report.tasks.iter().filter(|t| t.n_episodes() > 0) {
                    metrics.push((format!("{}/{group}_{}", key::EVAL_SUCCESS, t.task_id), t.success()));
                }
            }
        }
        Ok(metrics)
    }

    /// Appends the iteration's record to metrics.jsonl and prints its console line.
    pub fn record(&mut self, m: &Metrics, eval: &[(String, f64)]) -> Result<()> {
        let it = self.trainer.iteration;
        let mut rec = json!({ key::ITERATION: it, key::ENV_STEPS: self.env_steps });
        for (k, v) in m.iter().filter(|(k, _)| k.as_str() != key::ITERATION).chain(eval.iter().map(|(k, v)| (k, v))) {
            rec[k] = json!(v);
        }
        self.append_record(rec)?;
        // A metric the algorithm does not produce (KL(ref) without a reference, the ratio for DRWR) shows as "–".
        let g = |k: &str, digits: usize| m.get(k).map_or_else(|| "–".to_string(), |v| format!("{v:.digits$}"));
        let eval = eval.iter().find(|(k, _)| k == key::EVAL_SUCCESS).map(|(_, s)| format!("  eval {:.1}%", 100.0 * s)).unwrap_or_default();
        // This session's pace carries the ETA (a resumed run's earlier sessions ran on another clock).
        let (t0, it0) = self.session_start;
        let elapsed = t0.elapsed();
        let left = self.cfg.rl.iterations.saturating_sub(it);
        let eta =
            if it > it0 && left > 0 { format!("  eta {}", crate::progress::hms(elapsed.mul_f64(left as f64 / (it - it0) as f64))) } else { String::new() };
        say!(
            "[it {it:>4}/{}] success {}  len {}  ratio {} [{}, {}]  clip {}  KL(ref) {}  KL(old) {}  loss π {} V {}  EV {}  {}s + {}s{eval}  elapsed {}{eta}",
            self.cfg.rl.iterations,
            g(key::ENV_SUCCESS, 2),
            g(key::ENV_EPISODE_LEN, 0),
            g(key::RATIO, 3),
            g(key::RATIO_MIN, 2),
            g(key::RATIO_MAX, 2),
            g(key::CLIP_FRACTION, 2),
            g(key::KL_REF, 4),
            g(key::APPROX_KL, 4),
            g(key::POLICY_LOSS, 4),
            g(key::VALUE_LOSS, 4),
            g(key::EXPLAINED_VARIANCE, 2),
            g(key::TIME_ROLLOUT, 1),
            g(key::TIME_UPDATE, 1),
            crate::progress::hms(elapsed),
        );
        Ok(())
    }

    /// Puts a checkpoint's trained tensors into the trainer, after checking they were trained from this run's
    /// base weights.
    fn restore_trained(&mut self, policy_dir: &std::path::Path) -> Result<()> {
        if robofft_model::flow_mlp::non_pi0_family(policy_dir)?.is_some() {
            // A flow MLP run checkpoint is a whole bundle: every tensor of it trains.
            let tensors = robofft_model::flow_mlp::FlowMlpBundle::open(policy_dir)?.load(&self.device)?.into_tensors();
            return self.trainer.set_actor_tensors(&tensors, policy_dir);
        }
        let ck = Checkpoint::open(policy_dir)?;
        let tensors = match &ck.trained {
            Some((_, recorded)) => {
                if (recorded.bytes, &recorded.blake3) != (self.base.bytes, &self.base.blake3) {
                    bail!(
                        "{} was trained from {} ({} bytes, blake3 {}…), but this run's start policy is now {} ({} bytes, blake3 {}…): the base weights changed. Restore them, or start a new run",
                        policy_dir.display(),
                        recorded.weights.display(),
                        recorded.bytes,
                        &recorded.blake3[..16],
                        self.base.weights.display(),
                        self.base.bytes,
                        &self.base.blake3[..16]
                    );
                }
                ck.trained_tensors(&self.device)?
            }
            // A checkpoint written with the whole model (before run checkpoints held only what changed).
            None => ck.load_weights(&self.device)?.tensors,
        };
        self.trainer.set_actor_tensors(&tensors, policy_dir)
    }

    /// The base reference a checkpoint records: a base inside the run directory (`initial_policy/`) by a path
    /// relative to `checkpoints/<iteration>/pretrained_model`, so the run directory can be moved whole.
    fn base_for_checkpoints(&self) -> BaseRef {
        let root = std::fs::canonicalize(&self.rd.root).unwrap_or_else(|_| self.rd.root.clone());
        match self.base.weights.strip_prefix(&root) {
            Ok(inside) => BaseRef { weights: std::path::Path::new("../../..").join(inside), ..self.base.clone() },
            Err(_) => self.base.clone(),
        }
    }

    /// Saves the current iteration atomically (inference weights + training state), prunes old ones,
    /// redraws the plots. Returns the checkpoint directory.
    pub fn checkpoint(&self) -> Result<std::path::PathBuf> {
        let (start, trainer, cfg) = (&self.start, &self.trainer, &self.cfg);
        let bad = trainer.non_finite_tensors()?;
        if !bad.is_empty() {
            bail!(
                "iteration {}: {} trainable tensors hold NaN or ±inf ({}); not saved, the previous checkpoint is the last good one",
                trainer.iteration,
                bad.len(),
                bad.iter().take(5).cloned().collect::<Vec<_>>().join(", ")
            );
        }
        let dir = self.rd.save_checkpoint(trainer.iteration, |tmp| {
            // The policy as what changed (the trainable tensors) over the base file: a 3.3B π0 with its VLM
            // frozen saves its 0.3B expert, streamed tensor by tensor, not the whole model.
            let trainable: Vec<String> = trainer.actor_vars.iter().map(|(n, _)| n.clone()).collect();
            start.write_delta(&tmp.join("pretrained_model"), &trainer.params, &trainable, &self.base_for_checkpoints(), cfg.rl.rollout.replan_steps)?;
            trainer.save_training_state(&tmp.join("training_state"), self.env_steps)?;
            Ok(())
        })?;
        self.rd.prune(cfg.run.keep)?;
        if let Err(e) = crate::plots::write_plots(&self.rd) {
            tracing::warn!("plots not written: {e:#}");
        }
        Ok(dir)
    }

    /// The iterations, in order, until the last one or until a stop is requested (`robofft_rl::interrupt`).
    /// A stop during a rollout discards the rollout (θ is still the last finished iteration's, which is then
    /// saved if it was not yet); a stop during an update discards that iteration (θ is part-way through it:
    /// nothing is saved, the last checkpoint stands); a stop during or after an evaluation saves the finished
    /// iteration. The run then returns [`Ended::Stopped`] or the interruption.
    pub fn run(&mut self) -> Result<Ended> {
        let total = self.cfg.rl.iterations;
        let stop = || robofft_rl::interrupt::requested().is_some();
        while self.trainer.iteration < total {
            let rollout = match self.collect() {
                Ok(r) => r,
                Err(e) if robofft_rl::interrupt::cause(&e).is_some() => {
                    let it = self.trainer.iteration;
                    if it > 0 && self.rd.last_checkpoint()?.map(|(i, _)| i) != Some(it) {
                        let dir = self.checkpoint()?;
                        self.say_interrupted(&format!("during the rollout of iteration {}; iteration {it} is saved as {}", it + 1, dir.display()));
                    } else {
                        self.say_interrupted(&format!("during the rollout of iteration {}", it + 1));
                    }
                    return Err(e);
                }
                Err(e) => return Err(e),
            };
            let m = match self.update(rollout) {
                Ok(m) => m,
                Err(e) => {
                    if robofft_rl::interrupt::cause(&e).is_some() {
                        self.say_interrupted(&format!("during the update of iteration {}, which is not saved", self.trainer.iteration + 1));
                    }
                    return Err(e);
                }
            };
            let it = self.trainer.iteration;
            let (mut stopping, last) = (stop(), it == total);
            let every = self.cfg.eval.every;
            let eval = if !stopping && every > 0 && (it.is_multiple_of(every) || last) || (last && every == 0) {
                match self.evaluate(it) {
                    Ok(ev) => ev,
                    // The iteration itself is whole: it is recorded and saved without its evaluation.
                    Err(e) if robofft_rl::interrupt::cause(&e).is_some() => {
                        stopping = true;
                        vec![]
                    }
                    Err(e) => return Err(e),
                }
            } else {
                vec![]
            };
            self.record(&m, &eval)?;
            if it.is_multiple_of(self.cfg.run.save_every) || last || stopping {
                // The save's own peak, beside the iteration's: a save must never be what runs out of memory.
                let iteration_peak = crate::memory::status_kb("VmHWM:").ok();
                let before = crate::memory::status_kb("VmRSS:").ok();
                let reset = crate::memory::reset_peak().is_ok();
                let t0 = std::time::Instant::now();
                let dir = self.checkpoint()?;
                let save_peak = crate::memory::status_kb("VmHWM:").ok().filter(|_| reset);
                let gb = |kb: Option<u64>| kb.map_or("?".to_string(), |kb| format!("{:.2} GB", kb as f64 / 1e6));
                say!(
                    "[finetune] saved {} ({:.1} MB) in {:.1} s; RSS {} before the save, peak {} while saving, peak {} in the iterations before",
                    dir.display(),
                    dir_bytes(&dir) as f64 / 1e6,
                    t0.elapsed().as_secs_f64(),
                    gb(before),
                    gb(save_peak),
                    gb(iteration_peak)
                );
                let _ = crate::memory::reset_peak();
                if stopping {
                    self.say_interrupted(&format!("after iteration {it}, saved as {}", dir.display()));
                    return Ok(Ended::Stopped);
                }
            }
        }
        summary(&self.rd)?;
        Ok(Ended::Done)
    }
}

impl Run {
    /// Where an interrupted run stopped and how to go on.
    fn say_interrupted(&self, when: &str) {
        let last = self.rd.last_checkpoint().ok().flatten();
        let how = match &last {
            Some((it, _)) => format!("the last checkpoint is iteration {it}; continue with `robofft finetune --resume {}`", self.rd.root.display()),
            None => format!("no checkpoint was saved yet; `robofft finetune --resume {}` starts it again", self.rd.root.display()),
        };
        say_err!("[finetune] interrupted {when}; {how}");
    }
}

/// Bytes of the files under `dir`.
fn dir_bytes(dir: &std::path::Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else { return 0 };
    entries
        .filter_map(|e| e.ok())
        .map(|e| match e.file_type() {
            Ok(t) if t.is_dir() => dir_bytes(&e.path()),
            Ok(t) if t.is_file() => e.metadata().map_or(0, |m| m.len()),
            _ => 0,
        })
        .sum()
}

/// Before/after table from the metrics file.
fn summary(rd: &RunDir) -> Result<()> {
    let recs = rd.read_metrics()?;
    let evals: Vec<(u64, f64)> = recs.iter().filter_map(|r| Some((r[key::ITERATION].as_u64()?, r.get(key::EVAL_SUCCESS)?.as_f64()?))).collect();
    // Iterations that made no optimiser step (recorded from this change on): a run in which none trained
    // must not look like a finished finetune.
    let steps: Vec<f64> = recs.iter().filter_map(|r| r.get(key::OPTIMIZER_STEPS)?.as_f64()).collect();
    let idle = steps.iter().filter(|&&n| n == 0.0).count();
    if !steps.is_empty() && idle == steps.len() {
        bail!(
            "{}: none of the run's {} iterations trained anything (train/optimizer_steps = 0 in every one; the warnings above say why) — the policy is the one it started from",
            rd.root.display(),
            steps.len()
        );
    }
    if idle > 0 {
        say_err!("warning: {idle} of the run's {} iterations trained nothing (train/optimizer_steps = 0); see the warnings above", steps.len());
    }
    say!("[finetune] done: {}", rd.root.display());
    if let (Some(first), Some(last)) = (evals.first(), evals.last()) {
        say!("      | policy                 | held-out success |");
        say!("      |------------------------|------------------|");
        say!("      | iteration {:>4}         | {:>15.1}% |", first.0, 100.0 * first.1);
        if last.0 != first.0 {
            say!("      | iteration {:>4}         | {:>15.1}% |", last.0, 100.0 * last.1);
        }
    }
    if let Some((it, dir)) = rd.last_checkpoint()? {
        say!("      last checkpoint: {} (iteration {it}); export with `robofft export --run {} --out DIR`", dir.display(), rd.root.display());
    }
    Ok(())
}
