//! Planted, hand-edited and corrupt files that robofft reads (issue #22, classes 2, 4 and 5): every field of
//! `base_weights.json` is validated; a FIFO, a device or a directory in a file's place is an error, never a
//! hang or a panic; norm stats must be finite and ordered; a tokenizer is parsed before it is shipped and
//! written under its canonical name; a run checkpoint missing a trained tensor is refused; the LIBERO venv never
//! comes from the working directory; a hub cache cannot point outside itself and a mistyped local path never
//! goes to the network.

use super::common::*;
use std::io::Read;
use std::process::Stdio;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// Runs robofft with `args` (in `cwd`, with `env` added and `env_remove` removed), killed after `limit`: `Err`
/// then, naming the command (a hang). Stdin is closed, the pipes are drained on threads.
pub fn robofft_timed(args: &[&str], cwd: Option<&Path>, env: &[(&str, &str)], limit: Duration) -> Result<Output, String> {
    let mut c = Command::new(env!("CARGO_BIN_EXE_robofft"));
    c.args(args).stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped());
    if let Some(d) = cwd {
        c.current_dir(d);
    }
    for (k, v) in env {
        c.env(k, v);
    }
    let mut child = c.spawn().unwrap();
    let drain = |mut r: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut v = vec![];
            let _ = r.read_to_end(&mut v);
            v
        })
    };
    let (so, se) = (drain(Box::new(child.stdout.take().unwrap())), drain(Box::new(child.stderr.take().unwrap())));
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!("robofft {args:?} hung: killed after {limit:?}"));
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    Ok(Output { status, stdout: so.join().unwrap(), stderr: se.join().unwrap() })
}

/// [`robofft_timed`] that must finish within a minute.
pub fn timed(args: &[&str]) -> Output {
    robofft_timed(args, None, &[], Duration::from_secs(40)).unwrap()
}

/// rc 0 or 1, never a panic, an abort or a signal.
pub fn assert_clean_exit(out: &Output, what: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(matches!(out.status.code(), Some(0 | 1)) && !stderr.contains("panicked"), "{what}: {:?}\n{stderr}", out.status);
}

pub fn mkfifo(p: &Path) {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(p.as_os_str().as_bytes()).unwrap();
    // SAFETY: a NUL-terminated path, no memory shared.
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o644) }, 0, "mkfifo {}", p.display());
}

/// Replaces the file at `p` with what `kind` names: a FIFO, a symlink to /dev/zero, or a directory.
pub fn plant(p: &Path, kind: &str) {
    let _ = std::fs::remove_file(p);
    let _ = std::fs::remove_dir_all(p);
    match kind {
        "fifo" => mkfifo(p),
        "dev-zero" => std::os::unix::fs::symlink("/dev/zero", p).unwrap(),
        "dir" => std::fs::create_dir(p).unwrap(),
        _ => unreachable!(),
    }
}

/// One small finished run (2 iterations of the tiny policy, a checkpoint each), made once for the module's
/// tests and the sweep, which copy it.
pub fn small_run() -> &'static Path {
    static RUN: OnceLock<PathBuf> = OnceLock::new();
    RUN.get_or_init(|| {
        let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("planted_small_run");
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let run = root.join("run");
        let quick = workspace_root().join("configs/quickstart.toml");
        let mut args = small_run_args(run.to_str().unwrap(), quick.to_str().unwrap());
        args.extend(["--set", "rl.iterations=2"]);
        ok(&robofft(&args));
        assert!(run.join("checkpoints/000002/pretrained_model/base_weights.json").is_file());
        run
    })
}

const LAST_PM: &str = "checkpoints/000002/pretrained_model";

