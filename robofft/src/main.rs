//! `robofft`: finetune π0-style VLA policies with forward-process RL, evaluate them on LIBERO.

mod convert;
mod export;
mod pretrain_cmd;
mod quickstart;
mod sample;
mod tokenize;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use robofft_model::config::Pi0Config;
use robofft_model::weights::{self, Layout};
use robofft_run::choices::LayoutArg;
use robofft_run::{eval, finetune, study};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "robofft", version, about = "Forward-process RL finetuning of π0 policies")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write a random-weight checkpoint (config, model.safetensors, tokenizer.json, neutral norm stats).
    Init {
        /// Architecture preset: pi0 or pi05 (3.3B π0 / π0.5), mid (1/8 of π0's widths), tiny or tiny-pi05 (tests).
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// A robofft architecture JSON file instead of a preset.
        #[arg(long, conflicts_with = "preset")]
        arch: Option<PathBuf>,
        /// The checkpoint directory to write.
        #[arg(long)]
        out: PathBuf,
        /// Seed of the random weights.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Weight layout: lerobot (default, `model.` prefix) or openpi (openpi-converted, no prefix).
        #[arg(long, default_value = "lerobot")]
        layout: LayoutArg,
        /// Replace a checkpoint directory robofft wrote at --out (never a directory of other files).
        #[arg(long)]
        force: bool,
    },
    /// Describe a checkpoint (directory or hub id in the HF cache): architecture, parameter counts, layout, dtype.
    Info {
        /// Checkpoint directory, run checkpoint or Hugging Face hub id (org/name, resolved in the HF cache).
        checkpoint: String,
        /// With a hub id: the branch, tag or commit.
        #[arg(long, default_value = "main")]
        revision: String,
    },
    /// Batch inference on pre-processed tensors from a safetensors file.
    Sample(sample::SampleArgs),
    /// Show what the policy's tokenizer makes of a text: ids, pieces, and the exact π0 prompt.
    Tokenize(tokenize::TokenizeArgs),
    /// Benchmarks, printed as ratios measured side by side in one run.
    Bench(robofft_bench::bench::BenchArgs),
    /// Arms (algorithms, ablation settings) × seeds from one base config, each a finetune run, then one table
    /// and one plot of held-out success against env steps and training seconds (`configs/study_*.toml`).
    Study(study::StudyArgs),
    /// The embedded default: finetune the compiled-in BC policy of the built-in task (`builtin:arena_bc`)
    /// with RoboFFT, print the before/after success table and write the finetuned checkpoint (`--policy mlp`:
    /// the state-input MLP flow policy, BC then RoboFFT on the arena's state-only variant, with a figure).
    Quickstart(quickstart::QuickstartArgs),
    /// Finetune a policy with RL from a TOML config (`configs/*.toml`), or resume a run.
    Finetune(finetune::FinetuneArgs),
    /// Evaluate a checkpoint on a LIBERO suite with openpi's protocol; writes eval_info.json (+ videos).
    Eval(eval::EvalArgs),
    /// Export a run's checkpoint as a lerobot/openpi-layout checkpoint directory.
    Export(export::ExportArgs),
    /// Rewrite any checkpoint (π0 or π0.5; openpi, RLinf, lerobot, robofft) in lerobot's or openpi's form.
    Convert(convert::ConvertArgs),
    /// Behaviour-clone the tiny π0 on the built-in task's demonstrations and write the checkpoint.
    Pretrain(pretrain_cmd::PretrainArgs),
    /// Write a run's TensorBoard event files (`<run>/tensorboard/`) from its metrics.jsonl: for runs made before
    /// robofft wrote them, or to make them again. A running finetune writes its own.
    Tensorboard {
        /// The run directory.
        #[arg(long)]
        run: PathBuf,
    },
    /// Internal: a simulator worker process serving one Python simulator module (started by robofft itself;
    /// speaks the bridge protocol on stdio). `libero-worker` is its former name, kept for running workers.
    #[command(hide = true, alias = "libero-worker")]
    SimWorker,
}

