//! `robofft bench memory`: peak resident memory of one policy update (forward + backward) for each train
//! scope and model size, each case in a fresh child process (VmHWM of a process that did nothing else), and
//! a projection for the real π0 at micro-batch 32 against an 80 GB GPU.
//!
//! The projection scales measured per-row / per-observation costs of the mid model by the ratio of saved
//! activation counts (π0 / mid) from `saved_floats_per_token_layer`, the count of what the composed graph
//! keeps per token and layer; the measurement is what keeps that count honest.

use anyhow::{bail, Context, Result};
use candle_core::Device;
use rand::SeedableRng;
use robofft_model::config::{GemmaConfig, Pi0Config};
use robofft_model::weights::{expected_tensors, is_action_expert_param};

pub fn status_kb(field: &str) -> Result<u64> {
    let s = std::fs::read_to_string("/proc/self/status")?;
    let line = s.lines().find(|l| l.starts_with(field)).with_context(|| format!("no {field} in /proc/self/status"))?;
    Ok(line.split_whitespace().nth(1).context("malformed status line")?.parse()?)
}

/// Resets this process's peak resident set (VmHWM) to its current size (Linux ≥ 4.0).
pub fn reset_peak() -> Result<()> {
    std::fs::write("/proc/self/clear_refs", "5").context("resetting the peak RSS (/proc/self/clear_refs)")
}

/// One case, run in this (child) process: prints `setup_kb peak_kb`. Cases: `flow_sde`, `robofft<N_mc>`
/// (the paper's VLA settings), each the trainer's own objective with a separate θ_old pass.
pub fn run_case(preset: &str, scope: &str, case: &str, batch: usize) -> Result<()> {
    use crate::bench_update::UpdateBench;
    use robofft_rl::config::{RlConfig, TrainScope};
    let device = Device::Cpu;
    let cfg = Pi0Config::preset(preset).with_context(|| format!("unknown preset `{preset}`"))?;
    let scope = match scope {
        "expert" => TrainScope::Expert,
        "full" => TrainScope::Full,
        "lora" => TrainScope::Lora,
        _ => bail!("unknown scope `{scope}`"),
    };
    let rl = match case {
        "flow_sde" => RlConfig::pi_rl_flow_sde(),
        c if c.starts_with("robofft") => {
            let mut rl = RlConfig::robofft_vla();
            rl.surrogate.n_mc = c.trim_start_matches("robofft").parse().context("robofft<N_mc>")?;
            rl
        }
        _ => bail!("unknown case `{case}`"),
    };
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let bench = UpdateBench::new(&cfg, batch, scope, &mut rng, &device)?;
    let rl = bench.config(rl);
    let setup = status_kb("VmRSS:")?;
    reset_peak()?;
    bench.step(&rl, false, &mut rng)?;
    println!("{setup} {}", status_kb("VmHWM:")?);
    Ok(())
}