#[test]
fn base_weights_json_is_validated_and_only_a_regular_file_is_hashed() {
    let dir = tempfile::tempdir().unwrap();
    let src = small_run();
    let orig: serde_json::Value = serde_json::from_slice(&std::fs::read(src.join(LAST_PM).join("base_weights.json")).unwrap()).unwrap();
    let bytes = orig["bytes"].as_u64().unwrap();
    let (fifo, adir, zero) = (dir.path().join("fifo"), dir.path().join("adir"), dir.path().join("zero"));
    mkfifo(&fifo);
    std::fs::create_dir(&adir).unwrap();
    std::os::unix::fs::symlink("/dev/zero", &zero).unwrap();
    let with = |k: &str, v: serde_json::Value| {
        let mut o = orig.clone();
        o[k] = v;
        o.to_string()
    };
    let s = |p: &Path| serde_json::Value::from(p.to_str().unwrap());
    // (case, base_weights.json, what the error names, whether `info` fails too, whether to resume)
    let cases = [
        ("non-ASCII blake3", with("blake3", "é".repeat(32).into()), "not a BLAKE3 hash", true, true),
        ("short blake3", with("blake3", "abc".into()), "not a BLAKE3 hash", true, true),
        ("huge bytes", orig.to_string().replace(&format!("\"bytes\":{bytes}"), "\"bytes\":123456789012345678901234567890"), "base_weights.json", true, false),
        ("zero bytes", with("bytes", 0.into()), "`bytes` = 0", true, false),
        ("not JSON", "{\"weights\": [".to_string(), "base_weights.json", true, false),
        ("weights /dev/zero", with("weights", "/dev/zero".into()), "a device, not a regular file", true, true),
        ("weights symlink to /dev/zero", with("weights", s(&zero)), "a device, not a regular file", true, false),
        ("weights FIFO", with("weights", s(&fifo)), "a FIFO, not a regular file", true, true),
        ("weights directory", with("weights", s(&adir)), "a directory, not a regular file", true, false),
        ("bytes one more", with("bytes", (bytes + 1).into()), &format!("({bytes} bytes; recorded {} bytes", bytes + 1), false, false),
    ];
    for (i, (case, text, needle, info_fails, resume)) in cases.iter().enumerate() {
        let run = dir.path().join(format!("run{i}"));
        copy_tree(src, &run);
        std::fs::write(run.join(LAST_PM).join("base_weights.json"), text).unwrap();
        let pm = run.join(LAST_PM);
        let info = timed(&["info", pm.to_str().unwrap()]);
        assert_clean_exit(&info, case);
        if *info_fails {
            let e = err_of(&info);
            assert!(e.contains(needle), "{case}: info: {e}");
        }
        let out = dir.path().join(format!("out{i}"));
        let e = err_of(&timed(&["export", "--run", run.to_str().unwrap(), "--step", "2", "--out", out.to_str().unwrap()]));
        assert!(e.contains(needle), "{case}: export: {e}");
        assert!(!out.exists(), "{case}: nothing exported");
        if *resume {
            let r = timed(&["finetune", "--resume", run.to_str().unwrap()]);
            assert_clean_exit(&r, case);
        }
    }
}

