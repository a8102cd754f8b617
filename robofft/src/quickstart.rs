//! `robofft quickstart`: the embedded default job. The tiny π0 is behaviour-cloned on the built-in arena's
//! imperfect demonstrations, then finetuned with RoboFFT; a before/after success table (ODE sampling,
//! held-out episodes) is printed and the finetuned checkpoint is written in the lerobot layout.

use anyhow::Result;
use candle_core::{DType, Device};
use robofft_model::checkpoint::{write_checkpoint_dir, CheckpointFiles};
use robofft_model::tokenizer::tiny_tokenizer_json;
use robofft_model::weights::Layout;
use robofft_model::{Pi0, Pi0Config};
use robofft_rl::arena::Demonstrator;
use robofft_rl::builtin::{eval_success, finetune_builtin, pretrain_builtin};
use robofft_rl::pretrain::PretrainConfig;
use robofft_rl::RlConfig;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct QuickstartArgs {
    /// RL iterations after behaviour cloning (default: the `arena_robofft` preset's).
    #[arg(long)]
    iterations: Option<usize>,
    /// Behaviour-cloning steps.
    #[arg(long, default_value_t = 3000)]
    bc_steps: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Held-out evaluation episodes.
    #[arg(long, default_value_t = 300)]
    eval_episodes: usize,
    /// Where the finetuned checkpoint goes.
    #[arg(long, default_value = "checkpoints/quickstart")]
    out: PathBuf,
}

pub fn run(args: QuickstartArgs) -> Result<()> {
    let dev = Device::Cpu;
    let cfg = Pi0Config::tiny();
    println!("[1/3] behaviour cloning the tiny π0 on {} imperfect demonstrations ({} steps)", 300, args.bc_steps);
    let t0 = std::time::Instant::now();
    let pre = pretrain_builtin(&cfg, &Demonstrator::default(), 300, &PretrainConfig { steps: args.bc_steps, seed: args.seed, ..Default::default() }, &dev)?;
    println!("      loss {:.3} → {:.3} in {:.0}s", pre.bc_curve[0], pre.bc_curve.last().copied().unwrap_or(f32::NAN), t0.elapsed().as_secs_f64());
    let mut rl = RlConfig::arena_robofft();
    rl.iterations = args.iterations.unwrap_or(rl.iterations);
    rl.seed = args.seed;
    let bc_model = Pi0::new(&cfg, &pre.params, &dev)?;
    let before = eval_success(&bc_model, &pre.io, args.eval_episodes, rl.denoise_steps, rl.replan_steps, 50, args.seed)?;
    println!("[2/3] RoboFFT finetuning: {} iterations × {} episodes", rl.iterations, rl.num_envs * rl.episodes_per_env);
    let trainer = finetune_builtin(&pre, rl.clone(), &dev, |tr, m| {
        println!(
            "      it {:>3}  success {:.2}  ratio {:.3} [{:.2}, {:.2}]  clip {:.2}  KL(ref) {:.3}  value loss {:.4}  {:.1}s + {:.1}s",
            tr.iteration,
            m["env/success_once"],
            m.get("train/actor/ratio").copied().unwrap_or(f64::NAN),
            m.get("train/actor/ratio_min").copied().unwrap_or(f64::NAN),
            m.get("train/actor/ratio_max").copied().unwrap_or(f64::NAN),
            m.get("train/actor/clip_fraction").copied().unwrap_or(f64::NAN),
            m.get("train/actor/kl_ref").copied().unwrap_or(f64::NAN),
            m.get("train/critic/value_loss").copied().unwrap_or(f64::NAN),
            m["time/rollout_s"],
            m["time/update_s"],
        );
    })?;
    let after = eval_success(&trainer.model, &pre.io, args.eval_episodes, rl.denoise_steps, rl.replan_steps, 50, args.seed)?;
    println!("[3/3] held-out success (ODE sampling, {} episodes)", args.eval_episodes);
    println!("      | policy            | success |");
    println!("      |-------------------|---------|");
    println!("      | BC (start)        | {:>6.1}% |", before * 100.0);
    println!("      | BC + RoboFFT      | {:>6.1}% |", after * 100.0);
    let tensors = trainer.params.snapshot()?.into_tensors();
    let tok = serde_json::to_vec_pretty(&tiny_tokenizer_json(cfg.vocab_size)?)?;
    write_checkpoint_dir(
        &args.out,
        &CheckpointFiles {
            config: &cfg,
            tensors: &tensors,
            layout: Layout::Lerobot,
            dtype: DType::F32,
            tokenizer_json: Some(&tok),
            norm_stats: Some(&pre.io.norm),
            asset_id: "robofft/arena",
            n_action_steps: rl.replan_steps,
        },
    )?;
    println!("      finetuned checkpoint: {}", args.out.display());
    Ok(())
}
