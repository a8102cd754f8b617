//! `robofft pretrain`: flow-matching behaviour cloning of the tiny π0 on the built-in task's scripted,
//! imperfect demonstrations (the SFT stand-in the built-in RL runs start from), written as a checkpoint.

use anyhow::{bail, Context, Result};
use candle_core::DType;
use robofft_env::arena::Demonstrator;
use robofft_model::weights::Layout;
use robofft_model::{Pi0, Pi0Config};
use robofft_rl::builtin::{eval_success, pretrain_builtin_with_progress};
use robofft_rl::pretrain::PretrainConfig;
use robofft_run::device::DeviceSpec;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct PretrainArgs {
    /// Where the model runs: cpu, cuda or cuda:N (a build with `--features cuda`).
    #[arg(long, default_value = "cpu")]
    device: DeviceSpec,
    /// The checkpoint directory to write (new, or one robofft wrote with --force).
    #[arg(long)]
    out: PathBuf,
    /// Continue behaviour cloning from this checkpoint (weights, tokenizer and norm stats kept) instead of
    /// random weights. With a --preset of the other variant (π0 ↔ π0.5) or another --expert-width /
    /// --expert-mlp-dim, its shared weights (vision tower, prefix Gemma, every tensor of unchanged shape) and
    /// tokenizer are carried over and the rest starts fresh.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Architecture: tiny or tiny-pi05 (default: --init's, else tiny).
    #[arg(long)]
    preset: Option<String>,
    /// Action-expert width instead of the architecture's (even; its MLP scales with it unless
    /// --expert-mlp-dim is given). Depth and heads stay the prefix Gemma's: the experts share one attention.
    #[arg(long)]
    expert_width: Option<usize>,
    /// Action-expert MLP size instead of the architecture's (or the --expert-width-scaled one).
    #[arg(long)]
    expert_mlp_dim: Option<usize>,
    /// Optimiser steps [default: 3000; --robomimic: 4000].
    #[arg(long)]
    steps: Option<usize>,
    /// Scripted demonstrations of the built-in task to clone.
    #[arg(long, default_value_t = 300)]
    demos: usize,
    /// [default: 32; --robomimic: 256, ReinFlow's]
    #[arg(long)]
    batch_size: Option<usize>,
    /// Peak learning rate of the cosine schedule [default: 3e-3; --robomimic: 3e-4].
    #[arg(long)]
    lr: Option<f64>,
    /// Seed of the initial weights, the demonstrations and the batches: the same seed, the same checkpoint.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Held-out episodes to report the BC policy's success on (0 = skip) [default: 200; --robomimic: 0].
    #[arg(long)]
    eval_episodes: Option<usize>,
    /// Instead of the built-in task: behaviour-clone ReinFlow's flow MLP for this Robomimic task (lift | can |
    /// square | transport) on --dataset, written as a flow MLP bundle.
    #[arg(long, requires = "dataset", conflicts_with_all = ["init", "preset", "expert_width", "expert_mlp_dim"])]
    robomimic: Option<String>,
    /// With --robomimic: DPPO's dataset directory (train.npz [+ normalization.npz]) or robomimic's low-dim HDF5.
    #[arg(long, requires = "robomimic")]
    dataset: Option<PathBuf>,
    /// With --robomimic: the residual MLP's width [default: ReinFlow's 1024 for a flow policy, DPPO's 512 (Square,
    /// Transport 1024) for a diffusion policy].
    #[arg(long)]
    width: Option<usize>,
    /// With --robomimic: the policy family — `flow` (ReinFlow's flow MLP, conditional flow matching) or
    /// `diffusion` (DPPO's diffusion MLP: cosine DDPM of 20 steps, the last 10 finetuned; denoising score matching).
    #[arg(long, value_enum, default_value = "flow", requires = "robomimic")]
    family: Family,
    /// With --robomimic: simulator workers of the held-out evaluation.
    #[arg(long, default_value_t = 2)]
    workers: usize,
    /// Demonstrator: fraction of hesitant episodes.
    #[arg(long, default_value_t = 0.5)]
    p_hesitant: f64,
    /// Demonstrator: speed of a hesitant episode.
    #[arg(long, default_value_t = 0.03)]
    hesitant_speed: f32,
    /// Demonstrator: a hesitant episode waits this many steps, then moves at full speed (0 = move slowly).
    #[arg(long, default_value_t = 0)]
    hesitant_wait: usize,
    /// Replace an --out checkpoint robofft wrote (its `.robofft` marker) that holds nothing else.
    #[arg(long)]
    force: bool,
}