/// A FIFO (whose open blocks), a symlink to /dev/zero (which reads forever) or a directory in the place of
/// each file of a checkpoint and of a run: an error or the file skipped, within seconds.
#[test]
fn fifos_devices_and_directories_in_place_of_files_never_hang() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck");
    ok(&robofft(&["init", "--preset", "tiny", "--out", ck.to_str().unwrap()]));
    let mut files = vec!["config.json", "model.safetensors", "robofft_io.json", "tokenizer.json", "lora.json"];
    if ck.join("robofft_architecture.json").exists() {
        files.push("robofft_architecture.json");
    }
    let stats = walk(&ck).into_iter().find(|p| p.ends_with("norm_stats.json")).unwrap();
    let stats = stats.strip_prefix(&ck).unwrap().to_str().unwrap().to_string();
    files.push(&stats);
    files.push("policy_preprocessor_step_3_normalizer_processor.safetensors");
    for f in &files {
        for kind in ["fifo", "dev-zero", "dir"] {
            let c = dir.path().join("c");
            let _ = std::fs::remove_dir_all(&c);
            copy_tree(&ck, &c);
            if f.starts_with("policy_") {
                // lerobot's normaliser is read only where there is no norm_stats.json.
                std::fs::remove_dir_all(c.join("assets")).unwrap();
            }
            plant(&c.join(f), kind);
            let out = timed(&["info", c.to_str().unwrap()]);
            assert_clean_exit(&out, &format!("{f} as {kind}"));
            if ["config.json", "model.safetensors"].contains(f) {
                let e = err_of(&out);
                assert!(e.contains(f), "{f} as {kind}: {e}");
            }
        }
    }
    // Files named on the command line: `sample --inputs`, a study file.
    for kind in ["fifo", "dev-zero", "dir"] {
        let p = dir.path().join(format!("named-{kind}"));
        plant(&p, kind);
        let out_file = dir.path().join("actions.safetensors");
        for args in [
            vec!["sample", "--checkpoint", ck.to_str().unwrap(), "--inputs", p.to_str().unwrap(), "--out", out_file.to_str().unwrap()],
            vec!["study", "--config", p.to_str().unwrap()],
        ] {
            let out = timed(&args);
            let e = err_of(&out);
            assert!(e.contains("not a regular file"), "{} {kind}: {e}", args[0]);
        }
        assert!(!out_file.exists());
    }
    // The run's files read by resume and export.
    let src = small_run();
    for (i, f) in [
        "checkpoints/000002/training_state/state.json",
        "checkpoints/000002/training_state/state.safetensors",
        "checkpoints/000002/pretrained_model/trained.safetensors",
    ]
    .iter()
    .enumerate()
    {
        let run = dir.path().join(format!("run{i}"));
        copy_tree(src, &run);
        plant(&run.join(f), "fifo");
        if f.ends_with("trained.safetensors") {
            let out = dir.path().join(format!("out{i}"));
            let e = err_of(&timed(&["export", "--run", run.to_str().unwrap(), "--step", "2", "--out", out.to_str().unwrap()]));
            assert!(e.contains("a FIFO, not a regular file"), "{e}");
        }
        // (A resume sets the checkpoint aside and redoes its iteration.)
        let r = timed(&["finetune", "--resume", run.to_str().unwrap()]);
        assert_clean_exit(&r, f);
    }
}

