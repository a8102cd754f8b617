//! The built-in task end to end: demonstrations → BC pretraining → evaluation → RL → evaluation.
//! Used by the learning test and by the CLI's quickstart: π0 on the rendered arena, and the second policy
//! family (the state-input MLP flow policy) on the arena's state-only variant, both through the same trainer.

use crate::config::RlConfig;
use crate::flow_policy::{FlowPolicy, PolicyArchitecture};
use crate::policies::mlp::MlpFlowConfig;
use crate::pretrain::{collect_demos, norm_stats_from_demos, pretrain, PretrainConfig};
use crate::trainer::{Metrics, Trainer};
use anyhow::Result;
use candle_core::Device;
use robofft_env::arena::{ArenaConfig, Demonstrator, STATE_DIM};
use robofft_env::arena_run::{arena_for_model, ArenaRun};
use robofft_env::evaluation::EvalRequest;
use robofft_env::RunEnv;
use robofft_model::{Params, Pi0Config};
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
        Some(p) if p.pi0_cfg().is_ok_and(|c| *c == model_cfg) => p,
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
    let model_cfg = start.pi0_cfg()?;
    let mut env = ArenaRun::new(arena_config(model_cfg), cfg.rollout.num_envs);
    finetune_policy(model_cfg, &start.params, &start.io, cfg, &mut env, device, &mut |tr, m, _| {
        on_iter(tr, m);
        Ok(())
    })
}

/// Runs `cfg.iterations` RL iterations of the policy `arch` with weights `params` and I/O `io` on `env`'s
/// training batch; `on_iter` sees the trainer, the iteration's metrics and the env (for its evaluations).
#[allow(clippy::too_many_arguments)]
pub fn finetune_policy(
    arch: &dyn PolicyArchitecture,
    params: &Params,
    io: &PolicyIo,
    cfg: RlConfig,
    env: &mut dyn RunEnv,
    device: &Device,
    on_iter: &mut dyn FnMut(&Trainer, &Metrics, &mut dyn RunEnv) -> Result<()>,
) -> Result<Trainer> {
    let mut trainer = Trainer::new(cfg.clone().checked()?, arch, params.clone(), device)?;
    for _ in 0..cfg.iterations {
        let m = trainer.iterate(io, env.vec_env())?;
        on_iter(&trainer, &m, env)?;
    }
    Ok(trainer)
}

/// The MLP flow policy sized for the arena's state-only variant: it reads the [`STATE_DIM`]-wide state and
/// makes chunks of 5 two-dimensional displacements (π0 tiny's horizon, so the arena presets' 5 replan steps
/// execute a whole chunk); it reads no camera.
pub fn mlp_for_state_arena() -> MlpFlowConfig {
    MlpFlowConfig { state_dim: STATE_DIM, action_horizon: 5, action_dim: 2, width: 128, depth: 2, time_features: 16, cameras: (0, 0) }
}

/// A state-input policy: its architecture, weights and I/O (the state z-scored with the demonstrations' stats).
pub struct StatePolicy {
    pub cfg: MlpFlowConfig,
    pub params: Params,
    pub io: PolicyIo,
}

/// Behaviour cloning of the MLP flow policy `cfg` from random weights (seed `pcfg.seed`) on `demos`
/// demonstrations of the arena's state-only variant; norm stats from the demonstrations.
pub fn pretrain_state_policy(
    cfg: &MlpFlowConfig,
    demo: &Demonstrator,
    demos: usize,
    pcfg: &PretrainConfig,
    device: &Device,
    on_step: &dyn Fn(usize, f32),
) -> Result<(StatePolicy, Vec<f32>)> {
    let arena = arena_for_model(cfg.cameras.1, cfg.cameras.0);
    let data = collect_demos(&arena, demo, demos, 0, cfg.action_horizon, pcfg.seed);
    let io = PolicyIo::state_only(cfg.state_dim, cfg.action_dim, norm_stats_from_demos(&data, data[0].obs.state.len(), 2));
    let (params, curve) = pretrain(cfg, cfg.random_params(pcfg.seed, device)?, &io, &data, 2, pcfg, device, on_step)?;
    Ok((StatePolicy { cfg: cfg.clone(), params, io }, curve))
}