/// `--family`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Family {
    Flow,
    Diffusion,
}

pub fn run(a: PretrainArgs) -> Result<()> {
    if a.robomimic.is_some() {
        return run_robomimic(a);
    }
    let (steps, batch_size, lr, eval_episodes) = (a.steps.unwrap_or(3000), a.batch_size.unwrap_or(32), a.lr.unwrap_or(3e-3), a.eval_episodes.unwrap_or(200));
    robofft_run::run_config::check_bc_values(steps, a.demos, batch_size, lr).map_err(|e| anyhow::anyhow!("--{}", e.replace('_', "-")))?;
    if !(0.0..=1.0).contains(&a.p_hesitant) {
        bail!("--p-hesitant = {} is out of range ([0, 1])", a.p_hesitant);
    }
    if !(a.hesitant_speed >= 0.0 && a.hesitant_speed.is_finite()) {
        bail!("--hesitant-speed = {} is out of range (≥ 0)", a.hesitant_speed);
    }
    // Checked before minutes of training, and again when writing (the directory may change meanwhile).
    if let Some(init) = &a.init {
        robofft_model::owned::refuse_overlap(&a.out, "--out", &[("--init", init)])?;
    }
    crate::export::check_out_dir(&a.out, a.force)?;
    let dev = a.device.open()?;
    robofft_run::finetune::install_stop_handler();
    // With --init, the checkpoint's tokenizer (its bytes) and norm stats travel with the policy.
    let init = match &a.init {
        Some(dir) => {
            Some(robofft_policy::resolve::load_dir(dir, &robofft_policy::LoadOptions::new(&dev)).with_context(|| format!("--init {}", dir.display()))?)
        }
        None => None,
    };
    let pcfg = PretrainConfig { steps, batch_size, lr, seed: a.seed, ..Default::default() };
    let t0 = std::time::Instant::now();
    let demo = Demonstrator { p_hesitant: a.p_hesitant, hesitant_speed: a.hesitant_speed, hesitant_wait: a.hesitant_wait, ..Default::default() };
    let bar = robofft_run::progress::steps_bar(steps as u64, "BC");
    let mut model_cfg = match (&a.preset, &init) {
        (Some(p), _) => Pi0Config::preset(p).with_context(|| format!("--preset `{p}` is not one of {:?}", Pi0Config::PRESETS))?,
        (None, Some(init)) => init.pi0_cfg()?.clone(),
        (None, None) => Pi0Config::tiny(),
    };
    let expert = &mut model_cfg.action_expert;
    if let Some(w) = a.expert_width {
        if w == 0 || w % 2 != 0 {
            bail!("--expert-width = {w} is out of range (an even number ≥ 2: the sin/cos time embedding halves it)");
        }
        // Keep the architecture's MLP-to-width ratio unless the MLP is given.
        expert.mlp_dim = (expert.mlp_dim * w).div_ceil(expert.width);
        expert.width = w;
    }
    if let Some(m) = a.expert_mlp_dim {
        if m == 0 {
            bail!("--expert-mlp-dim = 0 is out of range (≥ 1)");
        }
        expert.mlp_dim = m;
    }
    model_cfg.validate().map_err(|e| anyhow::anyhow!("the architecture asked for is invalid: {e}"))?;
    if let Some(init) = &init {
        let (from, to) = (init.pi0_cfg()?, &model_cfg);
        if from != to {
            println!(
                "carrying {} (action expert {}×{}) into {} (action expert {}×{}): tensors of the same name and shape kept, \
                 the rest random; norm stats from the demonstrations",
                from.variant_name(),
                from.action_expert.width,
                from.action_expert.mlp_dim,
                to.variant_name(),
                to.action_expert.width,
                to.action_expert.mlp_dim
            );
        }
    }
    let (pre, curve) = pretrain_builtin_with_progress(&model_cfg, init, &demo, a.demos, &pcfg, &dev, &|s, loss| {
        bar.set_position(s as u64);
        bar.set_message(format!("loss {loss:.3}"));
    })?;
    bar.finish_and_clear();
    println!(
        "behaviour cloning: {} steps, loss {:.3} → {:.3}, {:.0} s",
        steps,
        curve[0],
        curve.last().copied().unwrap_or(f32::NAN),
        t0.elapsed().as_secs_f64()
    );
    let cfg = pre.pi0_cfg()?;
    if eval_episodes > 0 {
        let m = Pi0::new(cfg, &pre.params, &dev)?;
        println!("held-out success (ODE, {eval_episodes} episodes): {:.1}%", 100.0 * eval_success(&m, &pre.io, eval_episodes, 10, 5, 50, a.seed)?);
    }
    pre.write(&a.out, &pre.params, Layout::Lerobot, DType::F32, "robofft/arena", 5, a.force)?;
    println!("wrote {}", a.out.display());
    Ok(())
}