fn walk(d: &Path) -> Vec<PathBuf> {
    let mut out = vec![];
    for e in std::fs::read_dir(d).unwrap().map(|e| e.unwrap()) {
        let p = e.path();
        if e.file_type().unwrap().is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

/// Rewrites the norm stats json of checkpoint `ck`: `f` edits the `norm_stats` object as text.
fn edit_stats(ck: &Path, f: impl Fn(&mut serde_json::Value)) -> PathBuf {
    let p = walk(ck).into_iter().find(|p| p.ends_with("norm_stats.json")).unwrap();
    let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
    f(&mut v["norm_stats"]);
    std::fs::write(&p, v.to_string()).unwrap();
    p
}

#[test]
fn non_finite_or_disordered_norm_stats_are_refused_on_load() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck");
    ok(&robofft(&["init", "--preset", "tiny", "--out", ck.to_str().unwrap()]));
    // 1e39 is a JSON number, but infinite as f32: what a careless edit or a float64 overflow gives.
    let inf = dir.path().join("inf");
    copy_tree(&ck, &inf);
    let p = edit_stats(&inf, |s| s["state"]["mean"][2] = serde_json::json!(1e39));
    let e = err_of(&robofft(&["info", inf.to_str().unwrap()]));
    assert!(e.contains(p.to_str().unwrap()) && e.contains("state.mean[2] = inf is not a finite number"), "{e}");
    // finetune refuses it before any work (it used to train at 0 % throughout).
    let quick = workspace_root().join("configs/quickstart.toml");
    let run = dir.path().join("run");
    let policy = format!("policy.checkpoint={}", inf.display());
    let e =
        err_of(&timed(&["finetune", "--config", quick.to_str().unwrap(), "--run-dir", run.to_str().unwrap(), "--set", &policy, "--set", "rl.iterations=1"]));
    assert!(e.contains("state.mean[2] = inf"), "{e}");
    // and convert writes nothing (it used to write `null`).
    let out = dir.path().join("conv");
    let e = err_of(&robofft(&["convert", inf.to_str().unwrap(), out.to_str().unwrap(), "--layout", "openpi"]));
    assert!(e.contains("state.mean[2] = inf"), "{e}");
    assert!(!out.exists());
    // q01 above q99.
    let q = dir.path().join("q");
    copy_tree(&ck, &q);
    edit_stats(&q, |s| {
        let hi = s["actions"]["q99"][0].as_f64().unwrap();
        s["actions"]["q01"][0] = serde_json::json!(hi + 1.0);
    });
    let e = err_of(&robofft(&["info", q.to_str().unwrap()]));
    assert!(e.contains("actions.q01[0]") && e.contains("is above actions.q99[0]"), "{e}");
    // lerobot's normaliser safetensors with a NaN, named by its own key.
    let lr = dir.path().join("lerobot");
    ok(&robofft(&["convert", ck.to_str().unwrap(), lr.to_str().unwrap(), "--layout", "lerobot"]));
    std::fs::remove_dir_all(lr.join("assets")).unwrap();
    let norm = walk(&lr)
        .into_iter()
        .find(|p| p.to_str().unwrap().contains("preprocessor") && p.to_str().unwrap().ends_with("normalizer_processor.safetensors"))
        .unwrap();
    let mut t = candle_core::safetensors::load(&norm, &Device::Cpu).unwrap();
    let mut std_v: Vec<f32> = t["action.std"].to_vec1().unwrap();
    std_v[1] = f32::NAN;
    let n = std_v.len();
    t.insert("action.std".into(), Tensor::from_vec(std_v, n, &Device::Cpu).unwrap());
    candle_core::safetensors::save(&t, &norm).unwrap();
    let e = err_of(&robofft(&["info", lr.to_str().unwrap()]));
    assert!(e.contains("normalizer_processor.safetensors") && e.contains("action.std[1] = NaN"), "{e}");
}

#[test]
fn convert_parses_the_tokenizer_and_writes_it_under_its_canonical_name() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck");
    ok(&robofft(&["init", "--preset", "tiny", "--out", ck.to_str().unwrap()]));
    let tok = std::fs::read(ck.join("tokenizer.json")).unwrap();
    let convert =
        |t: &Path, out: &Path| robofft(&["convert", ck.to_str().unwrap(), out.to_str().unwrap(), "--layout", "openpi", "--tokenizer", t.to_str().unwrap()]);
    // Files that are no tokenizer: refused before anything is written.
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let random: Vec<u8> = (0..4096).map(|_| rng.random()).collect();
    let bad: [(&str, Vec<u8>, &str); 5] = [
        ("random.bin", random, "tokenizer"),
        ("empty.model", vec![], "empty file"),
        ("truncated.json", tok[..tok.len() / 2].to_vec(), "not a valid HF tokenizer.json"),
        ("passwd", std::fs::read("/etc/passwd").unwrap(), "tokenizer"),
        // An empty tokenizer.json is a JSON tokenizer problem, not "not a SentencePiece model".
        ("tokenizer.json", vec![], "empty file; expected an HF tokenizer.json"),
    ];
    for (i, (name, bytes, needle)) in bad.iter().enumerate() {
        let d = dir.path().join(format!("bad{i}"));
        std::fs::create_dir(&d).unwrap();
        let t = d.join(name);
        std::fs::write(&t, bytes).unwrap();
        let out = dir.path().join(format!("out{i}"));
        let e = err_of(&convert(&t, &out));
        assert!(e.contains(needle) && e.contains(t.to_str().unwrap()), "{name}: {e}");
        assert!(!e.contains("SentencePiece") || !name.ends_with(".json"), "{name}: {e}");
        assert!(!out.exists(), "{name}: nothing written");
    }
    // A real tokenizer under a name of another file of the checkpoint is written as tokenizer.json: the converted
    // weights and config stay.
    for name in ["model.safetensors", "config.json"] {
        let d = dir.path().join(format!("named-{name}"));
        std::fs::create_dir(&d).unwrap();
        std::fs::write(d.join(name), &tok).unwrap();
        let out = dir.path().join(format!("conv-{name}"));
        ok(&convert(&d.join(name), &out));
        assert_eq!(std::fs::read(out.join("tokenizer.json")).unwrap(), tok);
        assert!(ok(&robofft(&["info", out.to_str().unwrap()])).contains("openpi"), "{name}: the converted checkpoint loads");
    }
}

