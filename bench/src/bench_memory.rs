//! `robofft bench memory`: peak resident memory of one policy update (forward + backward) for each train
//! scope and model size, each case in a fresh child process (VmHWM of a process that did nothing else), and
//! a projection for the real π0 per scope (expert-only, LoRA, full) and micro-batch against 24, 48 and 80 GB.
//!
//! The projection scales measured per-row / per-observation costs of the mid model by the ratio of saved
//! activation counts (π0 / mid) from `saved_floats_per_token_layer`, the count of what the composed graph
//! keeps per token and layer; the measurement is what keeps that count honest.

use anyhow::{bail, Context, Result};
use candle_core::Device;
use rand::SeedableRng;
use robofft_model::config::{GemmaConfig, Pi0Config};
use robofft_model::weights::{expected_tensors, is_action_expert_param};
use robofft_run::memory::{reset_peak, status_kb};

/// One case, run in this (child) process: prints `setup_kb peak_kb`. Cases: `flow_sde`, `robofft<N_mc>`
/// (the paper's VLA settings), each the trainer's own objective with a separate θ_old pass.
pub fn run_case(preset: &str, scope: &str, case: &str, batch: usize) -> Result<()> {
    use crate::bench_update::UpdateBench;
    use robofft_rl::config::{RlConfig, TrainScope};
    let device = Device::Cpu;
    let cfg = Pi0Config::preset(preset).with_context(|| format!("unknown preset `{preset}`"))?;
    let scope = TrainScope::from_name(scope).with_context(|| format!("unknown scope `{scope}`"))?;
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
    // The allocator keeps freed memory (main's mallopt): hand the set-up's garbage back first, so the update's
    // peak is measured above what is live, not absorbed by what the set-up left free.
    #[cfg(target_os = "linux")]
    // SAFETY: malloc_trim only returns free heap pages to the kernel.
    unsafe {
        libc::malloc_trim(0);
    }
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
    // mid's expert-only, LoRA and full rows (flow_sde, robofft1, robofft8), the projection's calibration.
    let mut mid_rows: Option<Vec<Vec<f64>>> = None;
    let mut mid_got = Vec::new();
    for preset in presets.split(',').map(str::trim) {
        for scope in ["expert", "lora", "full"] {
            let mut got = Vec::new();
            for case in ["flow_sde", "robofft1", "robofft8"] {
                let (setup, peak) = child(preset, scope, case, batch)?;
                println!("  {preset:<8} {scope:<7} {case:<12} {setup:>12.0} {peak:>12.0} {:>14.0}", peak - setup);
                got.push(peak - setup);
            }
            if preset == "mid" {
                mid_got.push(got.clone());
                if mid_got.len() == 3 {
                    mid_rows = Some(mid_got.clone());
                }
            }
        }
    }
    // Projection for π0: per suffix row (one Monte-Carlo copy of one chunk), measured on mid as the slope
    // between N_mc = 1 and 8 (three passes, of which only θ's keeps a graph), scaled by the activation count;
    // per observation, the prefix activations a prefix-training scope keeps for its backward, measured on mid
    // as that scope's Flow-SDE update minus expert-only's (less full scope's weight gradients), scaled the
    // same way. LoRA keeps more per linear than full (its base output and low-rank output beside their sum).
    let pi0 = Pi0Config::pi0();
    let mid = Pi0Config::preset("mid").expect("mid preset");
    let keys = |c: &Pi0Config| c.prefix_len() - c.tokens_per_image() + c.suffix_len();
    let per_row_formula =
        |c: &Pi0Config| saved_floats_per_token_layer(&c.action_expert, keys(c)) * (c.suffix_len() * c.action_expert.depth) as f64 * 4.0 / (1 << 20) as f64;
    let per_obs_prefix_formula =
        |c: &Pi0Config| saved_floats_per_token_layer(&c.paligemma, c.prefix_len()) * (c.prefix_len() * c.paligemma.depth) as f64 * 4.0 / (1 << 20) as f64;
    let (f_mid, f_pi0) = (per_row_formula(&mid), per_row_formula(&pi0));
    let (p_mid, p_pi0) = (per_obs_prefix_formula(&mid), per_obs_prefix_formula(&pi0));
    println!("\nProjection for the real π0 (PROJECTED, not measured: mid's measured costs scaled by activation counts), N_mc = 8, bf16 activations and frozen weights:");
    let mid_grads = param_count(&mid, |_| true) * 4.0 / (1 << 20) as f64;
    let measured_row = mid_rows.as_ref().map(|r| (r[0][2] - r[0][1]) / (7.0 * batch as f64));
    let measured_prefix = mid_rows.as_ref().map(|r| {
        let lora = ((r[1][0] - r[0][0]) / batch as f64).max(0.0);
        let full = ((r[2][0] - r[0][0] - mid_grads) / batch as f64).max(0.0);
        (lora, full)
    });
    match (measured_row, measured_prefix) {
        (Some(m), Some((pl, pf))) => {
            println!("  mid: measured {m:.2} MiB per suffix row in f32 (the count predicts {f_mid:.2}, measured/count = {:.2})", m / f_mid);
            println!(
                "  mid: measured prefix activations per observation, f32: LoRA {pl:.2} MiB, full {pf:.2} MiB (count {p_mid:.2}; measured/count {:.2} and {:.2})",
                pl / p_mid,
                pf / p_mid
            );
        }
        _ => println!("  (run with the mid preset to calibrate; counts for mid: {f_mid:.2} MiB per suffix row, {p_mid:.2} MiB per observation's prefix)"),
    }
    let row_calib = measured_row.map_or(1.0, |m| (m / f_mid).max(1.0));
    let (lora_calib, full_calib) = measured_prefix.map_or((1.0, 1.0), |(pl, pf)| ((pl / p_mid).max(1.0), (pf / p_mid).max(1.0)));
    let gib = (1u64 << 30) as f64;
    let row_bf16 = f_pi0 * row_calib / 2.0 / 1024.0; // GiB per suffix row
    let prefix_bf16 = |calib: f64| p_pi0 * calib / 2.0 / 1024.0; // GiB per observation
    let total = param_count(&pi0, |_| true);
    let expert = param_count(&pi0, is_action_expert_param);
    let lora = robofft_rl::config::LoraConfig::default();
    let adapters: f64 = lora.target_weights(&pi0)?.iter().map(|(_, s)| (lora.rank * (s[0] + s[1])) as f64).sum();
    let projections = param_count(&pi0, |n| !n.starts_with("paligemma_with_expert."));
    let kv_per_obs =
        (pi0.paligemma.depth * (pi0.prefix_len() - pi0.tokens_per_image()) * pi0.paligemma.num_kv_heads * pi0.paligemma.head_dim * 2 * 2) as f64 / gib;
    println!(
        "  parameters {:.2} B; trainable: expert-only {:.0} M, LoRA (rank {}, all seven linears, both experts) {:.1} M adapters + {:.1} M projections, full {:.2} B",
        total / 1e9,
        expert / 1e6,
        lora.rank,
        adapters / 1e6,
        projections / 1e6,
        total / 1e9
    );
    println!(
        "  per unit: suffix row {:.0} MiB, prefix graph per observation {:.0} MiB (LoRA) / {:.0} MiB (full), prefix KV per observation {:.0} MiB; trainable f32 master + grad + AdamW m, v = 16 B/param, frozen bf16 2 B/param, θ_old + θ_ref 4 B per trainable param",
        row_bf16 * 1024.0,
        prefix_bf16(lora_calib) * 1024.0,
        prefix_bf16(full_calib) * 1024.0,
        kv_per_obs * 1024.0
    );
    // (scope, trainable parameters, frozen parameters, prefix graph per observation)
    let scopes = [
        ("expert", expert, total - expert, 0.0),
        ("lora", adapters + projections, total - projections, prefix_bf16(lora_calib)),
        ("full", total, 0.0, prefix_bf16(full_calib)),
    ];
    let batches = [1usize, 4, 8, 16, 32];
    print!("  {:<7} {:>10}", "scope", "fixed GiB");
    for m in batches {
        print!(" {:>9}", format!("mb {m}"));
    }
    println!("   largest micro-batch that fits 24 / 48 / 80 GB (90 % usable)");
    for (name, trainable, frozen, prefix_graph) in scopes {
        let fixed = (frozen * 2.0 + trainable * 16.0 + trainable * 4.0) / gib;
        let per_obs = 8.0 * row_bf16 + kv_per_obs + prefix_graph;
        print!("  {name:<7} {fixed:>10.1}");
        for m in batches {
            print!(" {:>9.1}", fixed + m as f64 * per_obs);
        }
        let fits = |gb: f64| {
            let usable = 0.9 * gb * 1e9 / gib;
            if usable <= fixed {
                "none".to_string()
            } else {
                format!("{}", ((usable - fixed) / per_obs).floor() as usize)
            }
        };
        println!("   {} / {} / {}", fits(24.0), fits(48.0), fits(80.0));
    }
    Ok(())
}