fn main() {
    // `tracing` events go to stderr and, during a run, to its train.log (UTC time stamps), filtered by RUST_LOG
    // as env_logger's users expect (`RUST_LOG=debug`, `RUST_LOG=robofft_rl=trace,warn`; default: warnings).
    use tracing_subscriber::layer::SubscriberExt;
    use tracing_subscriber::util::SubscriberInitExt;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    tracing_subscriber::registry()
        .with(filter)
        .with(tracing_subscriber::fmt::layer().with_writer(std::io::stderr).with_target(false))
        .with(tracing_subscriber::fmt::layer().with_writer(|| robofft_run::log::TracingSink).with_ansi(false).with_target(true))
        .init();
    if let Err(e) = run() {
        // A run stopped on request is no success, and no failure either: the shell's code for the signal.
        if let Some(i) = robofft_rl::interrupt::cause(&e) {
            eprintln!("robofft: {e:#}");
            std::process::exit(i.exit_code());
        }
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// glibc returns every freed block above its mmap threshold (and the heap top above its trim threshold) to
/// the kernel, so each large tensor of a forward/backward is a fresh mapping the kernel must zero: in a
/// profile of the mid-size RL update, page clearing and faults took ~18 % of the time. Serving blocks up to
/// glibc's largest mmap threshold (32 MiB) from the heap and keeping 1 GiB of freed heap cuts the page faults
/// ~9×. Not for the LIBERO workers, whose Python allocations should stay glibc's default.
fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TOP_PAD, 64 << 20);
    }
}

/// The command line, parsed. Every usage error — an unknown flag, a missing one, a value outside a closed
/// choice (`--layout jax`) or a malformed one (`--device tpu`) — exits 2 with clap's message (the flag, the
/// value, the possible values), as command-line tools do; errors of the work itself exit 1.
fn parse_cli() -> Cli {
    Cli::parse()
}

fn run() -> Result<()> {
    let cli = parse_cli();
    if !matches!(cli.command, Command::SimWorker) {
        tune_allocator();
    }
    // Before any work: a memory cap that does not parse would otherwise be ignored and the job run uncapped.
    robofft_model::config::check_memory_cap_env()?;
    match cli.command {
        Command::Init { preset, arch, out, seed, layout, force } => {
            let cfg = match arch {
                Some(path) => Pi0Config::from_arch_file(&path)?,
                None => Pi0Config::preset(&preset).with_context(|| format!("unknown preset `{preset}`; choose one of {:?}", Pi0Config::PRESETS))?,
            };
            let layout: Layout = layout.into();
            robofft_policy::conventions::init_checkpoint(&out, &cfg, seed, layout, force)?;
            println!("wrote a random-weight checkpoint ({} layout) to {}", layout.name(), out.display());
            Ok(())
        }
        Command::Info { checkpoint, revision } => {
            let dir = robofft_policy::resolve::resolve_checkpoint_dir(&checkpoint, &revision)?;
            if robofft_model::flow_mlp::non_pi0_family(&dir)?.is_some() {
                return info_flow_mlp(&dir);
            }
            let bundle = robofft_policy::Bundle::open(&dir)?;
            info(&dir, &bundle)
        }
        Command::Sample(args) => sample::run(args),
        Command::Tokenize(args) => tokenize::run(args),
        Command::Bench(args) => robofft_bench::bench::run(args),
        Command::Study(args) => study::run(args),
        Command::Quickstart(args) => quickstart::run(args),
        Command::Finetune(args) => finetune::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Export(args) => export::run(args),
        Command::Convert(args) => convert::run(args),
        Command::Pretrain(args) => pretrain_cmd::run(args),
        Command::Tensorboard { run } => {
            let [a, b] = robofft_run::tensorboard::write_for_run(&run)?;
            println!("wrote {} (step = iteration) and {} (step = env steps); view with `tensorboard --logdir {}`", a.display(), b.display(), run.display());
            Ok(())
        }
        Command::SimWorker => robofft_libero_bridge::worker::run(),
    }
}

