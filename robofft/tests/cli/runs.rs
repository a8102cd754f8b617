use super::common::*;

/// LIBERO over Ray, every key valid: the Ray cases below add one bad key each.
const LIBERO_RAY: [&str; 8] =
    ["--set", "env.kind=\"libero\"", "--set", "env.suite=\"libero_spatial\"", "--set", "env.backend=\"ray\"", "--set", "env.ray.address=\"127.0.0.2:6390\""];

/// `LIBERO_RAY` plus `extra`.
fn libero_ray(extra: &[&'static str]) -> &'static [&'static str] {
    Box::leak([&LIBERO_RAY[..], extra].concat().into_boxed_slice())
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
        (&["--set", "rl.surrogate.n_mc=0"], "rl.surrogate.n_mc = 0 is out of range (≥ 1)"),
        (&["--set", "rl.n_mc=4"], "rl.n_mc is now rl.surrogate.n_mc"),
        (&["--set", "rl.surrogate.n_mcc=4"], "unknown field `n_mcc`"),
        (&["--set", "rl.iterations=\"many\""], "invalid type"),
        (&["--set", "env.kind=\"libero\"", "--set", "env.suite=\"libero_spatial\"", "--set", "env.tasks=[12]"], "task 12 is not in libero_spatial"),
        (&["--set", "env.kind=\"mujoco\""], "unknown variant `mujoco`"),
        (&["--set", "rl.iterations=\"many\""], "`rl.iterations`: invalid type"),
        // Values that used to pass validation and then panicked, or ran on nonsense.
        (&["--set", "rl.critic.hidden=[0]"], "rl.critic.hidden[0] = 0 is out of range (1 to 65536)"),
        (&["--set", "rl.surrogate.t_sampling={grid={steps=0}}"], "rl.surrogate.t_sampling.grid.steps = 0 is out of range (1 to 1000)"),
        (&["--set", "pretrain.steps=0", "--set", "pretrain.demos=5"], "pretrain.steps = 0 is out of range (≥ 1)"),
        (&["--set", "pretrain.steps=5", "--set", "pretrain.demos=0"], "pretrain.demos = 0 is out of range (≥ 1)"),
        (&["--set", "rl.optim.actor_lr=0"], "rl.optim.actor_lr = 0 is out of range (> 0)"),
        (&["--set", "rl.optim.actor_lr=nan"], "rl.optim.actor_lr = NaN is out of range (> 0)"),
        (&["--set", "rl.optim.adam_eps=0"], "rl.optim.adam_eps = 0 is out of range (> 0)"),
        (&["--set", "rl.critic.gamma=1.5"], "rl.critic.gamma = 1.5 is out of range ((0, 1])"),
        (&["--set", "rl.critic.gae_lambda=-0.1"], "rl.critic.gae_lambda = -0.1 is out of range ([0, 1])"),
        (&["--set", "rl.optim.max_grad_norm=-1"], "rl.optim.max_grad_norm = -1 is out of range (≥ 0; 0: no clip)"),
        (
            &["--set", "rl.optim.lr_cycle_iters=5", "--set", "rl.optim.lr_warmup_iters=5"],
            "rl.optim.lr_warmup_iters = 5 must be below rl.optim.lr_cycle_iters = 5",
        ),
        (&["--set", "rl.surrogate.kl_beta=-1"], "rl.surrogate.kl_beta = -1 is out of range (≥ 0)"),
        (&["--set", "rl.optim.weight_decay=-1"], "rl.optim.weight_decay = -1 is out of range (≥ 0)"),
        (&["--set", "rl.critic.value_clip=-1"], "rl.critic.value_clip = -1 is out of range (> 0)"),
        (&["--set", "rl.optim.adam_beta1=1"], "rl.optim.adam_beta1 = 1 is out of range ([0, 1))"),
        (&["--set", "rl.ppo.update_epochs=0"], "rl.ppo.update_epochs = 0 is out of range (≥ 1)"),
        (&["--set", "rl.iterations=0"], "rl.iterations = 0 is out of range (≥ 1)"),
        (&["--set", "eval.episodes=0"], "eval.episodes = 0 is out of range"),
        (&["--set", "run.device=\"tpu\""], "run.device = `tpu` is not one of cpu, cuda, cuda:N"),
        // GRPO's keys (rl/src/grpo.rs).
        (&["--set", "rl.advantage=\"grpo\"", "--set", "rl.rollout.num_envs=30"], "rl.rollout.num_envs = 30 is not a multiple of rl.grpo.group_size = 8"),
        (&["--set", "rl.grpo.success_band=[0.9, 0.1]"], "rl.grpo.success_band = [0.9, 0.1] is out of range (0 ≤ lower ≤ upper ≤ 1)"),
        (&["--set", "rl.grpo.groupsize=8"], "unknown field `groupsize`"),
        (&["--set", "rl.advantage=\"vtrace\""], "unknown variant `vtrace`"),
        // The Ray backend's keys (libero_bridge/src/factory.rs).
        (&["--set", "env.backend=\"slurm\""], "unknown variant `slurm`"),
        (&["--set", "env.backend=\"ray\""], "env.backend = \"ray\" needs env.ray.address"),
        (&["--set", "env.ray.address=\"127.0.0.2:6390\""], "[env.ray] is read only with env.backend = \"ray\""),
        (
            &["--set", "env.backend=\"ray\"", "--set", "env.ray.address=\"auto\""],
            "env.backend = \"ray\" runs a simulator's workers (LIBERO's, Robomimic's) as Ray actors; env.kind = \"arena\" runs inside robofft",
        ),
        (
            libero_ray(&["--set", "rl.rollout.num_envs=8", "--set", "env.ray.actors=3", "--set", "env.ray.envs_per_actor=1"]),
            "env.ray.actors = 3 and env.ray.envs_per_actor = 1 disagree: 8 envs",
        ),
        (libero_ray(&["--set", "env.ray.host=\"everywhere\""]), "env.ray.host = \"everywhere\" must be \"node\", \"loopback\" or an IP address"),
        (libero_ray(&["--set", "env.ray.resources={ sim = -1 }"]), "env.ray.resources.sim = -1 is outside Ray's range 0.0001 to 1e14"),
        (libero_ray(&["--set", "env.ray.portt=1"]), "unknown field `portt`"),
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
    // A directory robofft did not write is never used as a run directory, with or without --overwrite.
    let run = dir.path().join("run");
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("metrics.jsonl"), "{}\n").unwrap();
    for extra in [&[][..], &["--overwrite"][..]] {
        let mut args = vec!["finetune", "--config", q, "--run-dir", run.to_str().unwrap()];
        args.extend_from_slice(extra);
        let e = err_of(&robofft(&args));
        assert!(e.contains("metrics.jsonl") && e.contains("robofft did not write it"), "{e}");
        assert_eq!(std::fs::read_to_string(run.join("metrics.jsonl")).unwrap(), "{}\n");
    }
    let e = err_of(&robofft(&["finetune", "--resume", dir.path().to_str().unwrap()]));
    assert!(e.contains("not a robofft run directory"), "{e}");
    // Checked once the policy is known (its action horizon is 5): a refused start leaves no run directory.
    let r2 = dir.path().join("r2");
    let e = err_of(&robofft(&["finetune", "--config", q, "--run-dir", r2.to_str().unwrap(), "--set", "rl.rollout.replan_steps=50"]));
    assert!(e.contains("rl.rollout.replan_steps = 50 is out of range (1 to the model's action horizon, 5)"), "{e}");
    assert!(!r2.exists(), "a failed start leaves no empty run directory");
    let file = dir.path().join("a-file");
    std::fs::write(&file, "x").unwrap();
    let e = err_of(&robofft(&["finetune", "--config", q, "--run-dir", file.to_str().unwrap()]));
    assert!(e.contains("a-file is a file, not a directory"), "{e}");
    let e = err_of(&robofft(&["pretrain", "--steps", "0", "--out", dir.path().join("p").to_str().unwrap()]));
    assert!(e.contains("--steps = 0 is out of range (≥ 1)"), "{e}");
    let e = err_of(&robofft(&["info", file.to_str().unwrap()]));
    assert!(e.contains("is a file; a checkpoint is the directory"), "no hub lookup for a file: {e}");
    let e = err_of(&robofft(&["export", "--run", dir.path().to_str().unwrap(), "--out", dir.path().join("x").to_str().unwrap()]));
    assert!(e.contains("is not a robofft run directory"), "{e}");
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
    for f in ["checkpoints/000004/pretrained_model/trained.safetensors", "checkpoints/000004/training_state/state.safetensors"] {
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

    // A checkpoint holds what the run trained (the expert scope: the action expert and projections) and a
    // reference to the base weights, not a copy of the model.
    let pm = b.join("checkpoints/000004/pretrained_model");
    assert!(!pm.join("model.safetensors").exists());
    let base_bytes = std::fs::metadata(b.join("initial_policy/model.safetensors")).unwrap().len();
    let trained = candle_core::safetensors::load(pm.join("trained.safetensors"), &Device::Cpu).unwrap();
    assert!(trained.keys().all(|k| !k.starts_with("paligemma_with_expert.paligemma.")), "the frozen VLM is not saved");
    let trained_bytes = std::fs::metadata(pm.join("trained.safetensors")).unwrap().len();
    assert!(trained_bytes * 2 < base_bytes, "trained {trained_bytes} bytes of a {base_bytes}-byte model");
    let base: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(pm.join("base_weights.json")).unwrap()).unwrap();
    assert_eq!(base["bytes"].as_u64(), Some(base_bytes));
    let info = ok(&robofft(&["info", pm.to_str().unwrap()]));
    assert!(info.contains("run checkpoint") && info.contains("initial_policy/model.safetensors"), "{info}");
    // The base changed under the run: resume and sampling both refuse, naming the file; restored, both work.
    let w = b.join("initial_policy/model.safetensors");
    let original = std::fs::read(&w).unwrap();
    let mut edited = original.clone();
    let last = edited.len() - 1;
    edited[last] ^= 1; // the high byte of the last float: its value doubled or halved, still finite
    std::fs::write(&w, &edited).unwrap();
    let e = err_of(&robofft(&["finetune", "--resume", b_s, "--set", "rl.iterations=5"]));
    assert!(e.contains("the base weights changed") && e.contains("initial_policy/model.safetensors"), "{e}");
    let inputs_s = inputs.to_str().unwrap();
    let o = dir.path().join("o-x.safetensors");
    let e = err_of(&robofft(&["sample", "--checkpoint", pm.to_str().unwrap(), "--inputs", inputs_s, "--out", o.to_str().unwrap()]));
    assert!(e.contains("changed since this checkpoint was written"), "{e}");
    std::fs::remove_file(&w).unwrap();
    let e = err_of(&robofft(&["sample", "--checkpoint", pm.to_str().unwrap(), "--inputs", inputs_s, "--out", o.to_str().unwrap()]));
    assert!(e.contains("are missing") && e.contains("initial_policy/model.safetensors"), "{e}");
    std::fs::write(&w, &original).unwrap();
    assert_eq!(max_abs_diff(&reference["actions"], &sample(&pm, &o)["actions"]), 0.0);
}

#[test]
fn ctrl_c_saves_the_finished_iteration_and_exits_130() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let run = dir.path().join("run");
    let mut args = small_run_args(run.to_str().unwrap(), quick.to_str().unwrap());
    // Long rollouts: the signal lands in iteration 2's rollout, and iteration 1 — finished, not yet saved — is.
    args.extend(["--set", "rl.iterations=50", "--set", "run.save_every=100", "--set", "rl.rollout.episodes_per_env=150", "--set", "rl.ppo.update_epochs=1"]);
    let child =
        Command::new(env!("CARGO_BIN_EXE_robofft")).args(&args).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped()).spawn().unwrap();
    let t0 = std::time::Instant::now();
    // Wait for the first iteration's metrics, then interrupt.
    while std::fs::read_to_string(run.join("metrics.jsonl")).map(|s| s.lines().count() < 1).unwrap_or(true) {
        assert!(t0.elapsed().as_secs() < 300);
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let out = child.wait_with_output().unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert_eq!(out.status.code(), Some(130), "an interrupted run is no success:\n{stdout}\n{stderr}");
    assert!(stderr.contains("stop requested") && stderr.contains("iteration 1 is saved") && stderr.contains("--resume"), "{stderr}");
    let last: usize = std::fs::read_link(run.join("checkpoints/last")).unwrap().to_str().unwrap().parse().unwrap();
    assert!((1..50).contains(&last), "a checkpoint of the interrupted iteration, not of the end: {last}");
    assert!(run.join(format!("checkpoints/{last:06}/training_state/state.json")).exists());
}