fn child(preset: &str, scope: &str, case: &str, batch: usize) -> Result<(f64, f64)> {
    let exe = std::env::current_exe()?;
    let out = std::process::Command::new(exe)
        .args(["bench", "memory-case", "--presets", preset, "--scope", scope, "--case", case, "--batch", &batch.to_string()])
        .output()?;
    if !out.status.success() {
        bail!("memory case {preset}/{scope}/{case} failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let v: Vec<f64> = text.split_whitespace().map(|x| x.parse::<f64>().map(|kb| kb / 1024.0)).collect::<std::result::Result<_, _>>()?;
    anyhow::ensure!(v.len() == 2, "unexpected output of the memory case: {text}");
    Ok((v[0], v[1]))
}

/// Floats the composed training graph keeps per token and layer of one Gemma expert (f32 on CPU): norms
/// (≈3 W each, two per layer), Q/K/V and their RoPE intermediates (≈4·(H + 2·KV)·hd), the attention's
/// logits and probabilities over S keys (2·H·S), the value products (≈3·H·hd), o/down projections and
/// residuals (≈4 W), the GeGLU MLP (gate, its GELU, up, product: 4 M).
pub fn saved_floats_per_token_layer(g: &GemmaConfig, keys: usize) -> f64 {
    let (w, m, h, kv, hd) = (g.width as f64, g.mlp_dim as f64, g.num_heads as f64, g.num_kv_heads as f64, g.head_dim as f64);
    6.0 * w + 4.0 * (h + 2.0 * kv) * hd + 2.0 * h * keys as f64 + 3.0 * h * hd + 4.0 * w + 4.0 * m
}

fn param_count(cfg: &Pi0Config, pred: impl Fn(&str) -> bool) -> f64 {
    expected_tensors(cfg).unwrap_or_default().iter().filter(|(k, _)| pred(k)).map(|(_, s)| s.iter().product::<usize>() as f64).sum()
}

pub fn run(presets: &str, batch: usize) -> Result<()> {
    println!("robofft bench memory — peak RSS of one policy update (forward + backward), batch {batch} chunk samples, f32 CPU, each case in a fresh process");
    println!("  {:<8} {:<7} {:<12} {:>12} {:>12} {:>14}", "model", "scope", "update", "setup MiB", "peak MiB", "update MiB");
    let mut mid_rows = None;
    for preset in presets.split(',').map(str::trim) {
        for scope in ["expert", "lora", "full"] {
            let mut got = Vec::new();
            for case in ["flow_sde", "robofft1", "robofft8"] {
                let (setup, peak) = child(preset, scope, case, batch)?;
                println!("  {preset:<8} {scope:<7} {case:<12} {setup:>12.0} {peak:>12.0} {:>14.0}", peak - setup);
                got.push(peak - setup);
            }
            if preset == "mid" && scope == "expert" {
                mid_rows = Some(got.clone());
            }
        }
    }
    // Projection for π0: per suffix row (one Monte-Carlo copy of one chunk), measured on mid as the slope
    // between N_mc = 1 and 8 (three passes, of which only θ's keeps a graph), scaled by the activation count.
    let pi0 = Pi0Config::pi0();
    let mid = Pi0Config::preset("mid").expect("mid preset");
    let keys = |c: &Pi0Config| c.prefix_len() - c.tokens_per_image() + c.suffix_len();
    let per_row_formula =
        |c: &Pi0Config| saved_floats_per_token_layer(&c.action_expert, keys(c)) * (c.suffix_len() * c.action_expert.depth) as f64 * 4.0 / (1 << 20) as f64;
    println!("\nProjection for the real π0, expert-only scope, N_mc = 8, micro-batch 32 (256 suffix rows), bf16 activations and frozen weights:");
    let f_mid = per_row_formula(&mid);
    let f_pi0 = per_row_formula(&pi0);
    let measured_row = mid_rows.map(|r| (r[2] - r[1]) / (7.0 * batch as f64));
    match measured_row {
        Some(m) => {
            println!("  mid: measured {m:.2} MiB per suffix row in f32, the activation count predicts {f_mid:.2} MiB (measured/count = {:.2})", m / f_mid)
        }
        None => println!("  (run with the mid preset to check the count against a measurement; count for mid: {f_mid:.2} MiB per row)"),
    }
    let calib = measured_row.map_or(1.0, |m| (m / f_mid).max(1.0));
    let row_bf16 = f_pi0 * calib / 2.0 / 1024.0; // GiB per row
    let total = param_count(&pi0, |_| true);
    let trainable = param_count(&pi0, is_action_expert_param);
    let weights = total * 2.0 / (1u64 << 30) as f64;
    let optimizer = trainable * 16.0 / (1u64 << 30) as f64; // f32 master + grad + AdamW m, v
    let copies = trainable * 2.0 * 2.0 / (1u64 << 30) as f64; // θ_old and θ_ref in bf16
    let kv = 32.0 * (pi0.paligemma.depth * (pi0.prefix_len() - pi0.tokens_per_image()) * pi0.paligemma.num_kv_heads * pi0.paligemma.head_dim * 2 * 2) as f64
        / (1u64 << 30) as f64;
    let acts = 256.0 * row_bf16;
    let sum = weights + optimizer + copies + kv + acts;
    println!(
        "  parameters {:.2} B ({:.0} M trainable): weights {weights:.1} GiB, optimizer state {optimizer:.1} GiB, θ_old + θ_ref {copies:.1} GiB",
        total / 1e9,
        trainable / 1e6
    );
    println!("  prefix KV cache (32 observations) {kv:.1} GiB; suffix activations {:.0} MiB per row × 256 rows = {acts:.1} GiB", row_bf16 * 1024.0);
    println!(
        "  total ≈ {sum:.1} GiB of 80 GB ({:.1} GiB) → {}",
        80e9 / (1u64 << 30) as f64,
        if sum < 0.9 * 80e9 / (1u64 << 30) as f64 { "fits" } else { "does not fit: use a smaller micro-batch or N_mc" }
    );
    Ok(())
}