/// `info` of a flow or diffusion MLP bundle: its architecture, size, settings and statistics; the weights are read
/// and checked.
fn info_flow_mlp(dir: &std::path::Path) -> Result<()> {
    let b = robofft_model::flow_mlp::FlowMlpBundle::open(dir)?;
    let params = b.load(&candle_core::Device::Cpu)?;
    let a = &b.config.architecture;
    let n: usize = params.tensors().values().map(|t| t.elem_count()).sum();
    println!("checkpoint      {}", dir.display());
    let origin = if b.config.diffusion.is_some() { "DPPO's DiffusionMLP, ε-prediction" } else { "ReinFlow's FlowMLP" };
    println!(
        "model           {} ({origin}): residual {:?} MLP, width {}, {} block(s), time embedding {}{}",
        b.config.family_name(),
        a.activation,
        a.width,
        a.blocks,
        a.time_dim,
        if a.cond_mlp.is_empty() { String::new() } else { format!(", state encoder {:?} → {:?}", a.obs_dim, a.cond_mlp) }
    );
    if let Some(d) = &b.config.diffusion {
        let frozen = params.tensors().keys().any(|n| n.starts_with(robofft_model::flow_mlp::BASE_PREFIX));
        println!(
            "denoising       cosine DDPM, {} steps, the last {} finetuned{}; RoboFFT-D σ_min {}; evaluation {}",
            d.denoising_steps,
            d.ft_denoising_steps,
            if frozen { " (frozen pretrained copy for the earlier steps: base.*)" } else { "" },
            d.log_snr_sigma_min,
            d.eval_ddim_steps.map_or("deterministic-mode DDPM".to_string(), |n| format!("DDIM, {n} steps (η = 0)"))
        );
    }
    println!("weights         {} ({} tensors, {n} parameters, f32, all finite)", b.weights_path.display(), params.tensors().len());
    println!("observation     state, {} dims (no camera, no prompt)", a.obs_dim);
    println!("actions         chunks of {} × {} dims, {} executed per call", a.action_horizon, a.action_dim, b.config.n_action_steps);
    println!("normalisation   {} ({})", b.config.normalization.name(), dir.join(robofft_model::flow_mlp::NORM_STATS).display());
    if let Some(env) = &b.config.env {
        println!("made for        {env}");
    }
    Ok(())
}