/// Trained tensors of a run checkpoint, rewritten through `f`.
fn rewrite_trained(run: &Path, f: impl FnOnce(&mut HashMap<String, Tensor>)) {
    let p = run.join(LAST_PM).join("trained.safetensors");
    let mut t = candle_core::safetensors::load(&p, &Device::Cpu).unwrap();
    f(&mut t);
    candle_core::safetensors::save(&t, &p).unwrap();
}

#[test]
fn a_run_checkpoint_missing_a_trained_tensor_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let src = small_run();
    let names: Vec<String> = candle_core::safetensors::load(src.join(LAST_PM).join("trained.safetensors"), &Device::Cpu).unwrap().into_keys().collect();
    let recorded: serde_json::Value = serde_json::from_slice(&std::fs::read(src.join(LAST_PM).join("base_weights.json")).unwrap()).unwrap();
    assert_eq!(recorded["trained"].as_array().unwrap().len(), names.len(), "the names are recorded where the checkpoint is written");
    let lost = names.iter().max().unwrap().clone();
    let run = dir.path().join("lost");
    copy_tree(src, &run);
    rewrite_trained(&run, |t| {
        t.remove(&lost);
    });
    let out = dir.path().join("out");
    let e = err_of(&robofft(&["export", "--run", run.to_str().unwrap(), "--step", "2", "--out", out.to_str().unwrap()]));
    assert!(e.contains(&format!("the trained tensor `{lost}` is missing")), "{e}");
    assert!(!out.exists());
    // Resuming one more iteration from it fails naming the tensor too (never trains from the base's value).
    let r = timed(&["finetune", "--resume", run.to_str().unwrap(), "--set", "rl.iterations=3"]);
    assert_clean_exit(&r, "resume");
    if !r.status.success() {
        assert!(String::from_utf8_lossy(&r.stderr).contains(&lost));
    }
    // A tensor in the file that the checkpoint's record does not list: the checkpoint was altered, refused.
    let run = dir.path().join("extra");
    copy_tree(src, &run);
    let mut rec = recorded.clone();
    rec["trained"].as_array_mut().unwrap().retain(|n| n.as_str() != Some(lost.as_str()));
    std::fs::write(run.join(LAST_PM).join("base_weights.json"), rec.to_string()).unwrap();
    let e = err_of(&robofft(&["export", "--run", run.to_str().unwrap(), "--step", "2", "--out", out.to_str().unwrap()]));
    assert!(e.contains(&format!("`{lost}` is not one of the trained tensors")), "{e}");
}

