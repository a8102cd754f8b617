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
    (a.to_dtype(DType::F64).unwrap() - b.to_dtype(DType::F64).unwrap()).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f64>().unwrap()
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
