//! `robofft quickstart`: the embedded default job — `configs/quickstart.toml` (compiled in) run by
//! `robofft finetune`: the tiny π0 behaviour-cloned on the built-in arena's imperfect demonstrations
//! (`builtin:arena_bc`, compiled in) finetuned with RoboFFT, a before/after held-out success table, and the
//! finetuned checkpoint exported.

use anyhow::Result;
use robofft_run::run_config::RunConfig;
use robofft_run::run_dir::{utc_timestamp, RunDir};
use std::path::PathBuf;

const QUICKSTART_TOML: &str = include_str!("../../configs/quickstart.toml");

#[derive(clap::Args)]
pub struct QuickstartArgs {
    /// Override a config value, as with `robofft finetune --set` (e.g. `rl.iterations=100`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Where the finetuned checkpoint is exported (lerobot layout).
    #[arg(long, default_value = "checkpoints/quickstart")]
    out: PathBuf,
}

pub fn run(args: QuickstartArgs) -> Result<()> {
    let cfg = RunConfig::parse(QUICKSTART_TOML, &args.set)?;
    // Checked before the run, not after it: the export replaces only a checkpoint robofft wrote there (an
    // earlier quickstart's), never a directory of other files.
    crate::export::check_out_dir(&args.out, true)?;
    let root = cfg.run.out_dir.join(format!("{}-{}", cfg.name, utc_timestamp()));
    std::fs::create_dir_all(&root).map_err(|e| anyhow::anyhow!("creating {}: {e}", root.display()))?;
    let rd = RunDir { root: root.clone() };
    let lock = rd.lock()?;
    rd.mark()?;
    robofft_run::finetune::run_in(cfg, rd, false, lock)?;
    crate::export::export_run(&root, None, &args.out, robofft_model::weights::Layout::Lerobot, candle_core::DType::F32, true)?;
    println!("exported the finetuned policy to {} (lerobot layout); run directory {}", args.out.display(), root.display());
    Ok(())
}
