use super::common::*;

#[test]
fn save_load_round_trip_is_bit_exact_in_every_layout() -> R<()> {
    for cfg in variants() {
        round_trip_for(&cfg)?;
    }
    Ok(())
}

fn round_trip_for(cfg: &Pi0Config) -> R<()> {
    let cfg = cfg.clone();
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
    for cfg in variants() {
        let all = random_weights(&cfg, 14, &dev())?;
        for name in expected_tensors(&cfg)?.keys() {
            let mut t = all.clone();
            t.remove(name);
            assert!(Pi0::new(&cfg, &Params::new(t), &dev()).is_err(), "{name} is never read by Pi0::new");
        }
    }
    Ok(())
}

/// The tensor table is derived from the constructors; these counts pin it from outside: the real π0 is the
/// 776 tensors and 3 238 048 528 parameters that lerobot's `PI0Policy` loads strictly (`scripts/bench_lerobot.sh
/// pi0` loads robofft's random π0 into it), and the table equalled the hand-written one it replaced for the
/// tiny, mid and π0 presets. π0.5 is π0 without `state_proj` and the action-time MLP, with the d×d time MLP and
/// a `Dense(d → 3d)` in place of each of the expert's 37 norm weights (d = 1024): 811 tensors, 3 353 433 872
/// parameters, what lerobot's `PI05Policy` loads strictly.
#[test]
fn the_tensor_table_has_the_real_pi0_counts() -> R<()> {
    for (name, tensors, params) in [("tiny", 88, 225_352usize), ("mid", 776, 50_928_190), ("pi0", 776, 3_238_048_528), ("pi05", 811, 3_353_433_872)] {
        let table = expected_tensors(&Pi0Config::preset(name).unwrap())?;
        let n: usize = table.values().map(|s| s.iter().product::<usize>()).sum();
        assert_eq!((table.len(), n), (tensors, params), "{name}");
    }
    Ok(())
}

