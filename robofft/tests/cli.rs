//! The `robofft` binary end to end on the tiny model: init → info → sample, error paths, and parity of
//! `robofft sample` with the independent float64 numpy re-derivation in `tests/reference/pi0_reference.py`.

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use robofft_model::flow::gaussian;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn robofft(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_robofft")).args(args).output().expect("robofft runs")
}

fn ok(out: &Output) -> String {
    assert!(out.status.success(), "robofft failed:\n{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

/// The reference interpreter: `$ROBOFFT_REF_PYTHON`, else the venv `scripts/setup_test_env.sh` makes.
fn reference_python() -> PathBuf {
    if let Ok(p) = std::env::var("ROBOFFT_REF_PYTHON") {
        return p.into();
    }
    let p = workspace_root().join(".venv-ref/bin/python");
    assert!(p.exists(), "{} not found: run `bash scripts/setup_test_env.sh` first (it creates the numpy venv)", p.display());
    p
}

fn write_inputs(path: &Path, with_velocity: bool) -> HashMap<String, Tensor> {
    let dev = Device::Cpu;
    let mut rng = rand::rngs::StdRng::seed_from_u64(42);
    let (b, cams, s, l, sd, h, a) = (2, 3, 56, 16, 8, 5, 8);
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

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f64 {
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

#[test]
fn init_info_sample_and_numpy_reference_parity() {
    let dir = tempfile::tempdir().unwrap();
    for layout in ["lerobot", "openpi"] {
        let ck = dir.path().join(format!("tiny-{layout}"));
        let ck_s = ck.to_str().unwrap();
        ok(&robofft(&["init", "--preset", "tiny", "--out", ck_s, "--seed", "3", "--layout", layout]));
        let again = robofft(&["init", "--preset", "tiny", "--out", ck_s]);
        assert!(!again.status.success() && String::from_utf8_lossy(&again.stderr).contains("--force"));

        let info = ok(&robofft(&["info", ck_s]));
        let want_layout = if layout == "openpi" { "(openpi-converted layout)" } else { "(lerobot layout)" };
        assert!(info.contains(want_layout), "{info}");
        assert!(info.contains("parameters      225.4k total") && info.contains("f32 ×88"), "{info}");

        let inputs = dir.path().join("inputs.safetensors");
        write_inputs(&inputs, true);
        let out = dir.path().join(format!("out-{layout}.safetensors"));
        ok(&robofft(&["sample", "--checkpoint", ck_s, "--inputs", inputs.to_str().unwrap(), "--out", out.to_str().unwrap()]));
        let got = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
        assert_eq!(got["actions"].dims(), &[2, 5, 8]);
        assert_eq!(got["velocity"].dims(), &[2, 5, 8]);

        let reference = dir.path().join(format!("ref-{layout}.safetensors"));
        let script = workspace_root().join("tests/reference/pi0_reference.py");
        let status = Command::new(reference_python())
            .args([script.to_str().unwrap(), ck_s, inputs.to_str().unwrap(), reference.to_str().unwrap()])
            .status()
            .expect("reference runs");
        assert!(status.success(), "numpy reference failed");
        let want = candle_core::safetensors::load(&reference, &Device::Cpu).unwrap();
        let dv = max_abs_diff(&got["velocity"], &want["velocity"]);
        let da = max_abs_diff(&got["actions"], &want["actions"]);
        let scale = want["actions"].abs().unwrap().mean_all().unwrap().to_scalar::<f64>().unwrap();
        println!("{layout}: |Δvelocity|max = {dv:.2e}, |Δactions|max = {da:.2e} (mean |action| {scale:.3})");
        assert!(dv < 1e-4, "velocity differs from the float64 reference by {dv}");
        assert!(da < 1e-4, "10-step ODE actions differ from the float64 reference by {da}");
        assert!(scale > 0.05, "degenerate actions");
    }
}

#[test]
fn sample_reports_bad_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("tiny");
    ok(&robofft(&["init", "--out", ck.to_str().unwrap()]));
    let inputs = dir.path().join("inputs.safetensors");
    let mut m = write_inputs(&inputs, false);
    m.remove("state");
    candle_core::safetensors::save(&m, &inputs).unwrap();
    let out = robofft(&["sample", "--checkpoint", ck.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", "/dev/null"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("`state`") && err.contains("inputs.safetensors"), "{err}");

    m.insert("state".into(), Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap());
    candle_core::safetensors::save(&m, &inputs).unwrap();
    let out = robofft(&["sample", "--checkpoint", ck.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", "/dev/null"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("`state` has shape [2, 3], expected [2, 8]"), "{err}");

    let out = robofft(&["info", dir.path().join("nope").to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("nope"));
    // A corrupt weights file is an error, never a panic.
    std::fs::write(ck.join("model.safetensors"), b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\":").unwrap();
    let out = robofft(&["info", ck.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("truncated or corrupt"), "{err}");
}

fn err_of(out: &Output) -> String {
    assert!(!out.status.success(), "expected a failure:\n{}", String::from_utf8_lossy(&out.stdout));
    assert_eq!(out.status.code(), Some(1), "an error exit, not a panic: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn run_config_errors_name_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let q = quick.to_str().unwrap();
    let cases: &[(&[&str], &str)] = &[
        (&["--set", "rl.n_mcc=4"], "unknown field `n_mcc`"),
        (&["--set", "foo.bar=1"], "unknown field `foo`"),
        (&["--set", "eval.every"], "expected section.key=value"),
        (&["--set", "rl.preset=robofft_xl"], "unknown rl.preset `robofft_xl`"),
        (&["--set", "rl.surrogate.n_mc=0"], "surrogate.n_mc must be > 0"),
        (&["--set", "rl.n_mc=4"], "rl.n_mc is now rl.surrogate.n_mc"),
        (&["--set", "rl.surrogate.n_mcc=4"], "unknown field `n_mcc`"),
        (&["--set", "rl.iterations=\"many\""], "invalid type"),
        (&["--set", "env.kind=\"libero\"", "--set", "env.suite=\"libero_spatial\"", "--set", "env.tasks=[12]"], "task 12 is not in libero_spatial"),
        (&["--set", "env.kind=\"mujoco\""], "unknown variant `mujoco`"),
    ];
    for (sets, want) in cases {
        let mut args = vec!["finetune", "--config", q];
        args.extend_from_slice(sets);
        let e = err_of(&robofft(&args));
        assert!(e.contains(want), "{sets:?}: expected `{want}` in:\n{e}");
        assert!(e.contains("quickstart.toml"), "the error names the file: {e}");
    }
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "name = \"x\"\n[policy\ncheckpoint = 1\n").unwrap();
    assert!(err_of(&robofft(&["finetune", "--config", bad.to_str().unwrap()])).contains("not valid TOML"));
    // An existing run directory is never clobbered silently.
    let run = dir.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("metrics.jsonl"), "{}\n").unwrap();
    let e = err_of(&robofft(&["finetune", "--config", q, "--run-dir", run.to_str().unwrap()]));
    assert!(e.contains("already exists") && e.contains("--resume") && e.contains("--overwrite"), "{e}");
    assert!(run.join("metrics.jsonl").exists());
    let e = err_of(&robofft(&["finetune", "--resume", dir.path().to_str().unwrap()]));
    assert!(e.contains("not a robofft run directory"), "{e}");
}

/// A short built-in run: BC of the random tiny π0 for a few steps, 4 RL iterations of 4 episodes, a checkpoint per iteration.
fn small_run_args<'a>(run: &'a str, quick: &'a str) -> Vec<&'a str> {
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

fn metric_series(run: &Path, key: &str) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap())
        .filter_map(|r| Some((r["iteration"].as_u64()?, r.get(key)?.as_f64()?)))
        .collect()
}

#[test]
fn finetune_resumes_exactly_after_a_kill_and_exports_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let q = quick.to_str().unwrap();
    let a = dir.path().join("a");
    let b = dir.path().join("b");
    let (a_s, b_s) = (a.to_str().unwrap(), b.to_str().unwrap());

    // A: uninterrupted.
    let out_a = ok(&robofft(&small_run_args(a_s, q)));
    assert!(out_a.contains("held-out success"), "{out_a}");
    // B: killed (SIGKILL, no chance to clean up) once iteration 2's checkpoint is in place, then resumed.
    let mut child = Command::new(env!("CARGO_BIN_EXE_robofft")).args(small_run_args(b_s, q)).stdout(std::process::Stdio::null()).spawn().unwrap();
    let t0 = std::time::Instant::now();
    while std::fs::read_link(b.join("checkpoints/last")).map(|l| l != Path::new("000002")).unwrap_or(true) {
        assert!(t0.elapsed().as_secs() < 300, "run B never reached iteration 2");
        assert!(child.try_wait().unwrap().is_none(), "run B ended before it was killed");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    let out = ok(&robofft(&["finetune", "--resume", b_s]));
    assert!(out.contains("resumed from"), "{out}");

    // Same final weights and training state as the run that was never interrupted, bit for bit.
    for f in ["checkpoints/000004/pretrained_model/model.safetensors", "checkpoints/000004/training_state/state.safetensors"] {
        assert!(std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(), "{f} differs between the interrupted and the straight run");
    }
    let iters: Vec<u64> = metric_series(&b, "env/success_once").iter().map(|p| p.0).collect();
    assert_eq!(iters, vec![1, 2, 3, 4], "each iteration logged exactly once");
    assert_eq!(metric_series(&a, "env/success_once"), metric_series(&b, "env/success_once"));
    assert_eq!(metric_series(&a, "eval/success").len(), 1, "the final evaluation");
    for p in ["success.png", "kl.png", "clip_fraction.png", "losses.png"] {
        let bytes = std::fs::read(b.join("plots").join(p)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{p}");
    }
    assert!(std::fs::read_to_string(b.join("config.toml")).unwrap().contains("preset = \"none\""));

    // Export: openpi and lerobot layouts load back with identical outputs.
    let inputs = dir.path().join("in.safetensors");
    write_inputs(&inputs, true);
    let sample = |ck: &Path, out: &Path| {
        ok(&robofft(&["sample", "--checkpoint", ck.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", out.to_str().unwrap()]));
        candle_core::safetensors::load(out, &Device::Cpu).unwrap()
    };
    let reference = sample(&b.join("checkpoints/000004/pretrained_model"), &dir.path().join("o0.safetensors"));
    for (layout, name) in [("openpi", "openpi-converted"), ("lerobot", "lerobot")] {
        let e = dir.path().join(format!("export-{layout}"));
        let msg = ok(&robofft(&["export", "--run", b_s, "--out", e.to_str().unwrap(), "--layout", layout]));
        assert!(msg.contains("iteration 4"), "{msg}");
        let info = ok(&robofft(&["info", e.to_str().unwrap()]));
        assert!(info.contains(&format!("({name} layout)")), "{info}");
        assert!(e.join("tokenizer.json").exists() && e.join("assets/robofft/norm_stats.json").exists());
        let got = sample(&e, &dir.path().join(format!("o-{layout}.safetensors")));
        for k in ["actions", "velocity"] {
            assert_eq!(max_abs_diff(&reference[k], &got[k]), 0.0, "{layout}: {k}");
        }
    }
    let e2 = dir.path().join("export-2");
    ok(&robofft(&["export", "--run", b_s, "--step", "2", "--out", e2.to_str().unwrap()]));
    assert!(err_of(&robofft(&["export", "--run", b_s, "--step", "9", "--out", e2.to_str().unwrap(), "--force"])).contains("iteration 9"));
}

#[test]
fn hub_ids_resolve_in_a_fake_hf_cache() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("hub");
    let sha = "0123456789abcdef0123456789abcdef01234567";
    let repo = cache.join("models--acme--pi0-tiny");
    let snap = repo.join("snapshots").join(sha);
    ok(&robofft(&["init", "--out", snap.to_str().unwrap()]));
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::write(repo.join("refs/main"), sha).unwrap();
    let with = |vars: &[(&str, &Path)], args: &[&str]| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_robofft"));
        c.args(args).env_remove("HF_HUB_CACHE").env_remove("HUGGINGFACE_HUB_CACHE").env_remove("HF_HOME");
        for (k, v) in vars {
            c.env(k, v);
        }
        c.output().unwrap()
    };
    let info = ok(&with(&[("HF_HUB_CACHE", &cache)], &["info", "acme/pi0-tiny"]));
    assert!(info.contains(sha), "{info}");
    // HF_HOME/hub, and a commit hash as the revision.
    let home = dir.path();
    ok(&with(&[("HF_HOME", home)], &["info", "acme/pi0-tiny", "--revision", sha]));
    let e = err_of(&with(&[("HF_HUB_CACHE", &cache)], &["info", "acme/pi0-tiny", "--revision", "v2"]));
    assert!(e.contains("refs/v2") && e.contains("HF_HUB_CACHE") && e.contains("local directory"), "{e}");
    // Not cached: a download is tried through hf-hub (refused or unreachable here) unless HF_HUB_OFFLINE is set.
    let e = err_of(&with(&[("HF_HUB_CACHE", &cache)], &["info", "acme/other"]));
    assert!(e.contains("models--acme--other") && e.contains("downloading it failed"), "{e}");
    let e = err_of(&with(&[("HF_HUB_CACHE", &cache), ("HF_HUB_OFFLINE", Path::new("1"))], &["info", "acme/other"]));
    assert!(e.contains("HF_HUB_OFFLINE is set"), "{e}");
    std::fs::remove_file(snap.join("model.safetensors")).unwrap();
    assert!(err_of(&with(&[("HF_HUB_CACHE", &cache)], &["info", "acme/pi0-tiny"])).contains("no model.safetensors"));
}

#[test]
fn ctrl_c_saves_a_checkpoint_and_exits_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let run = dir.path().join("run");
    let mut args = small_run_args(run.to_str().unwrap(), quick.to_str().unwrap());
    args.extend(["--set", "rl.iterations=50", "--set", "run.save_every=100"]);
    let child = Command::new(env!("CARGO_BIN_EXE_robofft")).args(&args).stdout(std::process::Stdio::piped()).spawn().unwrap();
    let t0 = std::time::Instant::now();
    // Wait for the first iteration's metrics, then interrupt.
    while std::fs::read_to_string(run.join("metrics.jsonl")).map(|s| s.lines().count() < 1).unwrap_or(true) {
        assert!(t0.elapsed().as_secs() < 300);
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}");
    assert!(stdout.contains("interrupted: saved") && stdout.contains("--resume"), "{stdout}");
    let last: usize = std::fs::read_link(run.join("checkpoints/last")).unwrap().to_str().unwrap().parse().unwrap();
    assert!((1..50).contains(&last), "a checkpoint of the interrupted iteration, not of the end: {last}");
    assert!(run.join(format!("checkpoints/{last:06}/training_state/state.json")).exists());
}

/// The embedded default starts from the compiled-in BC checkpoint at its recorded success, and `pretrain
/// --init` continues from a checkpoint with its norm stats (the normalised action space stays put).
#[test]
fn quickstart_starts_from_the_compiled_in_bc_policy_and_pretrain_continues_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).to_str().unwrap().to_string();
    let (runs, qs) = (d("runs"), d("qs"));
    let mut args = vec!["quickstart".to_string(), "--out".into(), qs.clone()];
    for s in [
        "rl.iterations=1",
        "rl.rollout.num_envs=4",
        "rl.rollout.episodes_per_env=1",
        "rl.ppo.minibatch_size=8",
        "rl.ppo.micro_batch_size=8",
        "rl.ppo.update_epochs=1",
        "eval.every=1",
        "eval.episodes=100",
    ] {
        args.extend(["--set".into(), s.into()]);
    }
    args.extend(["--set".into(), format!("run.out_dir={runs}")]);
    let out = ok(&robofft(&args.iter().map(String::as_str).collect::<Vec<_>>()));
    assert!(out.contains("policy builtin:arena_bc"), "{out}");
    let start: f64 = out
        .lines()
        .find(|l| l.contains("iteration    0"))
        .and_then(|l| l.split('|').nth(2))
        .and_then(|c| c.trim().trim_end_matches('%').parse().ok())
        .unwrap_or_else(|| panic!("no start row in:\n{out}"));
    assert!((25.0..=65.0).contains(&start), "checkpoints/arena_bc records ~44 % on held-out episodes, got {start} % on 100");
    assert!(Path::new(&qs).join("model.safetensors").exists());
    let e = err_of(&robofft(&[
        "finetune",
        "--config",
        workspace_root().join("configs/quickstart.toml").to_str().unwrap(),
        "--set",
        "policy.checkpoint=builtin:arena",
        "--run-dir",
        &d("bad"),
    ]));
    assert!(e.contains("unknown built-in policy `builtin:arena`"), "{e}");

    let init = workspace_root().join("checkpoints/arena_bc");
    let p = d("p");
    ok(&robofft(&["pretrain", "--init", init.to_str().unwrap(), "--out", &p, "--steps", "3", "--demos", "4", "--eval-episodes", "0"]));
    let norm = |root: &Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(root.join("assets/robofft/arena/norm_stats.json")).unwrap()).unwrap()
    };
    assert_eq!(norm(Path::new(&p)), norm(&init), "pretrain --init keeps the checkpoint's norm stats");
    assert_eq!(std::fs::read(Path::new(&p).join("tokenizer.json")).unwrap(), std::fs::read(init.join("tokenizer.json")).unwrap());
    let e = err_of(&robofft(&["pretrain", "--init", &d("missing"), "--out", &d("p2"), "--steps", "3"]));
    assert!(e.contains("--init") && e.contains("missing"), "{e}");
}