/// `pretrain --robomimic TASK --dataset PATH`: ReinFlow's flow MLP behaviour-cloned by conditional flow matching
/// (its pretraining loss: t uniform, x_t between noise and the chunk) on every full chunk of every demonstration
/// (DPPO's StitchedSequenceDataset: start indices whose next `act_steps` actions lie in the trajectory), the
/// observations and actions min-max normalised with the dataset's own statistics (DPPO's normalization.npz when
/// it has one), written as a flow MLP bundle; deterministic for a seed.
fn run_robomimic(a: PretrainArgs) -> Result<()> {
    use robofft_libero_bridge::robomimic_env::{evaluate_robomimic, read_dataset, RobomimicConfig, RobomimicEnv, Task, EVAL_SEED};
    use robofft_model::flow_mlp::{BundleConfig, FlowMlpConfig};
    use robofft_model::norm_stats::{NormMode, NormStats, Stats};
    let task = Task::parse(a.robomimic.as_deref().expect("checked by the caller")).map_err(|e| anyhow::anyhow!("--robomimic: {e}"))?;
    let dataset = a.dataset.clone().context("--robomimic needs --dataset")?;
    let (steps, batch_size, lr, eval_episodes) = (a.steps.unwrap_or(4000), a.batch_size.unwrap_or(256), a.lr.unwrap_or(3e-4), a.eval_episodes.unwrap_or(0));
    robofft_run::run_config::check_bc_values(steps, 1, batch_size, lr).map_err(|e| anyhow::anyhow!("--{}", e.replace('_', "-")))?;
    robofft_model::owned::refuse_overlap(&a.out, "--out", &[("--dataset", &dataset)])?;
    crate::export::check_out_dir(&a.out, a.force)?;
    let dev = a.device.open()?;
    robofft_run::finetune::install_stop_handler();
    let data = read_dataset(&dataset, task, None, None)?;
    let h = task.act_steps();
    let mut demos = Vec::new();
    for (start, n) in data.trajectories() {
        for t in 0..(n + 1).saturating_sub(h) {
            let obs = robofft_env::EnvObservation { images: vec![], image_masks: vec![], prompt: String::new(), state: data.states[start + t].clone() };
            demos.push(robofft_rl::pretrain::DemoSample { obs, actions: data.actions[start + t..start + t + h].to_vec() });
        }
    }
    if demos.is_empty() {
        bail!("{}: no trajectory is as long as a chunk ({h} actions)", dataset.display());
    }
    let (srows, arows): (Vec<&[f32]>, Vec<&[f32]>) = (data.states.iter().map(|r| r.as_slice()).collect(), data.actions.iter().map(|r| r.as_slice()).collect());
    let (mut state, mut actions) = (Stats::min_max_of(&srows, task.obs_dim()), Stats::min_max_of(&arows, task.action_dim()));
    if let Some([omin, omax, amin, amax]) = &data.normalization {
        (state.min, state.max, actions.min, actions.max) = (Some(omin.clone()), Some(omax.clone()), Some(amin.clone()), Some(amax.clone()));
    }
    let norm = NormStats { state, actions };
    norm.check(&dataset)?;
    let (arch, diffusion) = match a.family {
        Family::Flow => (FlowMlpConfig { width: a.width.unwrap_or(1024), ..FlowMlpConfig::reinflow(task.obs_dim(), h, task.action_dim()) }, None),
        Family::Diffusion => {
            let d = robofft_rl::policies::diffusion_mlp::DiffusionMlpConfig::dppo(task.name(), task.obs_dim(), h, task.action_dim());
            (FlowMlpConfig { width: a.width.unwrap_or(d.network.width), ..d.network }, Some(d.diffusion))
        }
    };
    let mut config = BundleConfig {
        kind: String::new(),
        architecture: arch.clone(),
        n_action_steps: h,
        normalization: NormMode::MinMax,
        env: Some(serde_json::json!({"kind": "robomimic", "task": task.name()})),
        diffusion,
    };
    config.kind = config.bundle_type().into();
    let family = config.family_name();
    let start = robofft_policy::loaded_policy::LoadedPolicy::flow_mlp(config.clone(), arch.random_params(a.seed, &dev)?, norm, "random weights");
    println!(
        "[pretrain] Robomimic {}: {} demonstrations ({} layout, {} transitions, {} chunks of {h}), {family} width {}, {steps} steps of {batch_size}",
        task.name(),
        data.traj_lengths.len(),
        data.layout,
        data.states.len(),
        demos.len(),
        arch.width
    );
    let pcfg = PretrainConfig { steps, batch_size, lr, seed: a.seed, ..Default::default() };
    let t0 = std::time::Instant::now();
    let bar = robofft_run::progress::steps_bar(steps as u64, "BC");
    let (params, curve) = robofft_rl::pretrain::pretrain(&config, start.params.clone(), &start.io, &demos, task.action_dim(), &pcfg, &dev, &|s, loss| {
        bar.set_position(s as u64);
        bar.set_message(format!("loss {loss:.3}"));
    })?;
    bar.finish_and_clear();
    let tail = &curve[curve.len().saturating_sub(50)..];
    println!(
        "behaviour cloning: {steps} steps, loss {:.3} → {:.3} (mean of the last {}), {:.0} s",
        curve[0],
        tail.iter().sum::<f32>() / tail.len() as f32,
        tail.len(),
        t0.elapsed().as_secs_f64()
    );
    let pre = start.with_params(params, format!("behaviour cloning on {}", dataset.display()));
    // Written before the evaluation: minutes of behaviour cloning are never lost to a simulator that fails.
    pre.write(&a.out, &pre.params, Layout::OpenpiConverted, DType::F32, "robofft", h, a.force)?;
    println!("wrote {}", a.out.display());
    if eval_episodes > 0 {
        use robofft_policy::actor::OdeActor;
        let model = robofft_rl::policies::architecture(&pre.arch).build(&pre.params, &dev)?;
        let mut env = RobomimicEnv::new(RobomimicConfig { task, num_envs: a.workers.max(1), num_workers: a.workers.max(1), ..Default::default() })?;
        let p = robofft_env::evaluation::EvalProtocol {
            tasks: vec![],
            episodes: eval_episodes,
            denoise_steps: 10,
            replan_steps: h,
            seed: EVAL_SEED,
            max_steps: None,
            videos_per_task: 0,
        };
        let mut actor = OdeActor::new(&*model, &pre.io, 10, h);
        let report = evaluate_robomimic(&mut env, &mut actor, &p, &mut |_| {})?;
        let sampler = if config.diffusion.is_some() { "DDPM evaluation" } else { "ODE, 10 steps" };
        println!("held-out success ({sampler}, {eval_episodes} episodes): {:.1}%", report.pc_success());
    }
    Ok(())
}
