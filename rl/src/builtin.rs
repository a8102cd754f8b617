//! The built-in task end to end: demonstrations → BC pretraining → evaluation → RL → evaluation.
//! Used by the learning test and by the CLI's quickstart.

use crate::config::RlConfig;
use crate::flow_policy::FlowPolicy;
use crate::pretrain::{collect_demos, norm_stats_from_demos, pretrain, PretrainConfig};
use crate::trainer::{Metrics, Trainer};
use anyhow::Result;
use candle_core::Device;
use robofft_env::arena::{Arena, ArenaConfig, Demonstrator};
use robofft_model::Pi0Config;
use robofft_policy::loaded_policy::LoadedPolicy;
use robofft_policy::policy_io::PolicyIo;

/// Held-out evaluation episodes start here (demos and training use ids far below).
pub const EVAL_EPISODE_BASE: u64 = robofft_env::evaluation::ARENA_EVAL_EPISODE_BASE;

/// The arena rendered at the model's resolution, with the model's camera slots.
pub fn arena_config(model_cfg: &Pi0Config) -> ArenaConfig {
    robofft_env::arena_run::arena_for_model(model_cfg.vision.image_size, model_cfg.num_cameras)
}

/// A behaviour-cloned policy and its BC loss curve.
pub type BcResult = (LoadedPolicy, Vec<f32>);

pub fn pretrain_builtin(model_cfg: &Pi0Config, demo: &Demonstrator, demos: usize, pcfg: &PretrainConfig, device: &Device) -> Result<BcResult> {
    pretrain_builtin_with_progress(model_cfg, None, demo, demos, pcfg, device, &|_, _| {})
}

/// `pretrain_builtin` with a callback after every BC step. With `init` of the same architecture, behaviour
/// cloning continues from that checkpoint (its weights, tokenizer and norm stats: the model's normalised
/// action space must not move under it), as an SFT run continues from a pretrained base; with `init` of the
/// other variant (π0 ↔ π0.5, same sizes), its shared weights and tokenizer are carried over
/// ([`LoadedPolicy::transplant`]) with norm stats from the demonstrations; without `init` it starts from
/// random weights and the demonstrations' norm stats.
pub fn pretrain_builtin_with_progress(
    model_cfg: &Pi0Config,
    init: Option<LoadedPolicy>,
    demo: &Demonstrator,
    demos: usize,
    pcfg: &PretrainConfig,
    device: &Device,
    on_step: &dyn Fn(usize, f32),
) -> Result<BcResult> {
    let model_cfg = model_cfg.clone();
    let arena = arena_config(&model_cfg);
    let data = collect_demos(&arena, demo, demos, 0, model_cfg.action_horizon, pcfg.seed);
    let demo_norm = || norm_stats_from_demos(&data, data[0].obs.state.len(), 2);
    let start = match init {
        Some(p) if *p.cfg() == model_cfg => p,
        Some(p) => p.transplant(model_cfg.clone(), demo_norm(), pcfg.seed, device)?.0,
        None => LoadedPolicy::random(model_cfg.clone(), pcfg.seed, Some(demo_norm()), device)?,
    };
    let (params, bc_curve) = pretrain(&model_cfg, start.params.clone(), &start.io, &data, 2, pcfg, device, on_step)?;
    let source = format!("{} + behaviour cloning", start.source);
    Ok((start.with_params(params, source), bc_curve))
}

pub fn eval_success(model: &dyn FlowPolicy, io: &PolicyIo, episodes: usize, steps: usize, replan: usize, num_envs: usize, seed: u64) -> Result<f64> {
    let (num_cameras, image_size) = model.cameras();
    let mut actor = crate::eval_actor::trainer_actor(model, io, steps, replan);
    Ok(robofft_env::arena_run::evaluate_arena(
        &robofft_env::arena_run::arena_for_model(image_size, num_cameras),
        &mut actor,
        episodes,
        num_envs,
        seed,
        &mut |_| {},
    )?
    .success())
}

/// Runs `cfg.iterations` RL iterations on the arena from `start`; calls `on_iter` after each.
pub fn finetune_builtin(start: &LoadedPolicy, cfg: RlConfig, device: &Device, mut on_iter: impl FnMut(&Trainer, &Metrics)) -> Result<Trainer> {
    let arena_cfg = arena_config(start.cfg());
    let mut env = Arena::new(arena_cfg, cfg.rollout.num_envs);
    let mut trainer = Trainer::new(cfg.clone().checked()?, start.cfg(), start.params.clone(), device)?;
    for _ in 0..cfg.iterations {
        let m = trainer.iterate(&start.io, &mut env)?;
        on_iter(&trainer, &m);
    }
    Ok(trainer)
}