#[test]
fn checkpoint_configs_map_to_the_real_sizes() -> R<()> {
    let openpi = serde_json::json!({"action_dim": 32, "action_horizon": 50, "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "precision": "bfloat16"});
    assert_eq!(Pi0Config::from_checkpoint_json(&openpi)?, Pi0Config::pi0());
    let lerobot = serde_json::json!({"type": "pi0", "chunk_size": 50, "n_action_steps": 50, "max_state_dim": 32, "max_action_dim": 32,
        "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "tokenizer_max_length": 48});
    assert_eq!(Pi0Config::from_checkpoint_json(&lerobot)?, Pi0Config::pi0());
    let lora = serde_json::json!({"paligemma_variant": "gemma_2b_lora", "action_expert_variant": "gemma_300m_lora", "action_horizon": 10});
    assert_eq!(Pi0Config::from_checkpoint_json(&lora)?.action_horizon, 10);
    // π0.5: openpi's `pi05: true` (discrete state by default, `pi05_libero` turns it off) and lerobot's
    // `type: pi05` (always the discrete state in the prompt).
    let openpi05 =
        serde_json::json!({"pi05": true, "action_dim": 32, "action_horizon": 50, "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m"});
    assert_eq!(Pi0Config::from_checkpoint_json(&openpi05)?, Pi0Config::pi05());
    let libero05 = serde_json::json!({"pi05": true, "action_horizon": 10, "discrete_state_input": false});
    let c = Pi0Config::from_checkpoint_json(&libero05)?;
    assert!(c.pi05 && !c.discrete_state_input && c.action_horizon == 10 && c.max_token_len == 200);
    let lerobot05 = serde_json::json!({"type": "pi05", "chunk_size": 50, "max_state_dim": 32, "max_action_dim": 32, "tokenizer_max_length": 200});
    assert_eq!(Pi0Config::from_checkpoint_json(&lerobot05)?, Pi0Config::pi05());
    assert!(Pi0Config::pi05().architecture_json().is_none() && Pi0Config::tiny_pi05().architecture_json().is_some());
    // A π0.5 without the discrete state cannot be said in lerobot's config: it needs the architecture file.
    let no_state = Pi0Config { discrete_state_input: false, ..Pi0Config::pi05() };
    assert!(no_state.architecture_json().is_some());
    assert_eq!(Pi0Config::pi05().to_checkpoint_json(10)["type"], "pi05");
    for (bad, says) in [
        (serde_json::json!({"type": "pi0_fast"}), "pi0_fast"),
        (serde_json::json!({"type": "pi0", "pi05": true}), "pi05"),
        (serde_json::json!({"pi05": "yes"}), "pi05"),
        (serde_json::json!({"discrete_state_input": true}), "discrete_state_input"),
    ] {
        let e = Pi0Config::from_checkpoint_json(&bad).unwrap_err();
        assert!(e.contains(says), "{bad}: {e}");
    }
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
    init_checkpoint(dir.path(), &tiny(), 0, Layout::Lerobot, false)?;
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

/// openpi's JAX→PyTorch converter (what RLinf's π0.5 SFT checkpoints come from) writes a config.json with no
/// `pi05` flag and the norm stats under `physical-intelligence/libero`: the weights' adaRMSNorm names say
/// π0.5, and the LIBERO asset says `pi05_libero`'s architecture (no discrete state). Its I/O conventions (no
/// delta actions, quantile norm) are the policy crate's: `rl/tests/rl/loaded_policy.rs`.
#[test]
fn an_openpi_converted_pi05_is_recognised_from_its_weights() -> R<()> {
    let dir = tempfile::tempdir()?;
    let d = dir.path();
    let cfg = Pi0Config::tiny_pi05();
    init_checkpoint(d, &cfg, 2, Layout::OpenpiConverted, false)?;
    // As the converter leaves it: its own config.json, an architecture file from before π0.5 (the tiny sizes
    // need one), the asset where openpi's LIBERO configs put the stats, no robofft_io.json (the model's
    // `init_checkpoint` writes none).
    let openpi = serde_json::json!({"action_dim": 8, "action_horizon": 5, "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "precision": "float32"});
    std::fs::write(d.join("config.json"), openpi.to_string())?;
    let arch_path = d.join(robofft_model::config::ARCH_FILE);
    let mut arch: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&arch_path)?)?;
    arch.as_object_mut().unwrap().retain(|k, _| k != "pi05" && k != "discrete_state_input");
    std::fs::write(&arch_path, arch.to_string())?;
    assert!(!d.join("robofft_io.json").exists());
    let libero = d.join("assets/physical-intelligence/libero");
    std::fs::create_dir_all(&libero)?;
    std::fs::rename(d.join("assets/robofft/random/norm_stats.json"), libero.join("norm_stats.json"))?;
    let ck = Checkpoint::open(d)?;
    assert!(ck.config.pi05 && !ck.config.discrete_state_input, "{:?}", ck.config);
    let why = ck.detected.clone().unwrap_or_default();
    assert!(why.contains("π0.5 from the weights") && why.contains("pi05_libero"), "{why}");
    ck.load_model(&dev())?;
    // A π0 converted the same way stays π0 (with openpi's pi0_libero delta actions).
    let d0 = dir.path().join("pi0");
    init_checkpoint(&d0, &tiny(), 2, Layout::OpenpiConverted, false)?;
    let ck0 = Checkpoint::open(&d0)?;
    assert!(!ck0.config.pi05 && ck0.detected.is_none());
    // A config that says π0 over π0.5 weights: the error says which the file holds.
    let mut lie = arch.clone();
    lie["pi05"] = serde_json::Value::Bool(false);
    std::fs::write(&arch_path, lie.to_string())?;
    let e = Checkpoint::open(d)?.load_model(&dev()).err().expect("must fail").to_string();
    assert!(e.contains("holds π0.5 weights") && e.contains("describes π0"), "{e}");
    Ok(())
}

/// A run checkpoint holds only what changed (`trained.safetensors` + `base_weights.json`): it loads as the
/// base with those tensors in place; a changed or missing base is refused, naming the file. Merging streams
/// the base from its mapping and writes exactly the bytes a save of the merged tensors in memory writes.
#[test]
fn delta_checkpoints_load_over_their_base_and_merge_to_the_same_bytes() -> R<()> {
    use robofft_model::checkpoint::{write_checkpoint_dir, CheckpointFiles, WeightsOut};
    use robofft_model::delta::BaseRef;
    for cfg in variants() {
        let dir = tempfile::tempdir()?;
        let base_dir = dir.path().join("base");
        init_checkpoint(&base_dir, &cfg, 3, Layout::Lerobot, false)?;
        let base_file = base_dir.join("model.safetensors");
        let base = BaseRef::of(&base_file)?;
        let full = weights::load(&base_file, &cfg, &dev())?.tensors;
        // "Trained": the action expert's tensors, changed.
        let mut trained = HashMap::new();
        for (k, t) in full.iter().filter(|(k, _)| is_action_expert_param(k)) {
            trained.insert(k.clone(), (t + 0.25)?);
        }
        let norm = NormStats::neutral(cfg.state_dim, cfg.action_dim);
        let files = |weights| CheckpointFiles {
            config: &cfg,
            weights,
            layout: Layout::OpenpiConverted,
            dtype: DType::F32,
            tokenizer: None,
            conventions: None,
            norm_stats: Some(&norm),
            asset_id: "robofft",
            n_action_steps: 5,
        };
        let delta = dir.path().join("delta");
        write_checkpoint_dir(&delta, &files(WeightsOut::Delta { base: &base, trained: &trained, lora: None }), false)?;
        assert!(!delta.join("model.safetensors").exists());
        let ck = Checkpoint::open(&delta)?;
        let loaded = ck.load_weights(&dev())?;
        assert_eq!(loaded.overlaid.len(), trained.len());
        let mut merged = full.clone();
        merged.extend(trained.clone());
        for (k, t) in &merged {
            assert_eq!(bits(t), bits(&loaded.tensors[k]), "{k}");
        }
        // Streamed merge == in-memory save, byte for byte, in both layouts and in bf16.
        for (layout, dtype) in [(Layout::Lerobot, DType::F32), (Layout::OpenpiConverted, DType::BF16)] {
            let (a, b) = (dir.path().join("a.safetensors"), dir.path().join("b.safetensors"));
            weights::save_merged(&base_file, &cfg, &trained, None, &a, layout, dtype)?;
            weights::save(&merged, &b, layout, dtype)?;
            assert!(std::fs::read(&a)? == std::fs::read(&b)?, "{} {dtype:?}", layout.name());
        }
        // A bf16 base streamed into f32: the same values widened.
        let bf = dir.path().join("bf16.safetensors");
        weights::save(&full, &bf, Layout::Lerobot, DType::BF16)?;
        let (a, b) = (dir.path().join("a32.safetensors"), dir.path().join("b32.safetensors"));
        weights::save_merged(&bf, &cfg, &HashMap::new(), None, &a, Layout::Lerobot, DType::F32)?;
        weights::save(&weights::load(&bf, &cfg, &dev())?.tensors, &b, Layout::Lerobot, DType::F32)?;
        assert!(std::fs::read(&a)? == std::fs::read(&b)?);

        // The base edited after the checkpoint: refused with both hashes; missing: named.
        let bytes = std::fs::read(&base_file)?;
        let mut edited = bytes.clone();
        let n = edited.len();
        edited[n - 1] ^= 1;
        std::fs::write(&base_file, &edited)?;
        let e = Checkpoint::open(&delta)?.load_weights(&dev()).err().expect("a changed base must be refused").to_string();
        assert!(e.contains("changed since this checkpoint was written") && e.contains(&base.blake3[..16]), "{e}");
        std::fs::remove_file(&base_file)?;
        let e = Checkpoint::open(&delta).err().expect("a missing base must be refused").to_string();
        assert!(e.contains("are missing") && e.contains("base/model.safetensors"), "{e}");
        std::fs::write(&base_file, &bytes)?;
        assert!(Checkpoint::open(&delta)?.load_weights(&dev()).is_ok());
        // A trained tensor the architecture does not have.
        let mut stray = trained.clone();
        stray.insert("no.such.weight".into(), Tensor::zeros(3, DType::F32, &dev())?);
        write_checkpoint_dir(&delta, &files(WeightsOut::Delta { base: &base, trained: &stray, lora: None }), true)?;
        let e = Checkpoint::open(&delta)?.load_weights(&dev()).err().expect("stray tensor").to_string();
        assert!(e.contains("`no.such.weight` is not a tensor of this architecture"), "{e}");
    }
    Ok(())
}
