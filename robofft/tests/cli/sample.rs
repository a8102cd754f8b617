use super::common::*;

#[test]
fn init_info_sample_and_numpy_reference_parity() {
    let dir = tempfile::tempdir().unwrap();
    // π0 and π0.5 (the reference derives π0.5's adaRMSNorm expert independently), in two layouts each.
    let cases =
        [("tiny", "lerobot", "225.4k", 88), ("tiny", "openpi", "225.4k", 88), ("tiny-pi05", "lerobot", "239.7k", 91), ("tiny-pi05", "openpi", "239.7k", 91)];
    for (preset, layout, n_params, n_tensors) in cases {
        let ck = dir.path().join(format!("{preset}-{layout}"));
        let ck_s = ck.to_str().unwrap();
        ok(&robofft(&["init", "--preset", preset, "--out", ck_s, "--seed", "3", "--layout", layout]));
        let again = robofft(&["init", "--preset", preset, "--out", ck_s]);
        assert!(!again.status.success() && String::from_utf8_lossy(&again.stderr).contains("--force"));

        let info = ok(&robofft(&["info", ck_s]));
        let want_layout = if layout == "openpi" { "(openpi-converted layout)" } else { "(lerobot layout)" };
        assert!(info.contains(want_layout), "{info}");
        assert!(info.contains(&format!("parameters      {n_params} total")) && info.contains(&format!("f32 ×{n_tensors}")), "{info}");
        assert!(info.contains(if preset == "tiny" { "model           π0\n" } else { "model           π0.5\n" }), "{info}");

        let inputs = dir.path().join("inputs.safetensors");
        write_inputs_for(&inputs, true, if preset == "tiny" { 16 } else { 48 });
        let out = dir.path().join(format!("out-{preset}-{layout}.safetensors"));
        ok(&robofft(&["sample", "--checkpoint", ck_s, "--inputs", inputs.to_str().unwrap(), "--out", out.to_str().unwrap()]));
        let got = candle_core::safetensors::load(&out, &Device::Cpu).unwrap();
        assert_eq!(got["actions"].dims(), &[2, 5, 8]);
        assert_eq!(got["velocity"].dims(), &[2, 5, 8]);

        let reference = dir.path().join(format!("ref-{preset}-{layout}.safetensors"));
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
        println!("{preset} {layout}: |Δvelocity|max = {dv:.2e}, |Δactions|max = {da:.2e} (mean |action| {scale:.3})");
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
    let out_file = dir.path().join("out.safetensors");
    let out = robofft(&["sample", "--checkpoint", ck.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", out_file.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("`state`") && err.contains("inputs.safetensors"), "{err}");

    m.insert("state".into(), Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap());
    candle_core::safetensors::save(&m, &inputs).unwrap();
    let out = robofft(&["sample", "--checkpoint", ck.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", out_file.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("`state` has shape [2, 3], expected [2, 8]"), "{err}");

    // Values that pass the parser but not the range, and inputs the model cannot take: each a named error.
    let good = dir.path().join("good.safetensors");
    let mut m = write_inputs(&good, false);
    let (c, g, o) = (ck.to_str().unwrap(), good.to_str().unwrap(), out_file.to_str().unwrap());
    let refused = |extra: &[&str], want: &str| {
        let mut args = vec!["sample", "--checkpoint", c, "--inputs", g, "--out", o];
        args.extend_from_slice(extra);
        let out = robofft(&args);
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(1), "{extra:?}: an error exit, not a panic or abort: {err}");
        assert!(err.contains(want), "{extra:?}: expected `{want}` in: {err}");
        assert!(!out_file.exists(), "{extra:?}: nothing written");
    };
    refused(&["--eta", "-1", "--sampler", "sde"], "--eta = -1 is out of range");
    refused(&["--steps", "0"], "--steps = 0 is out of range (1 to 1000)");
    refused(&["--steps", "100000000"], "--steps = 100000000 is out of range");
    let inputs_with = |key: &str, t: Tensor| {
        let mut m2 = m.clone();
        m2.insert(key.to_string(), t);
        candle_core::safetensors::save(&m2, &good).unwrap();
    };
    inputs_with("state", Tensor::new(&[[f32::NAN; 8], [0.0; 8]], &Device::Cpu).unwrap());
    refused(&[], "input `state` holds NaN");
    inputs_with("tokens", Tensor::new(&[[-1f32; 16], [0.0; 16]], &Device::Cpu).unwrap());
    refused(&[], "`tokens` must hold whole ids in [0, 1024) (found min -1");
    inputs_with("x_t", Tensor::zeros((2, 3, 8), DType::F32, &Device::Cpu).unwrap());
    inputs_with("time", Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap());
    m.insert("x_t".into(), Tensor::zeros((2, 3, 8), DType::F32, &Device::Cpu).unwrap());
    m.insert("time".into(), Tensor::zeros(2, DType::F32, &Device::Cpu).unwrap());
    candle_core::safetensors::save(&m, &good).unwrap();
    refused(&[], "`x_t` must be [2, 5, 8]");
    m.remove("x_t");
    m.remove("time");
    for k in ["images", "image_masks", "tokens", "token_masks", "state"] {
        let t = m[k].narrow(0, 0, 0).unwrap();
        m.insert(k.into(), t);
    }
    candle_core::safetensors::save(&m, &good).unwrap();
    refused(&[], "B ≥ 1");
    // A batch that cannot fit in memory is refused before any work, with the largest that would.
    candle_core::safetensors::save(&write_inputs(&good, false), &good).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_robofft"))
        .args(["sample", "--checkpoint", c, "--inputs", g, "--out", o])
        .env("ROBOFFT_MEMORY_GIB", "0.0000001")
        .output()
        .unwrap();
    let e = err_of(&out);
    // Not even one observation fits: it says so (issue #22: it used to say "at most about 0 per call").
    assert!(e.contains("even one observation needs about") && !e.contains("at most about 0"), "{e}");
    // An existing --out is kept unless --force.
    std::fs::write(&out_file, b"keep me").unwrap();
    let out = robofft(&["sample", "--checkpoint", c, "--inputs", inputs.to_str().unwrap(), "--out", o]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("already exists; pass --force"));
    assert_eq!(std::fs::read(&out_file).unwrap(), b"keep me");

    let out = robofft(&["info", dir.path().join("nope").to_str().unwrap()]);
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("nope"));
    // A corrupt weights file is an error, never a panic.
    std::fs::write(ck.join("model.safetensors"), b"\x10\x00\x00\x00\x00\x00\x00\x00{\"a\":").unwrap();
    let out = robofft(&["info", ck.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("truncated or corrupt"), "{err}");
}

/// `bench device` (what `scripts/bench_gpu.sh` runs first on a GPU): against itself the CPU agrees exactly for
/// both variants and all three precisions, forward (6 rows) and every trainable tensor's gradient in three
/// scopes (18 rows); a build without `cuda` says how to get one instead of running.
#[test]
fn bench_device_compares_a_device_with_the_cpu() {
    let out = ok(&robofft(&["bench", "device", "--device", "cpu"]));
    assert_eq!(out.lines().filter(|l| l.trim_end().ends_with(" ok")).count(), 6 + 18, "{out}");
    assert!(out.contains("tiny-pi05") && out.contains("bf16"), "{out}");
    if !cfg!(feature = "cuda") {
        let e = err_of(&robofft(&["bench", "device", "--device", "cuda"]));
        assert!(e.contains("--features cuda"), "{e}");
    }
}
