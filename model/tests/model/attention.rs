use super::common::*;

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

#[test]
fn cached_velocity_equals_joint_forward() -> R<()> {
    for cfg in variants() {
        cached_velocity_equals_joint_forward_for(&cfg)?;
    }
    Ok(())
}

fn cached_velocity_equals_joint_forward_for(cfg: &Pi0Config) -> R<()> {
    let cfg = cfg.clone();
    let (m, _) = model(&cfg, 1)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let obs = observation(&cfg, &mut rng)?;
    let x_t = gaussian(&mut rng, &[2, cfg.action_horizon, cfg.action_dim], &dev())?;
    let t = [0.7f32, 0.2];
    let joint = m.velocity_joint(&obs, &x_t, &t)?.velocity;
    let cache = m.prefix_cache(&obs)?;
    let cached = m.velocity(&cache, &obs.state, &x_t, &t)?.velocity;
    let d = max_abs_diff(&joint, &cached)?;
    assert!(d < 1e-5, "{}: cached vs joint velocity differ by {d}", cfg.variant_name());
    let scale = joint.abs()?.mean_all()?.to_scalar::<f32>()?;
    assert!(scale > 0.1, "{}: velocity is degenerate (mean |v| = {scale})", cfg.variant_name());
    // Flow time reaches the velocity (π0 through the action tokens, π0.5 through adaRMSNorm).
    let other_t = m.velocity(&cache, &obs.state, &x_t, &[0.3, 0.9])?.velocity;
    assert!(max_abs_diff(&other_t, &cached)? > 1e-3, "{}: velocity ignores t", cfg.variant_name());
    // π0 reads the continuous state; π0.5 never does (its state, if any, is in the prompt).
    let other_state = (&obs.state + 1.0)?;
    let moved = max_abs_diff(&m.velocity(&cache, &other_state, &x_t, &t)?.velocity, &cached)?;
    assert_eq!(moved > 1e-3, !cfg.pi05, "{}: state changed the velocity by {moved}", cfg.variant_name());
    Ok(())
}

#[test]
fn n_suffix_rows_per_cached_prefix_equal_repeated_observations() -> R<()> {
    for cfg in variants() {
        n_suffix_rows_for(&cfg)?;
    }
    Ok(())
}

fn n_suffix_rows_for(cfg: &Pi0Config) -> R<()> {
    let (m, _) = model(cfg, 2)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(4);
    let obs = observation(cfg, &mut rng)?;
    let n = 3;
    let x_t = gaussian(&mut rng, &[2 * n, cfg.action_horizon, cfg.action_dim], &dev())?;
    let t: Vec<f32> = (0..2 * n).map(|i| 0.1 + 0.15 * i as f32).collect();
    let cache = m.prefix_cache(&obs)?;
    assert_eq!(cache.batch(), 2);
    let fast = m.velocity(&cache, &obs.state, &x_t, &t)?.velocity;
    let rep = obs.repeat_rows(n)?;
    let joint = m.velocity_joint(&rep, &x_t, &t)?.velocity;
    let d = max_abs_diff(&fast, &joint)?;
    assert!(d < 1e-5, "{}: N rows per prefix vs repeated joint: {d}", cfg.variant_name());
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
    for cfg in variants() {
        dropping_a_masked_camera_for(&cfg)?;
    }
    Ok(())
}

fn dropping_a_masked_camera_for(cfg: &Pi0Config) -> R<()> {
    let cfg = cfg.clone();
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
