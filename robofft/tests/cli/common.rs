//! Imports and helpers shared by the topic modules (glob-imported by each).
#![allow(dead_code)]

pub use candle_core::{DType, Device, Tensor};
pub use rand::{Rng, SeedableRng};
pub use robofft_model::flow::gaussian;
pub use std::collections::HashMap;
pub use std::path::{Path, PathBuf};
pub use std::process::{Command, Output};

pub fn robofft(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_robofft")).args(args).output().expect("robofft runs")
}

pub fn ok(out: &Output) -> String {
    assert!(out.status.success(), "robofft failed:\n{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The reference interpreter: `$ROBOFFT_REF_PYTHON`, else the venv `scripts/setup_test_env.sh` makes.
pub fn reference_python() -> PathBuf {
    if let Ok(p) = std::env::var("ROBOFFT_REF_PYTHON") {
        return p.into();
    }
    let p = workspace_root().join(".venv-ref/bin/python");
    assert!(p.exists(), "{} not found: run `bash scripts/setup_test_env.sh` first (it creates the numpy venv)", p.display());
    p
}

pub fn write_inputs(path: &Path, with_velocity: bool) -> HashMap<String, Tensor> {
    write_inputs_for(path, with_velocity, 16)
}

/// [`write_inputs`] for a prompt of `l` tokens (tiny: 16, tiny-pi05: 48).
pub fn write_inputs_for(path: &Path, with_velocity: bool, l: usize) -> HashMap<String, Tensor> {
    let dev = Device::Cpu;
    let mut rng = rand::rngs::StdRng::seed_from_u64(42);
    let (b, cams, s, sd, h, a) = (2, 3, 56, 8, 5, 8);
    let mut m = HashMap::new();
    m.insert("images".into(), gaussian(&mut rng, &[b, cams, 3, s, s], &dev).unwrap().tanh().unwrap());
    m.insert("image_masks".into(), Tensor::new(&[[1u8, 1, 0], [1, 0, 0]], &dev).unwrap());
    let ids: Vec<i64> = (0..b * l).map(|_| rng.random_range(3..1024)).collect();
    m.insert("tokens".into(), Tensor::from_vec(ids, (b, l), &dev).unwrap());
    let tm: Vec<u8> = (0..b * l).map(|i| ((i % l) < if i < l { 6 } else { 12 }) as u8).collect();
    m.insert("token_masks".into(), Tensor::from_vec(tm, (b, l), &dev).unwrap());
    m.insert("state".into(), gaussian(&mut rng, &[b, sd], &dev).unwrap());
    m.insert("noise".into(), gaussian(&mut rng, &[b, h, a], &dev).unwrap());
    if with_velocity {
        m.insert("x_t".into(), gaussian(&mut rng, &[b, h, a], &dev).unwrap());
        m.insert("time".into(), Tensor::new(&[0.63f32, 0.17], &dev).unwrap());
    }
    candle_core::safetensors::save(&m, path).unwrap();
    m
}

pub fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
    (a.to_dtype(DType::F64).unwrap() - b.to_dtype(DType::F64).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

pub fn err_of(out: &Output) -> String {
    assert!(!out.status.success(), "expected a failure:\n{}", String::from_utf8_lossy(&out.stdout));
    assert_eq!(out.status.code(), Some(1), "an error exit, not a panic: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The message of a usage error (clap's: a bad flag or value), which exits 2.
pub fn usage_err_of(out: &Output) -> String {
    assert_eq!(out.status.code(), Some(2), "a usage error exits 2: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// A short built-in run: BC of the random tiny π0 for a few steps, 4 RL iterations of 4 episodes, a checkpoint per iteration.
pub fn small_run_args<'a>(run: &'a str, quick: &'a str) -> Vec<&'a str> {
    let mut v = vec!["finetune", "--config", quick, "--run-dir", run];
    for s in [
        "policy.checkpoint=builtin:tiny",
        "pretrain.steps=30",
        "pretrain.demos=20",
        "rl.iterations=4",
        "rl.rollout.num_envs=4",
        "rl.rollout.episodes_per_env=1",
        "rl.ppo.minibatch_size=8",
        "rl.ppo.micro_batch_size=8",
        "rl.ppo.update_epochs=2",
        "eval.every=0",
        "eval.episodes=20",
        "run.save_every=1",
    ] {
        v.push("--set");
        v.push(s);
    }
    v
}

pub fn metric_series(run: &Path, key: &str) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter_map(|r| Some((r["iteration"].as_u64()?, r.get(key)?.as_f64()?)))
        .collect()
}

/// Copies a tree, symlinks as symlinks.
pub fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap().map(|e| e.unwrap()) {
        let (src, dst) = (e.path(), to.join(e.file_name()));
        let ty = e.file_type().unwrap();
        if ty.is_symlink() {
            std::os::unix::fs::symlink(std::fs::read_link(&src).unwrap(), &dst).unwrap();
        } else if ty.is_dir() {
            copy_tree(&src, &dst);
        } else {
            std::fs::copy(&src, &dst).unwrap();
        }
    }
}

/// Writes a study of two arms (RoboFFT, Flow-SDE) over the committed `checkpoints/arena_bc` with small rollouts;
/// `extra` goes at the end of `[study]`.
pub fn write_two_arm_study(path: &Path, title: &str, seeds: &str, iterations: usize, eval_every: usize, extra: &str) {
    let root = workspace_root();
    std::fs::write(
        path,
        format!(
            r#"[study]
title = "{title}"
base = "{}"
seeds = {seeds}
iterations = {iterations}
eval_every = {eval_every}
eval_episodes = 10
early_iteration = 1
jobs = 2
set = ["policy.checkpoint=\"{}\"", "rl.rollout.num_envs=4", "rl.rollout.episodes_per_env=1", "rl.ppo.minibatch_size=16", "rl.ppo.micro_batch_size=16"]
{extra}
[[arm]]
name = "RoboFFT"
set = ["rl.preset=arena_robofft"]

[[arm]]
name = "Flow-SDE"
set = ["rl.preset=arena_flow_sde"]
"#,
            root.join("configs/arena_bc.toml").display(),
            root.join("checkpoints/arena_bc").display()
        ),
    )
    .unwrap()
}

/// The run's metrics without the wall-clock fields, which differ between any two runs.
pub fn metrics_without_times(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            // Times differ between two runs: the phases' seconds and each record's wall-clock time.
            v.as_object_mut().unwrap().retain(|k, _| !k.starts_with("time/") && k != "wall_time");
            v
        })
        .collect()
}
