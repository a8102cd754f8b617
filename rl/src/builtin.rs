//! The built-in task end to end: demonstrations → BC pretraining → evaluation → RL → evaluation.
//! Used by the learning test and by the CLI's quickstart.

use crate::arena::{Arena, ArenaConfig, Demonstrator};
use crate::config::RlConfig;
use crate::policy_io::PolicyIo;
use crate::pretrain::{collect_demos, norm_stats_from_demos, pretrain, PretrainConfig};
use crate::rollout::{evaluate, success_rate};
use crate::trainer::{Metrics, Trainer};
use anyhow::Result;
use candle_core::Device;
use rand::SeedableRng;
use robofft_model::init::random_weights;
use robofft_model::tokenizer::{tiny_tokenizer_json, PromptTokenizer};
use robofft_model::{Params, Pi0, Pi0Config};

/// Held-out evaluation episodes start here (demos and training use ids far below).
pub const EVAL_EPISODE_BASE: u64 = 1 << 50;

pub struct Pretrained {
    pub model_cfg: Pi0Config,
    pub params: Params,
    pub io: PolicyIo,
    pub bc_curve: Vec<f32>,
}

impl Pretrained {
    /// A behaviour-cloned checkpoint directory (as `robofft pretrain` writes it): weights, tokenizer, norm stats.
    pub fn from_checkpoint(dir: &std::path::Path, device: &Device) -> Result<Self> {
        let ck = robofft_model::checkpoint::Checkpoint::open(dir)?;
        let tok_path = ck.tokenizer_path.clone().ok_or_else(|| {
            anyhow::anyhow!("{} has no tokenizer.json (the prompt tokenizer π0 needs; PaliGemma's is google/paligemma-3b-pt-224's)", dir.display())
        })?;
        let tok = PromptTokenizer::from_file(&tok_path)?;
        let (_, norm) = ck.norm_stats.clone().ok_or_else(|| {
            anyhow::anyhow!("{} has no norm stats (assets/<id>/norm_stats.json as openpi writes them, or lerobot's normaliser safetensors); compute them on the finetuning data first", dir.display())
        })?;
        let (_, params, _) = ck.load_model(device)?;
        Ok(Self { model_cfg: ck.config.clone(), params, io: PolicyIo::new(ck.config.clone(), tok, norm), bc_curve: vec![] })
    }
}

/// The arena rendered at the model's resolution, with the model's camera slots.
pub fn arena_config(model_cfg: &Pi0Config) -> ArenaConfig {
    ArenaConfig { image_size: model_cfg.vision.image_size, num_cameras: model_cfg.num_cameras, ..Default::default() }
}

pub fn tiny_io(cfg: &Pi0Config, norm: robofft_model::norm_stats::NormStats) -> Result<PolicyIo> {
    let json = serde_json::to_vec(&tiny_tokenizer_json(cfg.vocab_size)?)?;
    let tok = PromptTokenizer::from_bytes(&json, std::path::Path::new("<built-in tiny tokenizer>"))?;
    Ok(PolicyIo::new(cfg.clone(), tok, norm))
}

pub fn pretrain_builtin(model_cfg: &Pi0Config, demo: &Demonstrator, demos: usize, pcfg: &PretrainConfig, device: &Device) -> Result<Pretrained> {
    pretrain_builtin_with_progress(model_cfg, None, demo, demos, pcfg, device, &|_, _| {})
}

/// `pretrain_builtin` with a callback after every BC step. With `init`, behaviour cloning continues from that
/// checkpoint (its weights, tokenizer and norm stats: the model's normalised action space must not move
/// under it), as an SFT run continues from a pretrained base; otherwise it starts from random weights and
/// computes the norm stats on the demonstrations.
/// `model_cfg` is the architecture to build from random weights; with `init`, `init`'s own.
pub fn pretrain_builtin_with_progress(
    model_cfg: &Pi0Config,
    init: Option<Pretrained>,
    demo: &Demonstrator,
    demos: usize,
    pcfg: &PretrainConfig,
    device: &Device,
    on_step: &dyn Fn(usize, f32),
) -> Result<Pretrained> {
    let model_cfg = init.as_ref().map_or(model_cfg, |p| &p.model_cfg).clone();
    let arena = arena_config(&model_cfg);
    let data = collect_demos(&arena, demo, demos, 0, model_cfg.action_horizon, pcfg.seed);
    let (io, start) = match init {
        Some(p) => (p.io, p.params),
        None => {
            let sd = data[0].obs.state.len();
            (tiny_io(&model_cfg, norm_stats_from_demos(&data, sd, 2))?, Params::new(random_weights(&model_cfg, pcfg.seed, device)?))
        }
    };
    let (params, bc_curve) = pretrain(&model_cfg, start, &io, &data, 2, pcfg, device, on_step)?;
    Ok(Pretrained { model_cfg, params, io, bc_curve })
}

pub fn eval_success(model: &Pi0, io: &PolicyIo, episodes: usize, steps: usize, replan: usize, num_envs: usize, seed: u64) -> Result<f64> {
    let arena_cfg = arena_config(&model.cfg);
    let mut env = Arena::new(arena_cfg, num_envs);
    let ids: Vec<u64> = (0..episodes as u64).map(|i| EVAL_EPISODE_BASE + i).collect();
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    Ok(success_rate(&evaluate(model, io, &mut env, &ids, steps, replan, &mut rng)?))
}

/// Runs `cfg.iterations` RL iterations on the arena from `start`; calls `on_iter` after each.
pub fn finetune_builtin(start: &Pretrained, cfg: RlConfig, device: &Device, mut on_iter: impl FnMut(&Trainer, &Metrics)) -> Result<Trainer> {
    let arena_cfg = arena_config(&start.model_cfg);
    let mut env = Arena::new(arena_cfg, cfg.num_envs);
    let mut trainer = Trainer::new(cfg.clone(), &start.model_cfg, start.params.clone(), device)?;
    for _ in 0..cfg.iterations {
        let m = trainer.iterate(&start.io, &mut env)?;
        on_iter(&trainer, &m);
    }
    Ok(trainer)
}