/// The second policy family's whole pipeline on the state-only arena: BC from random weights, then RL.
#[derive(Debug, Clone)]
pub struct StateArenaJob {
    pub mlp: MlpFlowConfig,
    pub demonstrator: Demonstrator,
    pub demos: usize,
    pub pretrain: PretrainConfig,
    /// Its `seed` is replaced by the run's.
    pub rl: RlConfig,
    /// Held-out evaluations: after BC, every `eval_every` iterations and after the last.
    pub eval_every: usize,
    pub eval_episodes: usize,
}

impl Default for StateArenaJob {
    /// `robofft quickstart --policy mlp`'s job: BC on the default (half hesitant) demonstrator, then RoboFFT
    /// with the arena preset but no KL to θ_ref, α = 1 and N_mc = 16, 60 iterations. Those three settings
    /// are the MLP's own: with the preset's (KL β = 0.05, α = 2, N_mc = 4) its clip fraction stays near 0.3 and
    /// held-out success stalls near 75 % (measured at 60 iterations, seed 0), while π0 converges with them.
    fn default() -> Self {
        let mut rl = RlConfig { iterations: 60, ..RlConfig::arena_robofft() };
        (rl.surrogate.kl_beta, rl.surrogate.alpha_ratio, rl.surrogate.n_mc) = (0.0, 1.0, 16);
        Self {
            mlp: mlp_for_state_arena(),
            demonstrator: Demonstrator::default(),
            demos: 1000,
            pretrain: PretrainConfig { steps: 3000, ..PretrainConfig::default() },
            rl,
            eval_every: 10,
            eval_episodes: 300,
        }
    }
}

/// One held-out evaluation of a run of [`StateArenaJob`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CurvePoint {
    pub iteration: usize,
    /// Environment steps of the RL rollouts so far (behaviour cloning's demonstrations not counted).
    pub env_steps: u64,
    pub success: f64,
}

/// What a run of [`StateArenaJob`] gives: the BC loss curve and the held-out success curve.
pub struct StateArenaRun {
    pub seed: u64,
    pub bc_loss: Vec<f32>,
    pub curve: Vec<CurvePoint>,
}

/// Runs `job` with `seed` (BC's and RL's) on `env`, which must be the arena's state-only variant; each
/// evaluation follows the env's protocol and is passed to `on_point` as it is made.
pub fn run_state_arena(job: &StateArenaJob, seed: u64, env: &mut dyn RunEnv, device: &Device, on_point: &mut dyn FnMut(&CurvePoint)) -> Result<StateArenaRun> {
    let pcfg = PretrainConfig { seed, ..job.pretrain.clone() };
    let (policy, bc_loss) = pretrain_state_policy(&job.mlp, &job.demonstrator, job.demos, &pcfg, device, &|_, _| {})?;
    let rl = RlConfig { seed, ..job.rl.clone() };
    let request = EvalRequest {
        episodes: job.eval_episodes,
        tasks: vec![],
        videos_per_task: 0,
        max_steps: None,
        rollout_denoise_steps: rl.rollout.denoise_steps,
        replan_steps: rl.rollout.replan_steps,
        run_seed: seed,
    };
    let protocol = env.eval_protocol(&request);
    let evaluate = |model: &dyn FlowPolicy, env: &mut dyn RunEnv| -> Result<f64> {
        let mut actor = crate::eval_actor::trainer_actor(model, &policy.io, protocol.denoise_steps, protocol.replan_steps);
        Ok(env.evaluate(&mut actor, &protocol, &mut |_| {})?.success())
    };
    let mut curve = vec![CurvePoint { iteration: 0, env_steps: 0, success: evaluate(&*job.mlp.build(&policy.params, device)?, env)? }];
    on_point(&curve[0]);
    let mut env_steps = 0u64;
    let iterations = rl.iterations;
    finetune_policy(&job.mlp, &policy.params, &policy.io, rl, env, device, &mut |tr, m, env| {
        env_steps += m[crate::metrics::ENV_STEPS_ITER] as u64;
        if tr.iteration % job.eval_every.max(1) == 0 || tr.iteration == iterations {
            curve.push(CurvePoint { iteration: tr.iteration, env_steps, success: evaluate(&*tr.model, env)? });
            on_point(curve.last().expect("pushed above"));
        }
        Ok(())
    })?;
    Ok(StateArenaRun { seed, bc_loss, curve })
}
