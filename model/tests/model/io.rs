use super::common::*;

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
    let s = Stats { mean: vec![1.0, -2.0], std: vec![2.0, 0.5], q01: None, q99: None, min: None, max: None };
    let z = s.normalize_padded(&[3.0, -1.0], 4, NormMode::Zscore)?;
    assert!((z[0] - 2.0 / (2.0 + 1e-6)).abs() < 1e-6 && (z[1] - 1.0 / (0.5 + 1e-6)).abs() < 1e-6 && z[2] == 0.0 && z[3] == 0.0);
    let back = s.unnormalize(&z[..2], NormMode::Zscore)?;
    assert!((back[0] - 3.0).abs() < 1e-5 && (back[1] + 1.0).abs() < 1e-5);
    // openpi's rules: stats longer than the value are cut to it (32-wide stats of an 8-D LIBERO state)…
    let wide =
        Stats { mean: (0..32).map(|i| i as f32).collect(), std: vec![2.0; 32], q01: Some(vec![-4.0; 32]), q99: Some(vec![4.0; 32]), min: None, max: None };
    let z = wide.normalize_padded(&[1.0; 8], 32, NormMode::Zscore)?;
    assert_eq!(z.len(), 32);
    for (i, v) in z.iter().enumerate() {
        let want = if i < 8 { (1.0 - i as f32) / (2.0 + 1e-6) } else { 0.0 };
        assert!((v - want).abs() < 1e-6, "dim {i}: {v} vs {want}");
    }
    // … and a value wider than the stats unnormalises its extra dims as mean 0 / std 1 (z-score) or
    // unchanged (quantile).
    let narrow = Stats { mean: vec![1.0; 2], std: vec![3.0; 2], q01: Some(vec![0.0; 2]), q99: Some(vec![10.0; 2]), min: None, max: None };
    let u = narrow.unnormalize(&[1.0, -1.0, 0.5, 2.0], NormMode::Zscore)?;
    let (x, y) = (1.0f32, -1.0f32);
    assert_eq!(u, vec![x * (3.0 + 1e-6) + 1.0, y * (3.0 + 1e-6) + 1.0, 0.5 * (1.0 + 1e-6), 2.0 * (1.0 + 1e-6)]);
    let q = narrow.normalize(&[5.0, 0.0], NormMode::Quantile)?;
    assert!((q[0] - (5.0 / (10.0 + 1e-6) * 2.0 - 1.0)).abs() < 1e-6 && (q[1] + 1.0).abs() < 1e-6);
    let u = narrow.unnormalize(&[q[0], q[1], 0.25], NormMode::Quantile)?;
    assert!((u[0] - 5.0).abs() < 1e-5 && u[1].abs() < 1e-5 && u[2] == 0.25, "{u:?}");
    // Too-narrow stats and missing quantiles are errors that say what to do.
    let e = narrow.normalize(&[0.0; 3], NormMode::Zscore).unwrap_err().to_string();
    assert!(e.contains("3 dims does not fit norm stats of 2 dims"), "{e}");
    let e = s.normalize(&[0.0; 2], NormMode::Quantile).unwrap_err().to_string();
    assert!(e.contains("no q01/q99"), "{e}");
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

/// DPPO's min-max scaling (env/gym_utils/wrapper/robomimic_lowdim.py): `2·((x − min)/(max − min + 1e-6) − 0.5)`
/// in, `(y + 1)/2·(max − min) + min` out; ranges started at 0 by the processing script; a zero-range dim → −1.
/// Tolerance 1e-6: f32 rounding of values of order 1.
#[test]
fn min_max_normalisation_is_dppos() -> R<()> {
    let rows: Vec<&[f32]> = vec![&[0.5, -2.0, 3.0], &[1.5, -1.0, 3.0]];
    let s = Stats::min_max_of(&rows, 3);
    assert_eq!((s.min.clone().unwrap(), s.max.clone().unwrap()), (vec![0.0, -2.0, 0.0], vec![1.5, 0.0, 3.0]), "ranges always hold 0");
    let y = s.normalize(&[0.75, -1.0, 3.0], NormMode::MinMax)?;
    let want = [2.0 * (0.75 / (1.5 + 1e-6) - 0.5), 2.0 * (1.0 / (2.0 + 1e-6) - 0.5), 2.0 * (3.0 / (3.0 + 1e-6) - 0.5)];
    for (g, w) in y.iter().zip(want) {
        assert!((g - w).abs() < 1e-6, "{y:?} vs {want:?}");
    }
    let back = s.unnormalize(&[y[0], y[1], y[2], 0.3], NormMode::MinMax)?;
    assert!((back[0] - 0.75).abs() < 1e-5 && (back[1] + 1.0).abs() < 1e-5 && (back[2] - 3.0).abs() < 1e-5 && back[3] == 0.3, "{back:?}");
    let flat = Stats::min_max_of(&[&[0.0f32][..]], 1);
    assert_eq!(flat.normalize(&[0.0], NormMode::MinMax)?, vec![-1.0], "a zero-range dimension maps to −1");
    let e = Stats::neutral(3).normalize(&[0.0; 3], NormMode::MinMax).unwrap_err().to_string();
    assert!(e.contains("no min/max"), "{e}");
    // Checked like the other series, and carried through openpi's JSON.
    let bad = NormStats { state: Stats { min: Some(vec![2.0, -2.0, 0.0]), ..s.clone() }, actions: Stats::neutral(1) };
    let dir = tempfile::tempdir()?;
    let e = bad.to_openpi_json(&dir.path().join("n.json")).unwrap_err().to_string();
    assert!(e.contains("state.min[0] = 2 is above state.max[0] = 1.5"), "{e}");
    let good = NormStats { state: s, actions: Stats::neutral(1) };
    good.to_openpi_json(&dir.path().join("n.json"))?;
    assert_eq!(NormStats::from_openpi_json(&dir.path().join("n.json"))?, good);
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
