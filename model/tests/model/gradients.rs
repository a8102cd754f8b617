use super::common::*;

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
    for cfg in variants() {
        gradients_match_finite_differences_for(&cfg)?;
    }
    Ok(())
}

fn gradients_match_finite_differences_for(cfg: &Pi0Config) -> R<()> {
    let cfg = cfg.clone();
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
    let mut blocks = vec![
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
        "gemma_expert.model.layers.0.self_attn.q_proj.weight",
        "gemma_expert.model.layers.1.self_attn.k_proj.weight",
        "gemma_expert.model.layers.1.self_attn.v_proj.weight",
        "gemma_expert.model.layers.1.self_attn.o_proj.weight",
        "gemma_expert.model.layers.1.mlp.gate_proj.weight",
        "gemma_expert.model.layers.1.mlp.up_proj.weight",
        "gemma_expert.model.layers.1.mlp.down_proj.weight",
        "action_in_proj.bias",
        "action_out_proj.weight",
        "action_out_proj.bias",
    ];
    if cfg.pi05 {
        // adaRMSNorm's modulation (scale, shift and the residual gate) in every expert norm, and the time MLP.
        blocks.extend([
            "gemma_expert.model.layers.0.input_layernorm.dense.weight",
            "gemma_expert.model.layers.0.input_layernorm.dense.bias",
            "gemma_expert.model.layers.1.post_attention_layernorm.dense.weight",
            "gemma_expert.model.layers.1.post_attention_layernorm.dense.bias",
            "gemma_expert.model.norm.dense.weight",
            "gemma_expert.model.norm.dense.bias",
            "time_mlp_in.weight",
            "time_mlp_in.bias",
            "time_mlp_out.weight",
            "time_mlp_out.bias",
        ]);
    } else {
        blocks.extend([
            "gemma_expert.model.layers.0.input_layernorm.weight",
            "gemma_expert.model.layers.1.post_attention_layernorm.weight",
            "gemma_expert.model.norm.weight",
            "state_proj.weight",
            "action_time_mlp_in.weight",
            "action_time_mlp_out.weight",
        ]);
    }
    let mut checked = 0;
    for &suffix in &blocks {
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
    for cfg in variants() {
        frozen_prefix_gradients_for(&cfg)?;
    }
    Ok(())
}

fn frozen_prefix_gradients_for(cfg: &Pi0Config) -> R<()> {
    let cfg = cfg.clone();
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

/// LoRA (`lora.rs`): with `B = 0` an adapted model is its base exactly; with adapters trained away from zero,
/// the adapted forward equals the forward of the merged weights (`W + α/r · B A`), and the gradients of both
/// halves of an adapter in each expert, each target kind, match finite differences. The base stays frozen.
#[test]
fn lora_adapters_start_at_the_base_merge_exactly_and_have_finite_difference_gradients() -> R<()> {
    use robofft_model::lora;
    for cfg in variants() {
        let base = random_weights(&cfg, 7, &dev())?;
        let targets: Vec<(String, Vec<usize>)> =
            robofft_model::weights::expected_tensors(&cfg)?.into_iter().filter(|(n, _)| lora::gemma_linear(n).is_some()).collect();
        assert_eq!(targets.len(), 7 * (cfg.paligemma.depth + cfg.action_expert.depth), "seven linears per layer in both stacks");
        let (rank, alpha) = (4, 8.0);
        let mut rng = rand::rngs::StdRng::seed_from_u64(8);
        let obs = observation(&cfg, &mut rng)?;
        let actions = gaussian(&mut rng, &[2, cfg.action_horizon, cfg.action_dim], &dev())?;
        let t = vec![0.9f32, 0.3, 0.6, 0.05];
        let noise = gaussian(&mut rng, &[4, cfg.action_horizon, cfg.action_dim], &dev())?;
        let loss_of = |m: &Pi0| -> R<Tensor> {
            let cache = m.prefix_cache(&obs)?;
            Ok(flow_matching_loss(m, &cache, &obs.state, &actions, &t, &noise, None)?.per_sample.sum_all()?)
        };
        let scalar = |t: Tensor| -> R<f64> { Ok(t.to_dtype(DType::F64)?.to_scalar::<f64>()?) };
        let plain = scalar(loss_of(&Pi0::new(&cfg, &Params::new(base.clone()), &dev())?)?)?;

        // Fresh adapters (B = 0): the same loss to the last bit.
        let fresh = lora::init(&targets, rank, 3, &dev())?;
        let mut p = Params::new(base.clone());
        p.add_lora(fresh.clone(), alpha);
        assert_eq!(scalar(loss_of(&Pi0::new(&cfg, &p, &dev())?)?)?, plain, "{}: fresh adapters change the model", cfg.variant_name());

        // Adapters away from zero: B random as after training.
        let mut adapters = fresh;
        let mut b_names: Vec<String> = adapters.keys().filter(|n| n.ends_with(".lora_B")).cloned().collect();
        b_names.sort();
        for name in b_names {
            let dims = adapters[&name].dims().to_vec();
            adapters.insert(name, (gaussian(&mut rng, &dims, &dev())? * 0.3)?);
        }
        let mut p = Params::new(base.clone());
        p.add_lora(adapters.clone(), alpha);
        let vars = p.make_trainable(|n| lora::adapted_weight(n).is_some())?;
        assert_eq!(vars.len(), 2 * targets.len(), "only the adapters train");
        let m = Pi0::new(&cfg, &p, &dev())?;
        let adapted = scalar(loss_of(&m)?)?;
        assert!((adapted - plain).abs() > 1e-3 * plain.abs(), "{}: adapters with B ≠ 0 should move the loss", cfg.variant_name());
        let mut merged = base.clone();
        for (w, (a, b)) in lora::split(adapters.clone())?.1 {
            merged.insert(w.clone(), lora::merged(&base[&w], &a, &b, lora::scale(alpha, rank))?);
        }
        let merged_loss = scalar(loss_of(&Pi0::new(&cfg, &Params::new(merged), &dev())?)?)?;
        // f32: the low-rank path and the merged product round differently; relative 1e-5 of a loss of O(1).
        assert!((adapted - merged_loss).abs() <= 1e-5 * plain.abs().max(1.0), "{}: adapted {adapted} vs merged {merged_loss}", cfg.variant_name());

        let grads = loss_of(&m)?.backward()?;
        let eval = || -> R<f64> { scalar(loss_of(&m)?) };
        let probe = [
            "paligemma_with_expert.paligemma.model.language_model.layers.0.self_attn.q_proj",
            "paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.down_proj",
            "paligemma_with_expert.gemma_expert.model.layers.1.self_attn.v_proj",
            "paligemma_with_expert.gemma_expert.model.layers.0.self_attn.o_proj",
            "paligemma_with_expert.gemma_expert.model.layers.1.mlp.gate_proj",
            "paligemma_with_expert.gemma_expert.model.layers.0.mlp.up_proj",
        ];
        for path in probe {
            for half in ["lora_A", "lora_B"] {
                let name = format!("{path}.{half}");
                let (_, var) = vars.iter().find(|(n, _)| *n == name).unwrap_or_else(|| panic!("no adapter {name}"));
                let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient"));
                check_direction(var, g, &eval, &mut rng, &name)?;
            }
        }
    }
    Ok(())
}

/// The LoRA product's own backward (`lora::low_rank_linear`, the node that keeps only x, A and B) against the
/// plain composition of candle ops it replaces: the same forward to the bit, and the same gradients of x, A and
/// B up to f32 rounding (relative 1e-5 of the largest entry: the two sum the same products in another order),
/// with the base kept and multiplied in f32 and in bf16 (`bf16_compute`), and rows of several leading axes.
#[test]
fn lora_product_backward_matches_the_plain_composition() -> R<()> {
    use robofft_model::lora::low_rank_linear;
    let mut rng = rand::rngs::StdRng::seed_from_u64(21);
    let (rows, din, dout, r, scale) = (7, 12, 9, 3, 2.5);
    for bf16 in [false, true] {
        let w = gaussian(&mut rng, &[dout, din], &dev())?;
        let w = if bf16 { w.to_dtype(DType::BF16)? } else { w };
        let x = Var::from_tensor(&gaussian(&mut rng, &[rows, din], &dev())?)?;
        let a = Var::from_tensor(&gaussian(&mut rng, &[r, din], &dev())?)?;
        let b = Var::from_tensor(&(gaussian(&mut rng, &[dout, r], &dev())? * 0.5)?)?;
        let weights = gaussian(&mut rng, &[rows, dout], &dev())?;
        let plain = {
            let base = if bf16 { x.to_dtype(DType::BF16)?.matmul(&w.t()?)?.to_dtype(DType::F32)? } else { x.matmul(&w.t()?)? };
            (base + x.matmul(&a.t()?)?.matmul(&(b.as_tensor() * scale)?.t()?)?)?
        };
        let fused = low_rank_linear(x.as_tensor(), &w, a.as_tensor(), b.as_tensor(), scale, bf16)?;
        assert_eq!(fused.flatten_all()?.to_vec1::<f32>()?, plain.flatten_all()?.to_vec1::<f32>()?, "bf16 {bf16}: forward differs");
        let gp = (&plain * &weights)?.sum_all()?.backward()?;
        let gf = (&fused * &weights)?.sum_all()?.backward()?;
        for (name, v) in [("x", &x), ("A", &a), ("B", &b)] {
            let (p, f) = (gp.get(v.as_tensor()).expect("plain grad"), gf.get(v.as_tensor()).unwrap_or_else(|| panic!("{name}: no gradient")));
            let scale_of = p.abs()?.max_all()?.to_scalar::<f32>()?;
            let diff = (p - f)?.abs()?.max_all()?.to_scalar::<f32>()?;
            assert!(scale_of > 1e-3 && diff <= 1e-5 * scale_of, "bf16 {bf16}: ∂{name} differs by {diff} (largest entry {scale_of})");
        }
    }
    Ok(())
}
