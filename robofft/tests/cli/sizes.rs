//! Issue #22, classes 3–5 (sizes and numerics): in-range values that would exhaust the machine are refused
//! before any work with the setting, the estimate, the memory available and the largest value that fits;
//! shape arithmetic never wraps; non-positive architecture floats and non-finite outputs are errors; the
//! vocabulary and memory messages say what to do. Every child runs under a deadline: a hang is a failure.

use super::common::*;
use std::time::{Duration, Instant};

/// Runs robofft with `env` set, killing it after `secs` (a hang or an allocation spree fails the test).
fn robofft_within(args: &[&str], env: &[(&str, &str)], secs: u64) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_robofft"));
    cmd.args(args).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().expect("robofft runs");
    let deadline = Instant::now() + Duration::from_secs(secs);
    loop {
        if child.try_wait().expect("wait").is_some() {
            return child.wait_with_output().expect("output");
        }
        if Instant::now() > deadline {
            child.kill().expect("kill");
            let out = child.wait_with_output().expect("output");
            panic!("robofft {args:?} ran past {secs} s\n{}", String::from_utf8_lossy(&out.stderr));
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

const ARENA: &str = "name = \"t\"\n[policy]\ncheckpoint = \"builtin:tiny\"\n[env]\nkind = \"arena\"\n[rl]\npreset = \"arena_robofft\"\n";

/// `finetune` of the built-in arena run with `set`, under a 4 GiB budget; returns stderr (rc 1 asserted).
fn refused_run(set: &[&str]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("arena.toml");
    std::fs::write(&cfg, ARENA).unwrap();
    let run = dir.path().join("run");
    let mut args = vec!["finetune", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap()];
    for s in set {
        args.extend(["--set", s]);
    }
    let e = err_of(&robofft_within(&args, &[("ROBOFFT_MEMORY_GIB", "4")], 60));
    assert!(!run.exists(), "a refused run leaves no run directory");
    assert!(e.contains("4.0 GiB is available") && e.contains("needs about"), "{e}");
    e
}

#[test]
fn a_huge_critic_is_refused_with_the_widths_that_fit() {
    let e = refused_run(&["rl.critic.hidden=[65536,65536]"]);
    assert!(e.contains("rl.critic.hidden = [65536, 65536]") && e.contains("the largest widths that fit"), "{e}");
}

#[test]
fn a_huge_number_of_envs_is_refused_with_the_largest_that_fits() {
    let e = refused_run(&["rl.rollout.num_envs=100000"]);
    assert!(e.contains("rl.rollout.num_envs = 100000 (the largest that fits: "), "{e}");
    // Another size-like setting: episodes per env multiply the rollout buffer.
    let e = refused_run(&["rl.rollout.num_envs=4096", "rl.rollout.episodes_per_env=100000"]);
    assert!(e.contains("rl.rollout.episodes_per_env = 100000 (the largest that fits: "), "{e}");
}

#[test]
fn a_huge_n_mc_or_micro_batch_is_refused_with_the_largest_that_fits() {
    let e = refused_run(&["rl.surrogate.n_mc=1024"]);
    assert!(e.contains("rl.surrogate.n_mc = 1024 (the largest that fits: "), "{e}");
    let e = refused_run(&["rl.rollout.num_envs=1024", "rl.ppo.minibatch_size=100000", "rl.ppo.micro_batch_size=100000", "rl.surrogate.n_mc=64"]);
    assert!(e.contains("rl.ppo.micro_batch_size = 100000 (the largest that fits: "), "{e}");
}

#[test]
fn a_huge_arena_evaluation_is_refused_before_training() {
    let e = refused_run(&["eval.episodes=100000000000"]);
    assert!(e.contains("eval.episodes = 100000000000 needs about") && e.contains("the largest eval.episodes that fits is 33554432"), "{e}");
}

#[test]
fn a_critic_of_millions_of_layers_is_refused_before_it_is_built() {
    let dir = tempfile::tempdir().unwrap();
    // The 9 MB file: 3 000 000 hidden widths.
    let cfg = dir.path().join("huge.toml");
    let widths = vec!["64"; 3_000_000].join(",");
    std::fs::write(&cfg, format!("{ARENA}[rl.critic]\nhidden = [{widths}]\n")).unwrap();
    let run = dir.path().join("run");
    let e = err_of(&robofft_within(&["finetune", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap()], &[], 60));
    assert!(e.contains("rl.critic.hidden (its length) = 3000000") && e.contains("at most 64 layers"), "{e}");
    // 65 layers, through --set, and a file too large to be a config at all.
    let small = dir.path().join("arena.toml");
    std::fs::write(&small, ARENA).unwrap();
    let layers = format!("rl.critic.hidden=[{}]", vec!["8"; 65].join(","));
    let e = err_of(&robofft_within(&["finetune", "--config", small.to_str().unwrap(), "--run-dir", run.to_str().unwrap(), "--set", &layers], &[], 60));
    assert!(e.contains("rl.critic.hidden (its length) = 65") && e.contains("at most 64 layers"), "{e}");
    std::fs::write(&cfg, format!("{ARENA}# {}\n", "x".repeat(17 << 20))).unwrap();
    let e = err_of(&robofft_within(&["finetune", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap()], &[], 60));
    assert!(e.contains("more than 16777216"), "{e}");
    assert!(!run.exists());
}

/// The tiny architecture as JSON with `edit` applied.
fn tiny_arch(edit: impl Fn(&mut serde_json::Value)) -> serde_json::Value {
    let mut v = serde_json::to_value(robofft_model::Pi0Config::tiny()).unwrap();
    edit(&mut v);
    v
}

fn init_arch(dir: &Path, arch: &serde_json::Value, env: &[(&str, &str)]) -> Output {
    let path = dir.join("arch.json");
    std::fs::write(&path, serde_json::to_string(arch).unwrap()).unwrap();
    let out = dir.join("init");
    let o = robofft_within(&["init", "--arch", path.to_str().unwrap(), "--out", out.to_str().unwrap()], env, 60);
    if !o.status.success() {
        assert!(!out.join("model.safetensors").exists(), "a refused init writes no weights");
    }
    o
}

#[test]
fn init_refuses_an_architecture_that_does_not_fit_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let e = err_of(&init_arch(dir.path(), &tiny_arch(|v| v["vocab_size"] = 1_000_000_000_000u64.into()), &[]));
    assert!(e.contains("vocab_size = 1000000000000 is the size to lower: the largest vocab_size that fits") && e.contains("is available"), "{e}");
    let e = err_of(&init_arch(dir.path(), &tiny_arch(|v| v["paligemma"]["mlp_dim"] = 1_000_000_000u64.into()), &[("ROBOFFT_MEMORY_GIB", "4")]));
    assert!(e.contains("paligemma.mlp_dim = 1000000000 is the size to lower") && e.contains("4.0 GiB is available"), "{e}");
    let e = err_of(&init_arch(dir.path(), &tiny_arch(|v| v["vision"]["width"] = 4_000_000u64.into()), &[("ROBOFFT_MEMORY_GIB", "4")]));
    assert!(e.contains("vision.width = 4000000 is the size to lower"), "{e}");
}

#[test]
fn init_refuses_a_depth_beyond_the_bound() {
    let dir = tempfile::tempdir().unwrap();
    let deep = tiny_arch(|v| {
        v["paligemma"]["depth"] = 100_000.into();
        v["action_expert"]["depth"] = 100_000.into();
    });
    let e = err_of(&init_arch(dir.path(), &deep, &[]));
    assert!(e.contains("paligemma.depth = 100000 is out of range (at most 1024 layers)"), "{e}");
    let e = err_of(&init_arch(dir.path(), &tiny_arch(|v| v["vision"]["depth"] = 5000.into()), &[]));
    assert!(e.contains("vision.depth = 5000 is out of range (at most 1024 layers)"), "{e}");
}

#[test]
fn an_image_size_whose_patch_count_overflows_is_refused_not_wrapped() {
    let dir = tempfile::tempdir().unwrap();
    let huge = |v: &mut serde_json::Value| {
        v["vision"]["image_size"] = (1u64 << 33).into();
        v["vision"]["patch_size"] = 2.into();
    };
    let e = err_of(&init_arch(dir.path(), &tiny_arch(huge), &[]));
    assert!(e.contains("vision.image_size = 8589934592") && e.contains("overflows") && e.contains("largest image_size: 2048"), "{e}");
    // The same numbers in a checkpoint's robofft_architecture.json: `info` refuses instead of printing 0 tokens.
    let ck = dir.path().join("tiny");
    ok(&robofft(&["init", "--preset", "tiny", "--out", ck.to_str().unwrap()]));
    std::fs::write(ck.join("robofft_architecture.json"), serde_json::to_string(&tiny_arch(huge)).unwrap()).unwrap();
    let e = err_of(&robofft_within(&["info", ck.to_str().unwrap()], &[], 60));
    assert!(e.contains("vision.image_size = 8589934592") && !e.contains("0 tokens/image"), "{e}");
    // Many cameras: the prefix bound.
    let e = err_of(&init_arch(dir.path(), &tiny_arch(|v| v["num_cameras"] = (1u64 << 40).into()), &[]));
    assert!(e.contains("longer than 1048576 tokens"), "{e}");
}

/// A tiny checkpoint with `edit` applied to its robofft_architecture.json, and the parity inputs.
fn edited_checkpoint(dir: &Path, edit: impl Fn(&mut serde_json::Value)) -> (PathBuf, PathBuf) {
    let ck = dir.join("ck");
    ok(&robofft(&["init", "--preset", "tiny", "--out", ck.to_str().unwrap()]));
    let path = ck.join("robofft_architecture.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut v);
    std::fs::write(&path, serde_json::to_string(&v).unwrap()).unwrap();
    let inputs = dir.join("in.safetensors");
    write_inputs(&inputs, false);
    (ck, inputs)
}

fn sample(ck: &Path, inputs: &Path, out: &Path, env: &[(&str, &str)]) -> Output {
    robofft_within(&["sample", "--checkpoint", ck.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", out.to_str().unwrap()], env, 60)
}

#[test]
fn non_positive_architecture_floats_are_refused_instead_of_nan_actions() {
    for (edit, key) in [
        (
            Box::new(|v: &mut serde_json::Value| v["vision"]["layer_norm_eps"] = (-5.0).into()) as Box<dyn Fn(&mut serde_json::Value)>,
            "vision.layer_norm_eps = -5",
        ),
        (Box::new(|v: &mut serde_json::Value| v["rope_theta"] = (-1.0).into()), "rope_theta = -1"),
        (Box::new(|v: &mut serde_json::Value| v["action_expert"]["rms_norm_eps"] = 0.0.into()), "action_expert.rms_norm_eps = 0"),
    ] {
        let dir = tempfile::tempdir().unwrap();
        let (ck, inputs) = edited_checkpoint(dir.path(), &edit);
        let out = dir.path().join("out.safetensors");
        let e = err_of(&sample(&ck, &inputs, &out, &[]));
        assert!(e.contains(key) && e.contains("out of range (> 0, finite)"), "{e}");
        assert!(!out.exists());
        // init --arch with the same value.
        let e = err_of(&init_arch(dir.path(), &tiny_arch(&edit), &[]));
        assert!(e.contains(key), "{e}");
    }
}

#[test]
fn a_non_finite_sample_is_an_error_not_a_result() {
    // Finite weights whose products overflow f32 (the largest f32 in the action head): ±inf/NaN actions.
    let dir = tempfile::tempdir().unwrap();
    let (ck, inputs) = edited_checkpoint(dir.path(), |_| {});
    let weights = ck.join("model.safetensors");
    let mut t = candle_core::safetensors::load(&weights, &Device::Cpu).unwrap();
    for name in ["action_out_proj.weight", "action_out_proj.bias"] {
        let key = t.keys().find(|k| k.ends_with(name)).unwrap().clone();
        let big = Tensor::full(f32::MAX, t[&key].dims(), &Device::Cpu).unwrap();
        t.insert(key, big);
    }
    candle_core::safetensors::save(&t, &weights).unwrap();
    let out = dir.path().join("out.safetensors");
    let e = err_of(&sample(&ck, &inputs, &out, &[]));
    assert!(e.contains("`actions` came out non-finite") && e.contains("nothing was written"), "{e}");
    assert!(!out.exists());
}

#[test]
fn token_ids_beyond_the_vocabulary_name_vocab_size_and_the_config() {
    let dir = tempfile::tempdir().unwrap();
    let (ck, inputs) = edited_checkpoint(dir.path(), |_| {});
    let mut m = candle_core::safetensors::load(&inputs, &Device::Cpu).unwrap();
    let mut ids: Vec<i64> = m["tokens"].flatten_all().unwrap().to_vec1().unwrap();
    ids[3] = 5411;
    let shape = m["tokens"].dims().to_vec();
    m.insert("tokens".into(), Tensor::from_vec(ids, shape, &Device::Cpu).unwrap());
    candle_core::safetensors::save(&m, &inputs).unwrap();
    let e = err_of(&sample(&ck, &inputs, &dir.path().join("out.safetensors"), &[]));
    assert!(e.contains("`tokens`[0][3] = 5411") && e.contains("vocab_size = 1024") && e.contains("config.json") && e.contains("in.safetensors"), "{e}");
}

#[test]
fn one_observation_that_does_not_fit_says_so_instead_of_at_most_0() {
    let dir = tempfile::tempdir().unwrap();
    let (ck, inputs) = edited_checkpoint(dir.path(), |_| {});
    let e = err_of(&sample(&ck, &inputs, &dir.path().join("out.safetensors"), &[("ROBOFFT_MEMORY_GIB", "0.00001")]));
    assert!(e.contains("even one observation needs about") && e.contains("is available") && !e.contains("at most about 0"), "{e}");
    // A batch that fits one at a time still says how many per call.
    let e = err_of(&sample(&ck, &inputs, &dir.path().join("out.safetensors"), &[("ROBOFFT_MEMORY_GIB", "0.0008")]));
    assert!(e.contains("a batch of 2 observations") && e.contains("at most about 1 per call"), "{e}");
}

#[test]
fn a_tokenizer_with_ids_beyond_vocab_size_is_named_with_it() {
    // A tiny checkpoint cut to 300 ids: its own tokenizer's words (ids from 342 on) are beyond them.
    let dir = tempfile::tempdir().unwrap();
    let (ck, _) = edited_checkpoint(dir.path(), |v| v["vocab_size"] = 300.into());
    let weights = ck.join("model.safetensors");
    let mut t = candle_core::safetensors::load(&weights, &Device::Cpu).unwrap();
    for key in t.keys().filter(|k| k.ends_with("embed_tokens.weight") || k.ends_with("lm_head.weight")).cloned().collect::<Vec<_>>() {
        let cut = t[&key].narrow(0, 0, 300).unwrap().contiguous().unwrap();
        t.insert(key, cut);
    }
    candle_core::safetensors::save(&t, &weights).unwrap();
    let cfg = dir.path().join("arena.toml");
    std::fs::write(&cfg, ARENA.replace("builtin:tiny", ck.to_str().unwrap())).unwrap();
    let run = dir.path().join("run");
    let args = [
        "finetune",
        "--config",
        cfg.to_str().unwrap(),
        "--run-dir",
        run.to_str().unwrap(),
        "--set",
        "rl.iterations=1",
        "--set",
        "rl.rollout.num_envs=1",
        "--set",
        "rl.rollout.episodes_per_env=1",
        "--set",
        "eval.episodes=1",
    ];
    let e = err_of(&robofft_within(&args, &[], 120));
    assert!(e.contains("tokenizer.json gives id") && e.contains("vocab_size = 300") && !e.contains("index-select"), "{e}");
}
