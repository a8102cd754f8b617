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
    let mut cfg = src.cfg().clone();
    (cfg.action_expert.width, cfg.action_expert.mlp_dim) = (64, 128);
    let norm = src.io.norm.clone();
    let (wide, kept, fresh) = src.transplant(cfg.clone(), norm, 7, &dev).unwrap();
    assert_eq!(wide.cfg(), &cfg);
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
    let mut other = src.cfg().clone();
    other.paligemma.width = 128;
    let norm = src.io.norm.clone();
    let e = match src.transplant(other, norm, 7, &dev) {
        Ok(_) => panic!("a wider prefix Gemma was accepted"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("cannot carry") && e.contains("action experts of another width"), "{e}");
}
