//! Model crate tests on the tiny π0: masks, cache ≡ joint forward, gradients vs finite differences, weight
//! round trips and every bad-weights error, configs, tokenizer, preprocessing, samplers, loss.

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use robofft_model::attention::{make_attn_mask, positions_from_pad};
use robofft_model::checkpoint::Checkpoint;
use robofft_model::config::Pi0Config;
use robofft_model::flow::{flow_matching_loss, gaussian, sample_actions, time_grid, Sampler};
use robofft_model::init::{init_checkpoint, random_weights};
use robofft_model::norm_stats::{delta_to_absolute, NormStats, Stats};
use robofft_model::pi0::repeat_rows;
use robofft_model::preprocess::{resize_with_pad, to_model_input, RgbImage};
use robofft_model::tokenizer::{tiny_tokenizer_json, PromptTokenizer};
use robofft_model::weights::{self, expected_tensors, is_action_expert_param, Layout};
use robofft_model::{Error, Observation, Params, Pi0};
use std::collections::HashMap;

type R<T> = std::result::Result<T, Box<dyn std::error::Error>>;

fn dev() -> Device {
    Device::Cpu
}

fn tiny() -> Pi0Config {
    Pi0Config::tiny()
}

/// Two observations with different prompt lengths; row 1 has its wrist camera masked too.
fn observation(cfg: &Pi0Config, rng: &mut impl Rng) -> R<Observation> {
    let b = 2;
    let s = cfg.vision.image_size;
    let images = gaussian(rng, &[b, cfg.num_cameras, 3, s, s], &dev())?.tanh()?;
    let ids: Vec<u32> = (0..b * cfg.max_token_len).map(|_| rng.random_range(3..cfg.vocab_size as u32)).collect();
    Ok(Observation {
        images,
        image_masks: vec![vec![true, true, false], vec![true, false, false]],
        tokens: Tensor::from_vec(ids, (b, cfg.max_token_len), &dev())?,
        token_masks: vec![(0..cfg.max_token_len).map(|i| i < 7).collect(), (0..cfg.max_token_len).map(|i| i < 11).collect()],
        state: gaussian(rng, &[b, cfg.state_dim], &dev())?,
    })
}

