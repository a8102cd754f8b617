use super::common::*;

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
        (&["--set", "rl.surrogate.n_mc=0"], "rl.surrogate.n_mc = 0 is out of range (≥ 1)"),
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
