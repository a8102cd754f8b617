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
    #[arg(long, default_value_t = 3000)]
    steps: usize,
    #[arg(long, default_value_t = 300)]
    demos: usize,
    #[arg(long, default_value_t = 32)]
    batch_size: usize,
    #[arg(long, default_value_t = 3e-3)]
    lr: f64,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Held-out episodes to report the BC policy's success on (0 = skip).
    #[arg(long, default_value_t = 200)]
    eval_episodes: usize,
    /// Demonstrator: fraction of hesitant episodes.
    #[arg(long, default_value_t = 0.5)]
    p_hesitant: f64,
    /// Demonstrator: speed of a hesitant episode.
    #[arg(long, default_value_t = 0.03)]
    hesitant_speed: f32,
    /// Demonstrator: a hesitant episode waits this many steps, then moves at full speed (0 = move slowly).
    #[arg(long, default_value_t = 0)]
    hesitant_wait: usize,
    #[arg(long)]
    force: bool,
}

pub fn run(a: PretrainArgs) -> Result<()> {
    robofft_run::run_config::check_bc_values(a.steps, a.demos, a.batch_size, a.lr).map_err(|e| anyhow::anyhow!("--{}", e.replace('_', "-")))?;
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
    let pcfg = PretrainConfig { steps: a.steps, batch_size: a.batch_size, lr: a.lr, seed: a.seed, ..Default::default() };
    let t0 = std::time::Instant::now();
    let demo = Demonstrator { p_hesitant: a.p_hesitant, hesitant_speed: a.hesitant_speed, hesitant_wait: a.hesitant_wait, ..Default::default() };
    let bar = robofft_run::progress::steps_bar(a.steps as u64, "BC");
    let mut model_cfg = match (&a.preset, &init) {
        (Some(p), _) => Pi0Config::preset(p).with_context(|| format!("--preset `{p}` is not one of {:?}", Pi0Config::PRESETS))?,
        (None, Some(init)) => init.cfg().clone(),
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
        let (from, to) = (init.cfg(), &model_cfg);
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
        a.steps,
        curve[0],
        curve.last().copied().unwrap_or(f32::NAN),
        t0.elapsed().as_secs_f64()
    );
    let cfg = pre.cfg();
    if a.eval_episodes > 0 {
        let m = Pi0::new(cfg, &pre.params, &dev)?;
        println!("held-out success (ODE, {} episodes): {:.1}%", a.eval_episodes, 100.0 * eval_success(&m, &pre.io, a.eval_episodes, 10, 5, 50, a.seed)?);
    }
    pre.write(&a.out, &pre.params, Layout::Lerobot, DType::F32, "robofft/arena", 5, a.force)?;
    println!("wrote {}", a.out.display());
    Ok(())
}