fn info(dir: &std::path::Path, bundle: &robofft_policy::Bundle) -> Result<()> {
    let ck = &bundle.checkpoint;
    let cfg = &ck.config;
    // The header is enough: a 3.3B checkpoint is described without reading 13 GB.
    let loaded = ck.inspect_weights()?;
    println!("checkpoint      {}", dir.display());
    println!("model           {}", cfg.variant_name());
    println!("weights         {} ({} layout)", ck.weights_path.display(), loaded.layout.name());
    let dtypes: Vec<String> = loaded.stored_dtypes.iter().map(|(d, n)| format!("{d} ×{n}")).collect();
    println!("stored dtype    {}", dtypes.join(", "));
    // A run checkpoint: what it trained, over which base. The base is checked here as `eval` and `export` check
    // it (its size, then its BLAKE3 hash): a base changed in place makes the checkpoint unusable, and info must
    // not describe it as if it were whole.
    let base_check = ck.trained.as_ref().map(|(_, base)| base.verify(dir));
    if let Some((trained, base)) = &ck.trained {
        println!(
            "run checkpoint  the trained tensors in {} over the base weights above ({:.2} GB, blake3 {}…, {}); `robofft export` writes them as one file",
            trained.display(),
            base.bytes as f64 / 1e9,
            &base.blake3[..16.min(base.blake3.len())],
            if base_check.as_ref().is_some_and(|r| r.is_ok()) {
                "verified: the file has that size and hash"
            } else {
                "NOT the file it was trained on: see below"
            }
        );
    }
    let v = &cfg.vision;
    println!(
        "vision          SigLIP {}px patch {} → {} tokens/image, width {}, depth {}, {} heads, mlp {}",
        v.image_size,
        v.patch_size,
        v.num_patches(),
        v.width,
        v.depth,
        v.num_heads,
        v.mlp_dim
    );
    for (name, g) in [("prefix expert", &cfg.paligemma), ("action expert", &cfg.action_expert)] {
        println!(
            "{name:<15} Gemma width {}, depth {}, mlp {}, {} heads / {} kv heads × {}",
            g.width, g.depth, g.mlp_dim, g.num_heads, g.num_kv_heads, g.head_dim
        );
    }
    println!(
        "io              {} cameras, prompt {} tokens, vocab {}, state {}, actions {}×{}",
        cfg.num_cameras, cfg.max_token_len, cfg.vocab_size, cfg.state_dim, cfg.action_horizon, cfg.action_dim
    );
    println!("sequence        prefix {} tokens, suffix {} tokens", cfg.prefix_len(), cfg.suffix_len());
    if cfg.pi05 {
        println!(
            "time, state     adaRMSNorm in the action expert (time MLP → scale/shift/gate); state {}",
            if cfg.discrete_state_input { "as 256-bin integers in the prompt" } else { "not read (discrete_state_input off, as pi05_libero)" }
        );
    } else {
        println!("time, state     action tokens mixed with the time embedding; state token from state_proj");
    }
    let counts = weights::parameter_counts(cfg)?;
    let total: usize = counts.iter().map(|(_, n)| n).sum();
    println!("parameters      {} total", human(total));
    for (block, n) in counts {
        println!("  {block:<30} {:>10}", human(n));
    }
    match ck.find_tokenizer(None) {
        Ok(p) => println!("tokenizer       {}", p.display()),
        Err(e) => println!("tokenizer       none: {e}"),
    }
    match &ck.norm_stats {
        Some((p, s)) => println!("norm stats      {} (state {}, actions {})", p.display(), s.state.dim(), s.actions.dim()),
        None => println!("norm stats      none"),
    }
    println!("conventions     {}", bundle.conventions.why);
    if let Some(Err(e)) = base_check {
        return Err(anyhow::Error::from(e).context(format!("{} is unusable: `eval` and `export` refuse it", dir.display())));
    }
    Ok(())
}

fn human(n: usize) -> String {
    match n {
        n if n >= 1_000_000_000 => format!("{:.3}B", n as f64 / 1e9),
        n if n >= 1_000_000 => format!("{:.2}M", n as f64 / 1e6),
        n if n >= 1_000 => format!("{:.1}k", n as f64 / 1e3),
        n => n.to_string(),
    }
}

#[cfg(test)]
mod tests {
    /// `robofft <command> --help` explains every argument of every command.
    #[test]
    fn every_argument_has_help_text() {
        use clap::CommandFactory;
        fn walk(c: &clap::Command, path: &str, missing: &mut Vec<String>) {
            for a in c.get_arguments() {
                let builtin = matches!(a.get_id().as_str(), "help" | "version");
                if !builtin && !a.is_hide_set() && a.get_help().is_none() && a.get_long_help().is_none() {
                    missing.push(format!("{path} {}", a.get_id()));
                }
            }
            for s in c.get_subcommands() {
                walk(s, &format!("{path} {}", s.get_name()), missing);
            }
        }
        let mut missing = Vec::new();
        walk(&super::Cli::command(), "robofft", &mut missing);
        assert!(missing.is_empty(), "arguments without help text: {missing:?}");
    }
}