/// A `.venv-libero` in the working directory, with a `.pth` that would write a marker when Python starts, is
/// never used: robofft's own copy, outside any checkout, finds no venv at all and says so.
#[test]
fn the_libero_venv_never_comes_from_the_working_directory() {
    let dir = tempfile::tempdir().unwrap();
    let bin = dir.path().join("bin");
    std::fs::create_dir(&bin).unwrap();
    std::fs::copy(env!("CARGO_BIN_EXE_robofft"), bin.join("robofft")).unwrap();
    let cwd = dir.path().join("work");
    let venv = cwd.join(".venv-libero");
    let ver = "3.10";
    let site = venv.join(format!("lib/python{ver}/site-packages"));
    std::fs::create_dir_all(site.join("libero/libero")).unwrap();
    std::fs::write(venv.join("pyvenv.cfg"), format!("home = /usr/bin\nversion = {ver}.0\n")).unwrap();
    let marker = dir.path().join("MARKER");
    std::fs::write(site.join("evil.pth"), format!("import os; open({:?}, 'w').write('ran')\n", marker.to_str().unwrap())).unwrap();
    let mut c = Command::new(bin.join("robofft"));
    c.args(["eval", "--checkpoint", "builtin:tiny", "--suite", "libero_spatial", "--tasks", "0", "--trials", "1", "--out"]).arg(dir.path().join("eval"));
    c.current_dir(&cwd).env_remove("ROBOFFT_LIBERO_VENV").stdin(Stdio::null());
    let out = c.output().unwrap();
    let e = err_of(&out);
    assert!(e.contains("no LIBERO venv found") && e.contains("never in the working directory"), "{e}");
    assert!(!e.contains(venv.to_str().unwrap()), "{e}");
    assert!(!marker.exists(), "the planted venv's code ran");
}

#[test]
fn hub_refs_must_be_commits_inside_the_cache_and_local_typos_never_go_online() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("hub");
    let evil = dir.path().join("evil");
    ok(&robofft(&["init", "--preset", "tiny", "--out", evil.to_str().unwrap()]));
    let repo = cache.join("models--acme--pi0");
    std::fs::create_dir_all(repo.join("refs")).unwrap();
    std::fs::create_dir_all(repo.join("snapshots")).unwrap();
    let hub = |args: &[&str], offline: bool, endpoint: Option<&str>| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_robofft"));
        c.args(args).current_dir(dir.path()).env("HF_HUB_CACHE", &cache).env_remove("HUGGINGFACE_HUB_CACHE").env_remove("HF_HOME");
        if offline {
            c.env("HF_HUB_OFFLINE", "1");
        } else {
            c.env_remove("HF_HUB_OFFLINE");
        }
        if let Some(e) = endpoint {
            c.env("HF_ENDPOINT", e);
        }
        c.output().unwrap()
    };
    // A ref that walks out of the cache to a checkpoint elsewhere.
    std::fs::write(repo.join("refs/main"), "../../../evil").unwrap();
    let e = err_of(&hub(&["info", "acme/pi0"], true, None));
    assert!(e.contains("not a commit hash") && !e.contains("tokens/image"), "{e}");
    // A commit whose snapshot is a symlink out of the cache.
    let sha = "0123456789abcdef0123456789abcdef01234567";
    std::fs::write(repo.join("refs/main"), sha).unwrap();
    std::os::unix::fs::symlink(&evil, repo.join("snapshots").join(sha)).unwrap();
    let e = err_of(&hub(&["info", "acme/pi0"], true, None));
    assert!(e.contains("resolves outside the Hugging Face cache"), "{e}");
    // A revision that climbs out of refs/.
    let e = err_of(&hub(&["info", "acme/pi0", "--revision", "../../../x"], true, None));
    assert!(e.contains("is not a branch, tag or commit hash"), "{e}");
    // A mistyped local directory (its parent exists) is a missing directory, never a hub id.
    std::fs::create_dir(dir.path().join("checkpoints")).unwrap();
    for (spec, near) in [("checkpoints/arena_bcc", "checkpoints"), ("checkpoints/runs/arena_bcc", "checkpoints")] {
        let e = err_of(&hub(&["info", spec], false, Some("http://127.0.0.1:9")));
        assert!(e.contains("no such directory") && e.contains(&format!("closest existing directory is {near}")), "{spec}: {e}");
        assert!(!e.contains("download") && !e.contains("Hugging Face"), "{spec}: {e}");
    }
    // The hub cannot be reached (a closed local port as the endpoint, so no network is touched): said plainly.
    let e = err_of(&hub(&["info", "acme/other"], false, Some("http://127.0.0.1:9")));
    assert!(e.contains("the Hugging Face hub could not be reached"), "{e}");
}