fn model(cfg: &Pi0Config, seed: u64) -> R<(Pi0, Params)> {
    let params = Params::new(random_weights(cfg, seed, &dev())?);
    Ok((Pi0::new(cfg, &params, &dev())?, params))
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> R<f32> {
    Ok((a - b)?.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?)
}

// ---------------------------------------------------------------- masks and positions

#[test]
fn mask_rule_hand_made_cases() {
    let all = |n| vec![vec![true; n]];
    // All ar = 1: causal.
    let m = make_attn_mask(&all(3), &[true, true, true]);
    assert_eq!(m[0], vec![vec![true, false, false], vec![true, true, false], vec![true, true, true]]);
    // Prefix-LM: a bidirectional block of 3, then two causal tokens.
    let m = make_attn_mask(&all(5), &[false, false, false, true, true]);
    assert_eq!(m[0][0], vec![true, true, true, false, false]);
    assert_eq!(m[0][2], vec![true, true, true, false, false]);
    assert_eq!(m[0][3], vec![true, true, true, true, false]);
    assert_eq!(m[0][4], vec![true, true, true, true, true]);
    // π0: prefix(2) | state | actions(3).
    let ar = [false, false, true, true, false, false];
    let m = make_attn_mask(&all(6), &ar);
    assert_eq!(m[0][0], vec![true, true, false, false, false, false], "prefix never sees the suffix");
    assert_eq!(m[0][2], vec![true, true, true, false, false, false], "state sees prefix + itself");
    for row in &m[0][3..6] {
        assert_eq!(row, &vec![true; 6], "actions see everything, bidirectionally");
    }
    // Padding: a padded key is invisible to every query, and a padded query row is empty.
    let pad = vec![vec![true, false, true, true]];
    let m = make_attn_mask(&pad, &[false, false, true, false]);
    assert!(m[0].iter().all(|row| !row[1]));
    assert_eq!(m[0][1], vec![false; 4]);
    assert_eq!(m[0][2], vec![true, false, true, true]);
}

#[test]
fn positions_skip_padding() {
    assert_eq!(positions_from_pad(&[true, true, false, true], 0), vec![0, 1, 1, 2]);
    assert_eq!(positions_from_pad(&[true, true, true], 5), vec![5, 6, 7]);
    // LIBERO: base + left wrist real, right wrist masked, then text: text starts right after the left wrist.
    let mut pad = vec![true; 4];
    pad.extend(vec![false; 2]);
    pad.extend(vec![true; 2]);
    assert_eq!(positions_from_pad(&pad, 0), vec![0, 1, 2, 3, 3, 3, 4, 5]);
}

// ---------------------------------------------------------------- cache ≡ joint

#[test]
fn cached_velocity_equals_joint_forward() -> R<()> {
    let cfg = tiny();
    let (m, _) = model(&cfg, 1)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let obs = observation(&cfg, &mut rng)?;
    let x_t = gaussian(&mut rng, &[2, cfg.action_horizon, cfg.action_dim], &dev())?;
    let t = [0.7f32, 0.2];
    let joint = m.velocity_joint(&obs, &x_t, &t)?.velocity;
    let cache = m.prefix_cache(&obs)?;
    let cached = m.velocity(&cache, &obs.state, &x_t, &t)?.velocity;
    let d = max_abs_diff(&joint, &cached)?;
    assert!(d < 1e-5, "cached vs joint velocity differ by {d}");
    let scale = joint.abs()?.mean_all()?.to_scalar::<f32>()?;
    assert!(scale > 0.1, "velocity is degenerate (mean |v| = {scale})");
    Ok(())
}

#[test]
fn n_suffix_rows_per_cached_prefix_equal_repeated_observations() -> R<()> {
    let cfg = tiny();
    let (m, _) = model(&cfg, 2)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(4);
    let obs = observation(&cfg, &mut rng)?;
    let n = 3;
    let x_t = gaussian(&mut rng, &[2 * n, cfg.action_horizon, cfg.action_dim], &dev())?;
    let t: Vec<f32> = (0..2 * n).map(|i| 0.1 + 0.15 * i as f32).collect();
    let cache = m.prefix_cache(&obs)?;
    assert_eq!(cache.batch(), 2);
    let fast = m.velocity(&cache, &obs.state, &x_t, &t)?.velocity;
    let rep = obs.repeat_rows(n)?;
    let joint = m.velocity_joint(&rep, &x_t, &t)?.velocity;
    let d = max_abs_diff(&fast, &joint)?;
    assert!(d < 1e-5, "N rows per prefix vs repeated joint: {d}");
    // The rows really differ (so the comparison is not vacuous).
    assert!(max_abs_diff(&fast.narrow(0, 0, 1)?, &fast.narrow(0, 1, 1)?)? > 1e-3);
    Ok(())
}

/// The fused CPU kernels (split softmax of the cached attention, one-expf GELU) against candle's composed
/// ops, values and gradients, with padding that differs per prefix row, n = 3 copies, 1 and 2 KV heads.
#[test]
fn fused_kernels_equal_the_composed_ops_with_gradients() -> R<()> {
    use robofft_model::attention::{cached_attention, cached_attention_composed, LayerCache};
    use robofft_model::kernels::SuffixMask;
    let mut rng = rand::rngs::StdRng::seed_from_u64(21);
    for kv in [1usize, 2] {
        let (bp, n, h, ts, tp, d) = (2usize, 3usize, 4usize, 4usize, 6usize, 8usize);
        let bs = bp * n;
        let q = Var::from_tensor(&gaussian(&mut rng, &[bs, h, ts, d], &dev())?)?;
        let k = Var::from_tensor(&gaussian(&mut rng, &[bs, kv, ts, d], &dev())?)?;
        let v = Var::from_tensor(&gaussian(&mut rng, &[bs, kv, ts, d], &dev())?)?;
        let ck = Var::from_tensor(&gaussian(&mut rng, &[bp, kv, tp, d], &dev())?)?;
        let cv = Var::from_tensor(&gaussian(&mut rng, &[bp, kv, tp, d], &dev())?)?;
        let cache = LayerCache { k: ck.as_tensor().clone(), v: cv.as_tensor().clone() };
        let prefix_pad = vec![vec![true, true, true, true, false, false], vec![true, true, false, true, true, true]];
        let inner = make_attn_mask(&[vec![true; ts]], &[true, true, false, false]).remove(0);
        let mask = SuffixMask::new(&prefix_pad, &inner);
        let w = gaussian(&mut rng, &[bs, ts, h * d], &dev())?;
        let fused = cached_attention(q.as_tensor(), k.as_tensor(), v.as_tensor(), &cache, &mask)?;
        let composed = cached_attention_composed(q.as_tensor(), k.as_tensor(), v.as_tensor(), &cache, &mask.additive(n, &dev())?)?;
        let dv = max_abs_diff(&fused, &composed)?;
        assert!(dv < 1e-5, "kv={kv}: fused vs composed attention differ by {dv}");
        assert!(composed.abs()?.mean_all()?.to_scalar::<f32>()? > 0.1);
        let gf = (fused * &w)?.sum_all()?.backward()?;
        let gc = (composed * &w)?.sum_all()?.backward()?;
        for (name, var) in [("q", &q), ("k", &k), ("v", &v), ("cache k", &ck), ("cache v", &cv)] {
            let (a, b) = (gf.get(var).expect("fused grad"), gc.get(var).expect("composed grad"));
            let dg = max_abs_diff(a, b)?;
            let scale = b.abs()?.mean_all()?.to_scalar::<f32>()?;
            assert!(dg < 1e-5 && scale > 1e-3, "kv={kv}: gradient of {name} differs by {dg} (scale {scale})");
        }
    }
    // GELU over a range that reaches both saturated ends, and its gradient.
    let x = Var::from_tensor(&(gaussian(&mut rng, &[4096], &dev())? * 4.0)?)?;
    let ours = robofft_model::layers::gelu_tanh(x.as_tensor())?;
    let candle = x.as_tensor().gelu()?;
    let dv = max_abs_diff(&ours, &candle)?;
    assert!(dv < 2e-6, "GELU differs from candle's by {dv}");
    let w = gaussian(&mut rng, &[4096], &dev())?;
    let g1 = (ours * &w)?.sum_all()?.backward()?;
    let g2 = (candle * &w)?.sum_all()?.backward()?;
    let dg = max_abs_diff(g1.get(&x).unwrap(), g2.get(&x).unwrap())?;
    assert!(dg < 1e-5, "GELU gradient differs from candle's by {dg}");
    Ok(())
}

#[test]
fn dropping_a_camera_masked_everywhere_changes_nothing() -> R<()> {
    // Row 1 alone drops the left-wrist camera (masked everywhere); in the batch of two it is kept
    // (row 0 has it) but masked for row 1. Both must give row 1 the same velocity.
    let cfg = tiny();
    let (m, _) = model(&cfg, 5)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(6);
    let obs = observation(&cfg, &mut rng)?;
    let x_t = gaussian(&mut rng, &[2, cfg.action_horizon, cfg.action_dim], &dev())?;
    let both = m.velocity_joint(&obs, &x_t, &[0.5, 0.5])?.velocity;
    let row1 = obs.rows(1, 1)?;
    let alone = m.velocity_joint(&row1, &x_t.narrow(0, 1, 1)?, &[0.5])?.velocity;
    let d = max_abs_diff(&both.narrow(0, 1, 1)?, &alone)?;
    assert!(d < 1e-5, "masked camera kept vs dropped: {d}");
    Ok(())
}

// ---------------------------------------------------------------- gradients

/// Directional finite difference along a random direction for one parameter, against Σ g·D.
fn check_direction(var: &Var, grad: &Tensor, loss_fn: &dyn Fn() -> R<f64>, rng: &mut impl Rng, name: &str) -> R<()> {
    let orig = var.as_tensor().copy()?;
    // A unit-norm direction: the step stays small relative to the weights whatever the tensor's size.
    let dir = gaussian(rng, orig.dims(), &dev())?;
    let dir = (&dir / dir.sqr()?.sum_all()?.sqrt()?.to_scalar::<f32>()? as f64)?;
    let analytic = (grad * &dir)?.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()?;
    let h = 1e-2;
    var.set(&(&orig + (&dir * h)?)?)?;
    let lp = loss_fn()?;
    var.set(&(&orig - (&dir * h)?)?)?;
    let lm = loss_fn()?;
    var.set(&orig)?;
    let fd = (lp - lm) / (2.0 * h);
    let tol = 2e-2 * analytic.abs().max(fd.abs()) + 2e-3;
    assert!((analytic - fd).abs() <= tol, "{name}: analytic {analytic:.6} vs finite difference {fd:.6}");
    assert!(analytic.abs() > 1e-4, "{name}: gradient is (nearly) zero: {analytic}");
    Ok(())
}

#[test]
fn gradients_of_every_block_match_finite_differences() -> R<()> {
    let cfg = tiny();
    let mut params = Params::new(random_weights(&cfg, 7, &dev())?);
    let vars = params.make_trainable(|_| true)?;
    let m = Pi0::new(&cfg, &params, &dev())?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(8);
    let obs = observation(&cfg, &mut rng)?;
    let actions = gaussian(&mut rng, &[2, cfg.action_horizon, cfg.action_dim], &dev())?;
    let n = 2;
    let t = vec![0.9f32, 0.3, 0.6, 0.05];
    let noise = gaussian(&mut rng, &[2 * n, cfg.action_horizon, cfg.action_dim], &dev())?;
    // Trainable prefix: the cache keeps its graph, so gradients reach SigLIP and the prefix expert.
    let loss = || -> R<Tensor> {
        let cache = m.prefix_cache(&obs)?;
        Ok(flow_matching_loss(&m, &cache, &obs.state, &actions, &t, &noise, None)?.per_sample.sum_all()?)
    };
    let grads = loss()?.backward()?;
    let eval = || -> R<f64> { Ok(loss()?.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
    let blocks = [
        "vision_tower.vision_model.embeddings.patch_embedding.weight",
        "vision_tower.vision_model.embeddings.patch_embedding.bias",
        "vision_tower.vision_model.embeddings.position_embedding.weight",
        "vision_tower.vision_model.encoder.layers.0.layer_norm1.weight",
        "vision_tower.vision_model.encoder.layers.0.self_attn.q_proj.weight",
        "vision_tower.vision_model.encoder.layers.0.self_attn.v_proj.bias",
        "vision_tower.vision_model.encoder.layers.1.mlp.fc1.weight",
        "vision_tower.vision_model.encoder.layers.1.layer_norm2.bias",
        "vision_tower.vision_model.post_layernorm.weight",
        "multi_modal_projector.linear.weight",
        "language_model.embed_tokens.weight",
        "language_model.layers.0.input_layernorm.weight",
        "language_model.layers.0.self_attn.q_proj.weight",
        "language_model.layers.1.self_attn.k_proj.weight",
        "language_model.layers.1.self_attn.v_proj.weight",
        "language_model.layers.0.self_attn.o_proj.weight",
        "language_model.layers.0.mlp.gate_proj.weight",
        "language_model.layers.0.mlp.up_proj.weight",
        "language_model.layers.0.mlp.down_proj.weight",
        "language_model.layers.0.post_attention_layernorm.weight",
        "gemma_expert.model.layers.0.input_layernorm.weight",
        "gemma_expert.model.layers.0.self_attn.q_proj.weight",
        "gemma_expert.model.layers.1.self_attn.k_proj.weight",
        "gemma_expert.model.layers.1.self_attn.v_proj.weight",
        "gemma_expert.model.layers.1.self_attn.o_proj.weight",
        "gemma_expert.model.layers.1.mlp.gate_proj.weight",
        "gemma_expert.model.layers.1.mlp.up_proj.weight",
        "gemma_expert.model.layers.1.mlp.down_proj.weight",
        "gemma_expert.model.layers.1.post_attention_layernorm.weight",
        "gemma_expert.model.norm.weight",
        "state_proj.weight",
        "action_in_proj.bias",
        "action_time_mlp_in.weight",
        "action_time_mlp_out.weight",
        "action_out_proj.weight",
        "action_out_proj.bias",
    ];
    let mut checked = 0;
    for suffix in blocks {
        let (name, var) = vars.iter().find(|(n, _)| n.ends_with(suffix)).unwrap_or_else(|| panic!("no parameter ends with {suffix}"));
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient recorded"));
        check_direction(var, g, &eval, &mut rng, name)?;
        checked += 1;
    }
    assert_eq!(checked, blocks.len());
    // The last prefix layer's MLP and the prefix final norm never influence the actions: no gradient.
    let last_mlp = vars.iter().find(|(n, _)| n.ends_with("language_model.layers.1.mlp.up_proj.weight")).unwrap();
    assert!(grads.get(last_mlp.1.as_tensor()).is_none_or(|g| g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() == 0.0));
    Ok(())
}

#[test]
fn frozen_prefix_gives_the_same_expert_gradients_as_the_joint_forward() -> R<()> {
    let cfg = tiny();
    let mut params = Params::new(random_weights(&cfg, 9, &dev())?);
    let vars = params.make_trainable(is_action_expert_param)?;
    assert!(vars.iter().all(|(n, _)| n.starts_with("paligemma_with_expert.gemma_expert") || !n.starts_with("paligemma")));
    let m = Pi0::new(&cfg, &params, &dev())?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(10);
    let obs = observation(&cfg, &mut rng)?;
    let x_t = gaussian(&mut rng, &[2, cfg.action_horizon, cfg.action_dim], &dev())?;
    let t = [0.4f32, 0.8];
    let cache = m.prefix_cache(&obs)?.detach();
    let g_cached = m.velocity(&cache, &obs.state, &x_t, &t)?.velocity.sqr()?.sum_all()?.backward()?;
    let g_joint = m.velocity_joint(&obs, &x_t, &t)?.velocity.sqr()?.sum_all()?.backward()?;
    for (name, var) in &vars {
        let a = g_cached.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient (cached)"));
        let b = g_joint.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient (joint)"));
        let d = max_abs_diff(a, b)?;
        let s = b.abs()?.flatten_all()?.max(0)?.to_scalar::<f32>()?;
        assert!(d <= 1e-4 * s.max(1.0), "{name}: cached vs joint gradient differ by {d} (scale {s})");
    }
    Ok(())
}

// ---------------------------------------------------------------- weights

fn bits(t: &Tensor) -> Vec<u32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()
}

#[test]
fn save_load_round_trip_is_bit_exact_in_every_layout() -> R<()> {
    let cfg = tiny();
    let tensors = random_weights(&cfg, 11, &dev())?;
    let dir = tempfile::tempdir()?;
    for layout in [Layout::OpenpiConverted, Layout::Lerobot, Layout::LerobotLegacy] {
        let path = dir.path().join(format!("{}.safetensors", layout.name()));
        weights::save(&tensors, &path, layout, DType::F32)?;
        let loaded = weights::load(&path, &cfg, &dev())?;
        assert_eq!(loaded.layout, layout, "layout detection");
        assert_eq!(loaded.tensors.len(), tensors.len());
        for (k, t) in &tensors {
            assert_eq!(bits(t), bits(&loaded.tensors[k]), "{k} in {}", layout.name());
        }
        // The stored names are the layout's: the tied embedding lives under lm_head, as save_model leaves it.
        let st = candle_core::safetensors::load(&path, &dev())?;
        let embed_key = weights::stored_name(weights::EMBED, layout);
        assert!(embed_key.ends_with("lm_head.weight") && st.contains_key(&embed_key), "{embed_key}");
        match layout {
            Layout::OpenpiConverted => assert!(st.keys().all(|k| !k.starts_with("model."))),
            Layout::Lerobot => assert!(st.contains_key("model.paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn.q_proj.weight")),
            Layout::LerobotLegacy => assert!(st.contains_key("model.paligemma_with_expert.paligemma.language_model.model.layers.0.self_attn.q_proj.weight")),
        }
    }
    // bf16 on disk: loads as the bf16-rounded f32 values.
    let path = dir.path().join("bf16.safetensors");
    weights::save(&tensors, &path, Layout::Lerobot, DType::BF16)?;
    let loaded = weights::load(&path, &cfg, &dev())?;
    assert_eq!(loaded.stored_dtypes.get("bf16"), Some(&tensors.len()));
    let k = "action_out_proj.weight";
    let rounded = tensors[k].to_dtype(DType::BF16)?.to_dtype(DType::F32)?;
    assert_eq!(bits(&rounded), bits(&loaded.tensors[k]));
    Ok(())
}

fn write_raw(path: &std::path::Path, tensors: &HashMap<String, Tensor>) -> R<()> {
    candle_core::safetensors::save(tensors, path)?;
    Ok(())
}

fn openpi_named(tensors: &HashMap<String, Tensor>) -> HashMap<String, Tensor> {
    tensors.iter().map(|(k, v)| (weights::stored_name(k, Layout::OpenpiConverted), v.clone())).collect()
}

fn load_err(path: &std::path::Path, cfg: &Pi0Config) -> String {
    match weights::load(path, cfg, &dev()) {
        Ok(_) => panic!("{} loaded but should not", path.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_weights_give_clear_errors() -> R<()> {
    let cfg = tiny();
    let good = openpi_named(&random_weights(&cfg, 12, &dev())?);
    let dir = tempfile::tempdir()?;

    let missing_key = "paligemma_with_expert.gemma_expert.model.layers.1.mlp.down_proj.weight";
    let mut t = good.clone();
    t.remove(missing_key);
    t.insert("paligemma_with_expert.something_else.weight".into(), Tensor::zeros(3, DType::F32, &dev())?);
    let wrong = "state_proj.weight";
    t.insert(wrong.into(), Tensor::zeros((7, 3), DType::F32, &dev())?);
    let p = dir.path().join("bad_keys.safetensors");
    write_raw(&p, &t)?;
    let e = load_err(&p, &cfg);
    assert!(e.contains(&p.display().to_string()), "names the file: {e}");
    assert!(e.contains(missing_key), "names the missing key: {e}");
    assert!(e.contains("paligemma_with_expert.something_else.weight"), "names the unexpected key: {e}");
    assert!(e.contains("state_proj.weight: expected [32, 8], found [7, 3]"), "expected vs found shape: {e}");

    // Truncated: a prefix of a valid file.
    let full = dir.path().join("good.safetensors");
    write_raw(&full, &good)?;
    let bytes = std::fs::read(&full)?;
    for (name, data) in [
        ("truncated", bytes[..bytes.len() / 2].to_vec()),
        ("header_cut", bytes[..12].to_vec()),
        ("garbage", b"definitely not safetensors".to_vec()),
        ("empty", vec![]),
    ] {
        let p = dir.path().join(format!("{name}.safetensors"));
        std::fs::write(&p, data)?;
        let e = load_err(&p, &cfg);
        assert!(e.contains(&p.display().to_string()) && (e.contains("truncated or corrupt") || e.contains("safetensors")), "{name}: {e}");
    }
    let e = load_err(&dir.path().join("absent.safetensors"), &cfg);
    assert!(e.contains("absent.safetensors"), "{e}");

    // Unsupported dtype names the key.
    let mut t = good.clone();
    t.insert("action_out_proj.bias".into(), Tensor::zeros(cfg.action_dim, DType::U8, &dev())?);
    let p = dir.path().join("dtype.safetensors");
    write_raw(&p, &t)?;
    let e = load_err(&p, &cfg);
    assert!(e.contains("action_out_proj.bias") && e.contains("U8"), "{e}");

    // A file for another architecture: every mismatch reported at once, not only the first.
    let e = load_err(&full, &Pi0Config { action_dim: 16, ..tiny() });
    assert!(e.matches("expected").count() >= 3, "{e}");
    Ok(())
}

#[test]
fn tied_embedding_and_expert_lm_head_conventions() -> R<()> {
    let cfg = tiny();
    let tensors = random_weights(&cfg, 13, &dev())?;
    let dir = tempfile::tempdir()?;
    // openpi-converted files carry the embedding only as paligemma.lm_head and an unused expert lm_head.
    let mut t = openpi_named(&tensors);
    assert!(t.contains_key("paligemma_with_expert.paligemma.lm_head.weight"));
    t.insert("paligemma_with_expert.gemma_expert.lm_head.weight".into(), Tensor::zeros((cfg.vocab_size, cfg.action_expert.width), DType::F32, &dev())?);
    let p = dir.path().join("converted.safetensors");
    write_raw(&p, &t)?;
    let loaded = weights::load(&p, &cfg, &dev())?;
    assert_eq!(bits(&loaded.tensors[weights::EMBED]), bits(&tensors[weights::EMBED]));
    // A file with both embed_tokens and the lm_head alias: embed_tokens wins.
    let mut t = openpi_named(&tensors);
    t.insert(weights::EMBED.into(), (tensors[weights::EMBED].clone() * 2.0)?);
    let p = dir.path().join("both.safetensors");
    write_raw(&p, &t)?;
    let loaded = weights::load(&p, &cfg, &dev())?;
    assert_eq!(bits(&loaded.tensors[weights::EMBED]), bits(&(tensors[weights::EMBED].clone() * 2.0)?));
    // π0 files carrying π0.5's time-MLP names.
    let mut t = openpi_named(&tensors);
    for s in ["weight", "bias"] {
        let v = t.remove(&format!("action_time_mlp_in.{s}")).unwrap();
        t.insert(format!("time_mlp_in.{s}"), v);
    }
    let p = dir.path().join("renamed.safetensors");
    write_raw(&p, &t)?;
    weights::load(&p, &cfg, &dev())?;
    Ok(())
}

#[test]
fn every_expected_tensor_is_used_by_the_model() -> R<()> {
    // A parameter the loader demands but the model never reads would make "0 missing keys" meaningless.
    let cfg = tiny();
    let all = random_weights(&cfg, 14, &dev())?;
    for name in expected_tensors(&cfg)?.keys() {
        let mut t = all.clone();
        t.remove(name);
        assert!(Pi0::new(&cfg, &Params::new(t), &dev()).is_err(), "{name} is never read by Pi0::new");
    }
    Ok(())
}

// ---------------------------------------------------------------- configs

#[test]
fn checkpoint_configs_map_to_the_real_sizes() -> R<()> {
    let openpi = serde_json::json!({"action_dim": 32, "action_horizon": 50, "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "precision": "bfloat16"});
    assert_eq!(Pi0Config::from_checkpoint_json(&openpi)?, Pi0Config::pi0());
    let lerobot = serde_json::json!({"type": "pi0", "chunk_size": 50, "n_action_steps": 50, "max_state_dim": 32, "max_action_dim": 32,
        "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "tokenizer_max_length": 48});
    assert_eq!(Pi0Config::from_checkpoint_json(&lerobot)?, Pi0Config::pi0());
    let lora = serde_json::json!({"paligemma_variant": "gemma_2b_lora", "action_expert_variant": "gemma_300m_lora", "action_horizon": 10});
    assert_eq!(Pi0Config::from_checkpoint_json(&lora)?.action_horizon, 10);
    let e = Pi0Config::from_checkpoint_json(&serde_json::json!({"type": "pi05"})).unwrap_err();
    assert!(e.contains("pi05"), "{e}");
    let e = Pi0Config::from_checkpoint_json(&serde_json::json!({"paligemma_variant": "gemma_7b"})).unwrap_err();
    assert!(e.contains("gemma_7b"), "{e}");
    let e = Pi0Config::from_checkpoint_json(&serde_json::json!({"chunk_size": "fifty"})).unwrap_err();
    assert!(e.contains("chunk_size"), "{e}");
    // robofft's config.json is a plain lerobot PI0Config (draccus rejects unknown keys) for every size; a
    // non-standard architecture goes to robofft_architecture.json beside it. Older files kept it inside.
    let tiny_json = tiny().to_checkpoint_json(5);
    assert!(tiny_json.get(robofft_model::config::ARCH_KEY).is_none());
    assert_eq!(tiny_json["image_resolution"], serde_json::json!([56, 56]));
    assert_eq!(tiny_json["input_features"]["observation.state"]["shape"], serde_json::json!([8]));
    assert_eq!(tiny_json["output_features"]["action"]["shape"], serde_json::json!([8]));
    assert!(tiny().architecture_json().is_some() && Pi0Config::pi0().architecture_json().is_none());
    let mut old_style = tiny_json.clone();
    old_style[robofft_model::config::ARCH_KEY] = tiny().architecture_json().unwrap();
    assert_eq!(Pi0Config::from_checkpoint_json(&old_style)?, tiny());
    // Architecture errors name the field.
    let mut bad = tiny();
    bad.action_expert.num_heads = 4;
    assert!(bad.validate().unwrap_err().contains("num_heads"));
    let dir = tempfile::tempdir()?;
    let p = dir.path().join("arch.json");
    std::fs::write(&p, r#"{"vision": {}, "bogus": 1}"#)?;
    let e = Pi0Config::from_arch_file(&p).unwrap_err().to_string();
    assert!(e.contains("arch.json"), "{e}");
    Ok(())
}

#[test]
fn init_writes_a_checkpoint_that_loads_back() -> R<()> {
    let dir = tempfile::tempdir()?;
    init_checkpoint(dir.path(), &tiny(), 0, Layout::Lerobot)?;
    let ck = Checkpoint::open(dir.path())?;
    assert_eq!(ck.config, tiny());
    assert!(ck.tokenizer_path.is_some());
    let (_, stats) = ck.norm_stats.as_ref().expect("norm stats");
    assert_eq!(stats, &NormStats::neutral(8, 8));
    let (m, params, loaded) = ck.load_model(&dev())?;
    assert_eq!(loaded.layout, Layout::Lerobot);
    let again = random_weights(&tiny(), 0, &dev())?;
    for (k, t) in params.tensors() {
        assert_eq!(bits(t), bits(&again[k]), "{k}");
    }
    assert_eq!(m.cfg, tiny());
    // Missing config.json is named.
    std::fs::remove_file(dir.path().join("config.json"))?;
    let e = Checkpoint::open(dir.path()).err().expect("must fail").to_string();
    assert!(e.contains("config.json"), "{e}");
    Ok(())
}

// ---------------------------------------------------------------- inputs and outputs

#[test]
fn tokenizer_follows_openpi_rules() -> R<()> {
    let dir = tempfile::tempdir()?;
    let p = dir.path().join("tokenizer.json");
    std::fs::write(&p, serde_json::to_vec(&tiny_tokenizer_json(1024)?)?)?;
    let tok = PromptTokenizer::from_file(&p)?;
    let (ids, mask, truncated) = tok.encode("  pick_up the red bowl\n", 16)?;
    let (ids2, _, _) = tok.encode("pick up the red bowl", 16)?;
    assert_eq!(ids, ids2, "cleaning: strip, _ → space, newline → space");
    assert_eq!(ids[0], 2, "BOS first");
    let n = mask.iter().filter(|&&m| m).count();
    assert_eq!(n, 1 + 5 + 1, "bos + one piece per known word + newline: {ids:?}");
    assert_eq!(ids[n - 1], 4, "the prompt ends with the newline token");
    assert!(ids[n..].iter().all(|&i| i == 0) && mask[..n].iter().all(|&m| m) && !truncated);
    let (ids, mask, truncated) = tok.encode("pick up the red bowl and place it on the plate next to the black mug", 8)?;
    assert!(truncated && ids.len() == 8 && mask.iter().all(|&m| m));
    // Unknown characters fall back to bytes instead of <unk>.
    let (ids, _, _) = tok.encode("é", 8)?;
    assert!(!ids.contains(&3), "{ids:?}");
    Ok(())
}

#[test]
fn image_preprocessing() -> R<()> {
    let img = RgbImage::new(2, 2, vec![0, 0, 0, 10, 10, 10, 20, 20, 20, 30, 30, 30])?;
    assert_eq!(img.rotate_180().data, vec![30, 30, 30, 20, 20, 20, 10, 10, 10, 0, 0, 0]);
    assert!(RgbImage::new(2, 2, vec![0; 5]).is_err());
    // Aspect ratio kept, zero padding split evenly: a 4×8 image into 8×8 fills rows 2..6.
    let wide = RgbImage::new(4, 8, vec![200; 4 * 8 * 3])?;
    let out = resize_with_pad(&wide, 8, 8);
    for y in 0..8 {
        let row = &out.data[y * 24..(y + 1) * 24];
        let filled = (2..6).contains(&y);
        assert!(row.iter().all(|&v| v == if filled { 200 } else { 0 }), "row {y}: {row:?}");
    }
    // A constant image stays constant through downscaling (weights are normalised).
    let flat = RgbImage::new(256, 256, vec![77; 256 * 256 * 3])?;
    assert!(resize_with_pad(&flat, 224, 224).data.iter().all(|&v| v == 77));
    let x = to_model_input(&RgbImage::new(1, 1, vec![0, 255, 51])?, 1);
    assert_eq!(x, vec![-1.0, 1.0, 51.0 / 255.0 * 2.0 - 1.0]);
    Ok(())
}

#[test]
fn norm_stats_and_absolute_actions() -> R<()> {
    let s = Stats { mean: vec![1.0, -2.0], std: vec![2.0, 0.5], q01: None, q99: None };
    let z = s.normalize_padded(&[3.0, -1.0], 4)?;
    assert!((z[0] - 2.0 / (2.0 + 1e-6)).abs() < 1e-6 && (z[1] - 1.0 / (0.5 + 1e-6)).abs() < 1e-6 && z[2] == 0.0 && z[3] == 0.0);
    let back = s.unnormalize(&z[..2]);
    assert!((back[0] - 3.0).abs() < 1e-5 && (back[1] + 1.0).abs() < 1e-5);
    let mut actions = vec![0.1, 0.2, 0.5, 1.0, 1.0, 1.0];
    delta_to_absolute(&mut actions, 3, &[10.0, 20.0, 30.0], &[true, true, false]);
    assert_eq!(actions, vec![10.1, 20.2, 0.5, 11.0, 21.0, 1.0]);
    let dir = tempfile::tempdir()?;
    let p = dir.path().join("norm_stats.json");
    let ns = NormStats { state: s.clone(), actions: Stats::neutral(7) };
    ns.to_openpi_json(&p)?;
    assert_eq!(NormStats::from_openpi_json(&p)?, ns);
    std::fs::write(&p, r#"{"norm_stats": {"state": {"mean": [0, 1], "std": [1]}, "actions": {"mean": [], "std": []}}}"#)?;
    assert!(NormStats::from_openpi_json(&p).unwrap_err().to_string().contains("state"));
    // lerobot normaliser file.
    let lp = dir.path().join("policy_preprocessor_step_3_normalizer_processor.safetensors");
    let mut m = HashMap::new();
    m.insert("observation.state.mean".to_string(), Tensor::new(&[1f32, 2.0], &dev())?);
    m.insert("observation.state.std".to_string(), Tensor::new(&[3f32, 4.0], &dev())?);
    m.insert("action.mean".to_string(), Tensor::new(&[5f32], &dev())?);
    m.insert("action.std".to_string(), Tensor::new(&[6f32], &dev())?);
    candle_core::safetensors::save(&m, &lp)?;
    let l = NormStats::from_lerobot_safetensors(&lp)?;
    assert_eq!((l.state.mean.clone(), l.actions.std.clone()), (vec![1.0, 2.0], vec![6.0]));
    Ok(())
}

// ---------------------------------------------------------------- samplers and loss

#[test]
fn samplers_follow_the_time_grid_and_replay_from_a_seed() -> R<()> {
    let g = time_grid(10);
    assert_eq!(g.len(), 10);
    assert_eq!(g[0], 1.0);
    assert!((g[9] - 0.1).abs() < 1e-6);
    assert_eq!(time_grid(4).len(), 4);
    let cfg = tiny();
    let (m, _) = model(&cfg, 15)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(16);
    let obs = observation(&cfg, &mut rng)?;
    let noise = gaussian(&mut rng, &[2, cfg.action_horizon, cfg.action_dim], &dev())?;
    let ode = sample_actions(&m, &obs, &noise, Sampler::Ode { steps: 10 }, &mut rng)?;
    assert_eq!(ode.chain.len(), 11);
    assert!(ode.step_noise.is_empty());
    // Each Euler step is x − δ·v(x, t), with v from the uncached forward.
    let v0 = m.velocity_joint(&obs, &noise, &[1.0, 1.0])?.velocity;
    assert!(max_abs_diff(&ode.chain[1], &(&noise - (v0 * 0.1)?)?)? < 1e-5);
    let sde0 = sample_actions(&m, &obs, &noise, Sampler::Sde { steps: 10, eta: 0.0 }, &mut rng)?;
    assert!(max_abs_diff(&sde0.actions, &ode.actions)? < 1e-6, "η = 0 is the ODE");
    let run = |seed| -> R<Tensor> {
        let mut r = rand::rngs::StdRng::seed_from_u64(seed);
        Ok(sample_actions(&m, &obs, &noise, Sampler::Sde { steps: 4, eta: 0.5 }, &mut r)?.actions)
    };
    assert_eq!(bits(&run(1)?), bits(&run(1)?), "same seed, same chain");
    assert!(max_abs_diff(&run(1)?, &run(2)?)? > 1e-3, "another seed explores");
    // SDE step: x_{k+1} = x_k − δ v + η √δ ε, with the recorded ε.
    let mut r = rand::rngs::StdRng::seed_from_u64(3);
    let s = sample_actions(&m, &obs, &noise, Sampler::Sde { steps: 4, eta: 0.5 }, &mut r)?;
    let cache = m.prefix_cache(&obs)?;
    let v = m.velocity(&cache, &obs.state, &s.chain[1], &[0.75, 0.75])?.velocity;
    let expect = ((&s.chain[1] - (v * 0.25)?)? + (&s.step_noise[1] * (0.5 * 0.5))?)?;
    assert!(max_abs_diff(&s.chain[2], &expect)? < 1e-5);
    Ok(())
}

#[test]
fn flow_matching_loss_matches_its_definition() -> R<()> {
    let cfg = tiny();
    let (m, _) = model(&cfg, 17)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(18);
    let obs = observation(&cfg, &mut rng)?;
    let (h, a) = (cfg.action_horizon, cfg.action_dim);
    let actions = gaussian(&mut rng, &[2, h, a], &dev())?;
    let n = 3;
    let t: Vec<f32> = (0..2 * n).map(|_| rng.random::<f32>()).collect();
    let noise = gaussian(&mut rng, &[2 * n, h, a], &dev())?;
    let cache = m.prefix_cache(&obs)?;
    // Mask: the first 2 steps × 7 real action dims, as an executed LIBERO chunk would be.
    let mut mv = vec![0f32; h * a];
    for s in 0..2 {
        for d in 0..7 {
            mv[s * a + d] = 1.0;
        }
    }
    let mask = Tensor::from_vec(mv, (h, a), &dev())?;
    let loss = flow_matching_loss(&m, &cache, &obs.state, &actions, &t, &noise, Some(&mask))?;
    let a0 = repeat_rows(&actions, n)?;
    let rep = obs.repeat_rows(n)?;
    for (r, &tr) in t.iter().enumerate().take(2 * n) {
        let tr = tr as f64;
        let x_t = ((noise.narrow(0, r, 1)? * tr)? + (a0.narrow(0, r, 1)? * (1.0 - tr))?)?;
        let row = rep.rows(r, 1)?;
        let v = m.velocity_joint(&row, &x_t, &[tr as f32])?.velocity;
        let u = (noise.narrow(0, r, 1)? - a0.narrow(0, r, 1)?)?;
        let e = (v - u)?.sqr()?;
        assert!(max_abs_diff(&e, &loss.per_element.narrow(0, r, 1)?)? < 1e-4);
        let masked = (e.squeeze(0)? * &mask)?.sum_all()?.to_scalar::<f32>()? / 14.0;
        let got = loss.per_sample.get(r)?.to_scalar::<f32>()?;
        assert!((masked - got).abs() < 1e-4 * masked.max(1.0), "row {r}: {masked} vs {got}");
    }
    let bad = flow_matching_loss(&m, &cache, &obs.state, &actions, &t[..5], &noise, None);
    assert!(matches!(bad, Err(Error::Input(_))));
    Ok(())
}

#[test]
fn observation_shape_errors_name_the_field() -> R<()> {
    let cfg = tiny();
    let (m, _) = model(&cfg, 19)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(20);
    let mut obs = observation(&cfg, &mut rng)?;
    obs.state = Tensor::zeros((2, 5), DType::F32, &dev())?;
    let e = m.prefix_cache(&obs).unwrap_err().to_string();
    assert!(e.contains("`state`") && e.contains("[2, 5]") && e.contains("[2, 8]"), "{e}");
    Ok(())
}

/// The tensor table is derived from the constructors; these counts pin it from outside: the real π0 is the
/// 776 tensors and 3 238 048 528 parameters that lerobot's `PI0Policy` loads strictly (`scripts/bench_lerobot.sh
/// pi0` loads robofft's random π0 into it), and the table equalled the hand-written one it replaced for the
/// tiny, mid and π0 presets.
#[test]
fn the_tensor_table_has_the_real_pi0_counts() -> R<()> {
    for (name, tensors, params) in [("tiny", 88, 225_352usize), ("mid", 776, 50_928_190), ("pi0", 776, 3_238_048_528)] {
        let table = expected_tensors(&Pi0Config::preset(name).unwrap())?;
        let n: usize = table.values().map(|s| s.iter().product::<usize>()).sum();
        assert_eq!((table.len(), n), (tensors, params), "{name}");
    }
    Ok(())
}