/// `policy.precision = "bf16"`: a run keeps its frozen matrices in bf16 yet saves f32 trainable tensors,
/// resumes to the same end as an uninterrupted bf16 run, and `sample --precision bf16` reads its checkpoint.
#[test]
fn a_bf16_run_trains_saves_f32_masters_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let q = quick.to_str().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let mut args_a = small_run_args(a.to_str().unwrap(), q);
    args_a.extend(["--set", "policy.precision=bf16"]);
    let out = ok(&robofft(&args_a));
    assert!(out.contains("held-out success") || out.contains("done"), "{out}");
    let pm = a.join("checkpoints/000004/pretrained_model");
    let trained = candle_core::safetensors::load(pm.join("trained.safetensors"), &Device::Cpu).unwrap();
    assert!(!trained.is_empty() && trained.values().all(|t| t.dtype() == candle_core::DType::F32), "f32 master weights");
    assert!(std::fs::read_to_string(a.join("config.toml")).unwrap().contains("precision = \"bf16\""));
    // B: 2 iterations, then resumed to 4: the same final tensors as A.
    let mut args_b = small_run_args(b.to_str().unwrap(), q);
    args_b.extend(["--set", "policy.precision=bf16", "--set", "rl.iterations=2"]);
    ok(&robofft(&args_b));
    ok(&robofft(&["finetune", "--resume", b.to_str().unwrap(), "--set", "rl.iterations=4"]));
    let f = "checkpoints/000004/pretrained_model/trained.safetensors";
    assert!(std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(), "the resumed bf16 run ends where the straight one does");
    let inputs = dir.path().join("in.safetensors");
    write_inputs(&inputs, false);
    let o = dir.path().join("o.safetensors");
    ok(&robofft(&["sample", "--precision", "bf16", "--checkpoint", pm.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", o.to_str().unwrap()]));
    // bf16 compute runs the frozen products in bf16: a different (close) result from bf16 storage.
    let o3 = dir.path().join("o3.safetensors");
    ok(&robofft(&[
        "sample",
        "--precision",
        "bf16-compute",
        "--checkpoint",
        pm.to_str().unwrap(),
        "--inputs",
        inputs.to_str().unwrap(),
        "--out",
        o3.to_str().unwrap(),
    ]));
    let (x, y) = (candle_core::safetensors::load(&o, &Device::Cpu).unwrap(), candle_core::safetensors::load(&o3, &Device::Cpu).unwrap());
    let d = (&x["actions"] - &y["actions"]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    assert!(d > 0.0 && d < 0.075, "bf16-compute vs bf16 actions differ by {d}");
    let o2 = dir.path().join("o2.safetensors");
    let e = usage_err_of(&robofft(&[
        "sample",
        "--precision",
        "f16",
        "--checkpoint",
        pm.to_str().unwrap(),
        "--inputs",
        inputs.to_str().unwrap(),
        "--out",
        o2.to_str().unwrap(),
    ]));
    assert!(e.contains("invalid value 'f16' for '--precision <PRECISION>'") && e.contains("[possible values: f32, bf16, bf16-compute]"), "{e}");
}

/// `train_scope = "lora"`: the checkpoint holds the adapters (rank and α as configured) and the small
/// projections, never a base weight; a resumed run ends where a straight one does; the export merges the
/// adapters (no LoRA tensor in the file) and samples the same actions as the run's checkpoint; bad LoRA
/// settings are refused by key.
#[test]
fn a_lora_run_saves_adapters_only_resumes_exactly_and_exports_merged() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let q = quick.to_str().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let lora = ["--set", "rl.train_scope=lora", "--set", "rl.lora.rank=4", "--set", "rl.lora.alpha=8"];
    let mut args_a = small_run_args(a.to_str().unwrap(), q);
    args_a.extend(lora);
    ok(&robofft(&args_a));
    let pm = a.join("checkpoints/000004/pretrained_model");
    let trained = candle_core::safetensors::load(pm.join("trained.safetensors"), &Device::Cpu).unwrap();
    let adapters: Vec<&String> = trained.keys().filter(|k| k.ends_with(".lora_A") || k.ends_with(".lora_B")).collect();
    // Tiny: 2 + 2 layers × 7 linears, two halves each.
    assert_eq!(adapters.len(), 2 * 7 * 4, "{:?}", trained.keys().collect::<Vec<_>>());
    assert!(trained.iter().filter(|(k, _)| k.ends_with(".lora_A")).all(|(_, t)| t.dims()[0] == 4), "rank 4");
    assert!(trained.keys().all(|k| k.contains(".lora_") || !k.starts_with("paligemma_with_expert.")), "no base weight saved: {:?}", trained.keys());
    assert!(trained.keys().any(|k| k == "action_out_proj.weight"), "the projections train too");
    let lj: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(pm.join("lora.json")).unwrap()).unwrap();
    assert_eq!(lj["alpha"].as_f64(), Some(8.0));
    let moved = trained.iter().filter(|(k, _)| k.ends_with(".lora_B")).any(|(_, t)| t.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0);
    assert!(moved, "B starts at zero and must have trained");

    let mut args_b = small_run_args(b.to_str().unwrap(), q);
    args_b.extend(lora);
    args_b.extend(["--set", "rl.iterations=2"]);
    ok(&robofft(&args_b));
    ok(&robofft(&["finetune", "--resume", b.to_str().unwrap(), "--set", "rl.iterations=4"]));
    let f = "checkpoints/000004/pretrained_model/trained.safetensors";
    assert!(std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(), "the resumed LoRA run ends where the straight one does");

    let e = dir.path().join("export");
    ok(&robofft(&["export", "--run", a.to_str().unwrap(), "--out", e.to_str().unwrap(), "--layout", "lerobot"]));
    let exported = candle_core::safetensors::load(e.join("model.safetensors"), &Device::Cpu).unwrap();
    assert!(exported.keys().all(|k| !k.contains("lora")), "the export is a plain checkpoint");
    let inputs = dir.path().join("in.safetensors");
    write_inputs(&inputs, false);
    let (o1, o2) = (dir.path().join("o1.safetensors"), dir.path().join("o2.safetensors"));
    ok(&robofft(&["sample", "--checkpoint", pm.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", o1.to_str().unwrap()]));
    ok(&robofft(&["sample", "--checkpoint", e.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", o2.to_str().unwrap()]));
    let (x1, x2) = (candle_core::safetensors::load(&o1, &Device::Cpu).unwrap(), candle_core::safetensors::load(&o2, &Device::Cpu).unwrap());
    let d = (&x1["actions"] - &x2["actions"]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
    // Both merge W + α/r·B A in f32 the same way (at load, and while exporting): identical.
    assert_eq!(d, 0.0, "export vs run checkpoint actions differ by {d}");

    for (set, want) in [
        ("rl.lora.rank=0", "rl.lora.rank = 0 is out of range"),
        ("rl.lora.dropout=0.1", "rl.lora.dropout = 0.1 is not supported"),
        ("rl.lora.targets=[\"qkv\"]", "`qkv` is not a Gemma linear"),
        ("rl.lora.experts=[\"vision\"]", "`vision` is neither"),
    ] {
        let c = dir.path().join("c");
        let mut args = small_run_args(c.to_str().unwrap(), q);
        args.extend(["--set", "rl.train_scope=lora", "--set", set]);
        let msg = err_of(&robofft(&args));
        assert!(msg.contains(want), "{set}: {msg}");
        assert!(!c.exists(), "a refused config leaves no run directory");
    }
}

/// Full scope: the checkpoint holds every tensor (the token embedding under its tied lm_head name, as the
/// openpi-converted layout stores it) and still reads back: a resume ends where a straight run does, and the
/// export samples what the run checkpoint samples.
#[test]
fn a_full_scope_run_resumes_exactly_and_exports() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let q = quick.to_str().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let full = ["--set", "rl.train_scope=full", "--set", "rl.iterations=2"];
    let mut args_a = small_run_args(a.to_str().unwrap(), q);
    args_a.extend(full);
    ok(&robofft(&args_a));
    let mut args_b = small_run_args(b.to_str().unwrap(), q);
    args_b.extend(full);
    args_b.extend(["--set", "rl.iterations=1"]);
    ok(&robofft(&args_b));
    ok(&robofft(&["finetune", "--resume", b.to_str().unwrap(), "--set", "rl.iterations=2"]));
    let f = "checkpoints/000002/pretrained_model/trained.safetensors";
    assert!(std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(), "the resumed full-scope run ends where the straight one does");
    let e = dir.path().join("export");
    ok(&robofft(&["export", "--run", a.to_str().unwrap(), "--out", e.to_str().unwrap()]));
    let pm = a.join("checkpoints/000002/pretrained_model");
    let inputs = dir.path().join("in.safetensors");
    write_inputs(&inputs, false);
    let (o1, o2) = (dir.path().join("o1.safetensors"), dir.path().join("o2.safetensors"));
    ok(&robofft(&["sample", "--checkpoint", pm.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", o1.to_str().unwrap()]));
    ok(&robofft(&["sample", "--checkpoint", e.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", o2.to_str().unwrap()]));
    assert!(std::fs::read(&o1).unwrap() == std::fs::read(&o2).unwrap(), "export and run checkpoint sample the same actions");
}

/// `robofft study`: arms × seeds as finetune runs of one base config, then the table and the plot; a finished
/// run is kept (the same command again reruns nothing and writes the same table), and a bad study file is
/// refused naming the problem.
/// A study continues a run instead of running it again when that ends exactly where a fresh run would: an
/// interrupted run from its newest checkpoint, and a finished one when `study.iterations` grows (2 → 3 costs 1
/// iteration). A run whose learning rate decays over `rl.iterations` is run again instead (moved aside), since
/// its first iterations would have been taken at other learning rates.
#[test]
fn a_study_continues_interrupted_and_lengthened_runs_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let study = dir.path().join("study.toml");
    write_two_arm_study(&study, "continue", "[0]", 3, 1, "");
    let s = study.to_str().unwrap();
    let study_at =
        |out: &Path, iterations: &str| ok(&robofft(&["study", "--config", s, "--out", out.to_str().unwrap(), "--arms", "RoboFFT", "--iterations", iterations]));
    let (grown, fresh) = (dir.path().join("grown"), dir.path().join("fresh"));
    let first = study_at(&grown, "2");
    assert!(first.contains("1 to run (0 kept)") && !first.contains("continuing"), "{first}");
    let run = grown.join("runs/robofft-s0");
    let before = metrics_without_times(&run);
    let longer = study_at(&grown, "3");
    assert!(longer.contains("continuing") && longer.contains("from its checkpoint at iteration 2 to 3") && longer.contains("1 to run (0 kept)"), "{longer}");
    assert!(!longer.contains("set aside"), "{longer}");
    study_at(&fresh, "3");
    let (grown_metrics, fresh_metrics) = (metrics_without_times(&run), metrics_without_times(&fresh.join("runs/robofft-s0")));
    assert_eq!(&grown_metrics[..before.len()], &before[..], "the first two iterations are the run's own, not rerun");
    assert_eq!(grown_metrics, fresh_metrics, "2 iterations continued to 3 are the 3-iteration run");
    assert_eq!(std::fs::read_to_string(run.join("config.toml")).unwrap(), std::fs::read_to_string(fresh.join("runs/robofft-s0/config.toml")).unwrap());
    let kept = study_at(&grown, "3");
    assert!(kept.contains("0 to run (1 kept)"), "{kept}");

    // A cosine decay over rl.iterations: lengthening the run changes its first iterations' learning rates.
    write_two_arm_study(&study, "continue", "[0]", 3, 1, "");
    std::fs::write(
        &study,
        std::fs::read_to_string(&study).unwrap().replace("\"rl.ppo.micro_batch_size=16\"", "\"rl.ppo.micro_batch_size=16\", \"rl.optim.lr_min_ratio=0.1\""),
    )
    .unwrap();
    let decayed = dir.path().join("decayed");
    study_at(&decayed, "1");
    let again = study_at(&decayed, "2");
    assert!(!again.contains("continuing") && again.contains("[study] set aside: "), "{again}");
}

#[test]
fn study_runs_arms_by_seeds_keeps_finished_runs_and_names_bad_study_files() {
    let dir = tempfile::tempdir().unwrap();
    let study = dir.path().join("study.toml");
    let write = |extra: &str| write_two_arm_study(&study, "test study", "[0, 1]", 1, 1, extra);
    write("");
    let out = dir.path().join("out");
    let (s, o) = (study.to_str().unwrap(), out.to_str().unwrap());
    let first = ok(&robofft(&["study", "--config", s, "--out", o]));
    assert!(first.contains("4 to run (0 kept)"), "{first}");
    let table = std::fs::read_to_string(out.join("study.md")).unwrap();
    for arm in ["| RoboFFT |", "| Flow-SDE |"] {
        assert!(table.contains(arm), "{arm} missing from\n{table}");
    }
    // The update statistics: RoboFFT (KL β 0.05) has a KL to θ_ref, Flow-SDE (β 0) none.
    let stats = table.split("Update statistics").nth(1).unwrap_or_else(|| panic!("no update statistics in\n{table}"));
    let row = |arm: &str| stats.lines().find(|l| l.starts_with(&format!("| {arm} |"))).unwrap_or_else(|| panic!("no {arm} row in\n{stats}"));
    let cells = |l: &str| l.split('|').map(str::trim).filter(|c| !c.is_empty()).skip(1).map(String::from).collect::<Vec<_>>();
    let (r, f) = (cells(row("RoboFFT")), cells(row("Flow-SDE")));
    assert!(r.len() == 4 && r.iter().all(|c| c.parse::<f64>().is_ok_and(f64::is_finite)), "{r:?}");
    assert!(f.len() == 4 && f[3] == "–" && f[0].parse::<f64>().is_ok(), "{f:?}");
    assert!(std::fs::metadata(out.join("curves.png")).unwrap().len() > 10_000, "the plot is written");
    for run in ["robofft-s0", "robofft-s1", "flow_sde-s0", "flow_sde-s1"] {
        assert!(out.join("runs").join(run).join("metrics.jsonl").is_file(), "{run} has its run directory");
    }
    let again = ok(&robofft(&["study", "--config", s, "--out", o]));
    assert!(again.contains("0 to run (4 kept)"), "{again}");
    assert_eq!(std::fs::read_to_string(out.join("study.md")).unwrap(), table, "the kept runs give the same table");
    // An arm whose settings changed runs again; the other arm's runs are kept, and the changed arm's earlier runs
    // are moved aside with their logs, metrics byte for byte, not deleted.
    let old_metrics = std::fs::read(out.join("runs/flow_sde-s0/metrics.jsonl")).unwrap();
    std::fs::write(&study, std::fs::read_to_string(&study).unwrap().replace("rl.preset=arena_flow_sde", "rl.preset=arena_flow_noise")).unwrap();
    let edited = ok(&robofft(&["study", "--config", s, "--out", o]));
    assert!(edited.contains("2 to run (2 kept)") && edited.matches("[study] set aside: ").count() == 2, "{edited}");
    let aside: Vec<String> = std::fs::read_dir(out.join("runs"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.starts_with("flow_sde-s0.superseded-"))
        .collect();
    assert_eq!(aside.len(), 2, "the run directory and its log: {aside:?}");
    let kept = aside.iter().find(|n| !n.ends_with(".log")).unwrap();
    assert_eq!(std::fs::read(out.join("runs").join(kept).join("metrics.jsonl")).unwrap(), old_metrics);
    assert!(out.join("runs/flow_sde-s0/metrics.jsonl").is_file(), "the edited arm ran again");

    write("seeds_typo = 1");
    let err = err_of(&robofft(&["study", "--config", s, "--out", o]));
    assert!(err.contains("unknown field `seeds_typo`") && err.contains("study.toml"), "{err}");
    std::fs::write(&study, std::fs::read_to_string(&study).unwrap().replace("iterations = 1", "iterations = 0").replace("seeds_typo = 1", "")).unwrap();
    let err = err_of(&robofft(&["study", "--config", s, "--out", o]));
    assert!(err.contains("study.iterations = 0"), "{err}");
    write("");
    let err = err_of(&robofft(&["study", "--config", s, "--out", o, "--arms", "Nope"]));
    assert!(err.contains("matches no arm"), "{err}");
}
