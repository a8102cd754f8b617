//! Carrying a policy's weights into another architecture (`LoadedPolicy::transplant`, what `robofft pretrain
//! --init … --preset/--expert-width` starts from): the vision tower and prefix Gemma travel bit for bit, a
//! resized action expert starts fresh at its new shapes, and a different VLM is refused by name.

use candle_core::Device;
use robofft_model::host::to_vec1;
use robofft_policy::loaded_policy::LoadedPolicy;
use std::path::Path;

const ARENA_BC: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../checkpoints/arena_bc");

fn flat(t: &candle_core::Tensor) -> Vec<f32> {
    to_vec1::<f32>(&t.flatten_all().unwrap()).unwrap()
}

#[test]
fn a_wider_action_expert_keeps_the_vlm_and_starts_fresh() {
    let dev = Device::Cpu;
    let src = LoadedPolicy::from_dir(Path::new(ARENA_BC), &dev).unwrap();
    let old = src.params.tensors().clone();
    let mut cfg = src.pi0_cfg().unwrap().clone();
    (cfg.action_expert.width, cfg.action_expert.mlp_dim) = (64, 128);
    let norm = src.io.norm.clone();
    let (wide, kept, fresh) = src.transplant(cfg.clone(), norm, 7, &dev).unwrap();
    assert_eq!(wide.pi0_cfg().unwrap(), &cfg);
    let new = wide.params.tensors();
    assert_eq!(kept + fresh, new.len());
    let expert_side = |n: &str| n.contains("gemma_expert") || n.contains("action_") || n.contains("state_proj");
    let (mut vlm, mut resized) = (0, 0);
    for (name, t) in new {
        let o = &old[name];
        if o.dims() == t.dims() {
            assert_eq!(flat(o), flat(t), "{name}: a tensor of unchanged shape is carried over bit for bit");
            // (An expert-side tensor whose shape holds no width, like action_out_proj.bias, is kept too.)
            vlm += usize::from(!expert_side(name));
        } else {
            assert!(expert_side(name), "{name} {:?} → {:?}: only the expert side is resized", o.dims(), t.dims());
            resized += 1;
        }
    }
    let vision = new.keys().filter(|n| n.contains("vision_tower")).count();
    let language = new.keys().filter(|n| n.contains("language_model")).count();
    assert!(vision > 0 && language > 0 && vision + language < vlm, "vision {vision}, language {language}, VLM kept {vlm}");
    assert_eq!(vlm, new.keys().filter(|n| !expert_side(n)).count(), "every VLM tensor is kept");
    assert!(resized > 0 && fresh == resized, "fresh {fresh}, resized {resized}");
    assert!(wide.source.contains(&format!("{kept} tensors kept, {fresh} fresh")), "{}", wide.source);

    // The prefix Gemma is what the experts share; changing it is refused with what can change.
    let src = LoadedPolicy::from_dir(Path::new(ARENA_BC), &dev).unwrap();
    let mut other = src.pi0_cfg().unwrap().clone();
    other.paligemma.width = 128;
    let norm = src.io.norm.clone();
    let e = match src.transplant(other, norm, 7, &dev) {
        Ok(_) => panic!("a wider prefix Gemma was accepted"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("cannot carry") && e.contains("action experts of another width"), "{e}");
}

/// openpi's JAX→PyTorch converter (what RLinf's SFT checkpoints come from) writes no `pi05` flag and no
/// `robofft_io.json`, with the norm stats under `physical-intelligence/libero`: the policy follows
/// `pi05_libero`'s conventions (quantile norm, absolute actions) for π0.5, `pi0_libero`'s delta actions for
/// π0, and its report says how the architecture was read (the model's test checks the architecture itself).
#[test]
fn an_openpi_converted_libero_checkpoint_gets_openpi_s_conventions() {
    use robofft_model::norm_stats::NormMode;
    use robofft_model::weights::Layout;
    use robofft_model::Pi0Config;
    use robofft_policy::conventions::libero_delta_mask;
    let root = robofft_policy::scratch::temp_dir("test-openpi-conventions").unwrap();
    let convert_like_openpi = |d: &Path, cfg: &Pi0Config| {
        robofft_model::init::init_checkpoint(d, cfg, 2, Layout::OpenpiConverted, false).unwrap();
        let openpi = serde_json::json!({"action_dim": 8, "action_horizon": 5, "paligemma_variant": "gemma_2b", "action_expert_variant": "gemma_300m", "precision": "float32"});
        std::fs::write(d.join("config.json"), openpi.to_string()).unwrap();
        let arch_path = d.join(robofft_model::config::ARCH_FILE);
        let mut arch: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&arch_path).unwrap()).unwrap();
        arch.as_object_mut().unwrap().retain(|k, _| k != "pi05" && k != "discrete_state_input");
        std::fs::write(&arch_path, arch.to_string()).unwrap();
        assert!(!d.join(robofft_policy::conventions::IO_FILE).exists());
        let libero = d.join("assets/physical-intelligence/libero");
        std::fs::create_dir_all(&libero).unwrap();
        std::fs::rename(d.join("assets/robofft/random/norm_stats.json"), libero.join("norm_stats.json")).unwrap();
    };
    let d05 = root.join("pi05");
    convert_like_openpi(&d05, &Pi0Config::tiny_pi05());
    let b = robofft_policy::Bundle::open(&d05).unwrap();
    assert!(b.checkpoint.config.pi05 && !b.checkpoint.config.discrete_state_input, "{:?}", b.checkpoint.config);
    let io = &b.conventions;
    assert_eq!((io.normalization, io.delta_action_mask.clone()), (NormMode::Quantile, vec![]));
    assert!(io.why.contains("π0.5 from the weights") && io.why.contains("pi05_libero"), "{}", io.why);
    // The loaded policy applies them and reports them.
    let p = LoadedPolicy::from_dir(&d05, &Device::Cpu).unwrap();
    assert_eq!((p.io.norm_mode, p.io.delta_action_mask.clone()), (NormMode::Quantile, vec![]));
    assert!(p.io_report.contains(&io.why), "{}", p.io_report);
    let d0 = root.join("pi0");
    convert_like_openpi(&d0, &Pi0Config::tiny());
    let io0 = robofft_policy::Bundle::open(&d0).unwrap().conventions;
    assert_eq!((io0.normalization, io0.delta_action_mask.clone()), (NormMode::Zscore, libero_delta_mask()));
    assert!(io0.why.contains("pi0_libero") && !io0.why.contains("from the weights"), "{}", io0.why);
    std::fs::remove_dir_all(&root).unwrap();
}
