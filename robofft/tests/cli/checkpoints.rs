use super::common::*;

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

/// A hub on loopback answering the model-info API for one gated repo: 200 with its file list for the right
/// bearer token, 401 otherwise. Records each request's path and Authorization header.
struct LoopbackHub {
    port: u16,
    seen: std::sync::Arc<std::sync::Mutex<Vec<Request>>>,
}

/// A request's path and Authorization header.
type Request = (String, Option<String>);

impl LoopbackHub {
    fn start(token: &'static str) -> Self {
        use std::io::{BufRead, Write};
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let log = seen.clone();
        std::thread::spawn(move || {
            for conn in listener.incoming() {
                let Ok(mut conn) = conn else { continue };
                let mut reader = std::io::BufReader::new(conn.try_clone().unwrap());
                let (mut path, mut auth) = (String::new(), None);
                let mut line = String::new();
                while reader.read_line(&mut line).is_ok_and(|n| n > 0) && line != "\r\n" {
                    if path.is_empty() {
                        path = line.split_whitespace().nth(1).unwrap_or("").to_string();
                    } else if let Some((k, v)) = line.split_once(':') {
                        if k.eq_ignore_ascii_case("authorization") {
                            auth = Some(v.trim().to_string());
                        }
                    }
                    line.clear();
                }
                let good = auth.as_deref() == Some(&format!("Bearer {token}"));
                log.lock().unwrap().push((path, auth));
                let (status, body) = if good {
                    ("200 OK", r#"{"sha":"0123456789abcdef0123456789abcdef01234567","siblings":[{"rfilename":"README.md"}]}"#)
                } else {
                    ("401 Unauthorized", r#"{"error":"Access to model acme/gated is restricted."}"#)
                };
                let _ =
                    write!(conn, "HTTP/1.1 {status}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}", body.len());
            }
        });
        Self { port, seen }
    }
    fn take(&self) -> Vec<Request> {
        std::mem::take(&mut self.seen.lock().unwrap())
    }
}

/// `HF_TOKEN` (and the file at `HF_TOKEN_PATH`) reach the hub as huggingface_hub sends them; without a token
/// the gated repo answers 401; `HF_HUB_OFFLINE` in any of huggingface_hub's spellings sends no request at all.
#[test]
fn hf_token_reaches_a_loopback_hub_and_offline_sends_nothing() {
    let hub = LoopbackHub::start("hf_loopback_secret");
    let dir = tempfile::tempdir().unwrap();
    let endpoint = format!("http://127.0.0.1:{}", hub.port);
    let info = |vars: &[(&str, &str)]| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_robofft"));
        c.args(["info", "acme/gated"]).env("HF_ENDPOINT", &endpoint).env("HF_HOME", dir.path().join("home")).env("HF_HUB_CACHE", dir.path().join("cache"));
        for k in ["HF_TOKEN", "HF_TOKEN_PATH", "HF_HUB_OFFLINE", "HUGGINGFACE_HUB_CACHE", "HTTPS_PROXY", "HTTP_PROXY", "ALL_PROXY", "https_proxy", "http_proxy"]
        {
            c.env_remove(k);
        }
        for (k, v) in vars {
            c.env(k, v);
        }
        err_of(&c.output().unwrap())
    };
    // The token authorises the request: the hub answers with the repo's files (no weights among them).
    let e = info(&[("HF_TOKEN", "hf_loopback_secret")]);
    assert!(e.contains("has no model.safetensors (files: README.md)"), "{e}");
    let seen = hub.take();
    assert!(
        !seen.is_empty() && seen.iter().all(|(p, a)| p.starts_with("/api/models/acme/gated") && a.as_deref() == Some("Bearer hf_loopback_secret")),
        "{seen:?}"
    );
    // HF_TOKEN_PATH names the token file when HF_TOKEN is unset.
    let file = dir.path().join("token");
    std::fs::write(&file, "hf_loopback_secret\n").unwrap();
    let e = info(&[("HF_TOKEN_PATH", file.to_str().unwrap())]);
    assert!(e.contains("files: README.md"), "{e}");
    assert!(hub.take().iter().all(|(_, a)| a.as_deref() == Some("Bearer hf_loopback_secret")));
    // No token: the hub refuses, and the message says so.
    let e = info(&[]);
    assert!(e.contains("no public repo acme/gated") && e.contains("401"), "{e}");
    assert!(hub.take().iter().all(|(_, a)| a.is_none()), "no Authorization header without a token");
    // Offline: nothing is sent, whatever the spelling.
    for v in ["1", "ON", "yes", "True"] {
        let e = info(&[("HF_HUB_OFFLINE", v), ("HF_TOKEN", "hf_loopback_secret")]);
        assert!(e.contains("HF_HUB_OFFLINE is set"), "{v}: {e}");
    }
    std::thread::sleep(std::time::Duration::from_millis(200));
    assert_eq!(hub.take(), vec![], "HF_HUB_OFFLINE sent a request");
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

    // A wider action expert on the checkpoint's VLM (the sizes study's starts): the MLP scales with the width.
    let w = d("w");
    let out = ok(&robofft(&[
        "pretrain",
        "--init",
        init.to_str().unwrap(),
        "--expert-width",
        "64",
        "--out",
        &w,
        "--steps",
        "3",
        "--demos",
        "4",
        "--eval-episodes",
        "0",
    ]));
    assert!(out.contains("carrying π0 (action expert 32×64) into π0 (action expert 64×128)"), "{out}");
    let arch: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(Path::new(&w).join("robofft_architecture.json")).unwrap()).unwrap();
    assert_eq!((arch["action_expert"]["width"].as_u64(), arch["action_expert"]["mlp_dim"].as_u64()), (Some(64), Some(128)), "{arch}");
    assert_eq!(arch["paligemma"]["width"].as_u64(), Some(64));
    let info = ok(&robofft(&["info", &w]));
    assert!(info.contains("action expert   Gemma width 64, depth 2, mlp 128"), "{info}");
    for (flag, v, want) in [("--expert-width", "63", "--expert-width = 63 is out of range"), ("--expert-mlp-dim", "0", "--expert-mlp-dim = 0 is out of range")]
    {
        let e = err_of(&robofft(&["pretrain", "--init", init.to_str().unwrap(), flag, v, "--out", &d("p3"), "--steps", "3"]));
        assert!(e.contains(want), "{e}");
    }
}

/// Messages that help: a checkpoint whose sizes do not match its weights says which architecture was
/// assumed and how to fix it in a screenful, not a dump of every key; a broken config.json is an error even
/// beside robofft_architecture.json.
#[test]
fn checkpoint_errors_are_short_and_say_what_to_do() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck");
    ok(&robofft(&["init", "--out", ck.to_str().unwrap()]));
    std::fs::remove_file(ck.join("robofft_architecture.json")).unwrap();
    let e = err_of(&robofft(&["info", ck.to_str().unwrap()]));
    assert!(e.lines().count() < 40, "{} lines:\n{e}", e.lines().count());
    assert!(e.contains("the architecture assumed") && e.contains("SigLIP width 1152") && e.contains("robofft_architecture.json") && e.contains("… and"), "{e}");
    let ck2 = dir.path().join("ck2");
    ok(&robofft(&["init", "--out", ck2.to_str().unwrap()]));
    std::fs::write(ck2.join("config.json"), "{not json").unwrap();
    let e = err_of(&robofft(&["info", ck2.to_str().unwrap()]));
    assert!(e.contains("config.json: bad config: not JSON"), "{e}");
    // An OS error is reported once (it used to be repeated by the error chain).
    std::fs::remove_file(ck.join("model.safetensors")).unwrap();
    let e = err_of(&robofft(&["info", ck.to_str().unwrap()]));
    assert_eq!(e.matches("model weights not found").count(), 1, "{e}");
}

/// `robofft convert` between the layouts, for π0 and π0.5: the actions `robofft sample` gives are the same
/// bits before and after a lerobot → openpi → lerobot round trip (f32), the conventions travel (an RLinf-style
/// LIBERO asset keeps its id, so the delta convention still applies), and lerobot's processor files are
/// written for the lerobot layout. (lerobot 0.6.1 loading the results strictly: `scripts/bench_lerobot.py check`.)
#[test]
fn convert_round_trips_pi0_and_pi05_with_identical_actions() {
    let dir = tempfile::tempdir().unwrap();
    for (preset, l) in [("tiny", 16), ("tiny-pi05", 48)] {
        let src = dir.path().join(preset);
        let (a, b) = (dir.path().join(format!("{preset}-openpi")), dir.path().join(format!("{preset}-lerobot")));
        ok(&robofft(&["init", "--preset", preset, "--out", src.to_str().unwrap(), "--seed", "5"]));
        let inputs = dir.path().join(format!("{preset}-inputs.safetensors"));
        write_inputs_for(&inputs, true, l);
        let sample = |ck: &Path| {
            let out = dir.path().join(format!("{}-out.safetensors", ck.file_name().unwrap().to_string_lossy()));
            ok(&robofft(&["sample", "--checkpoint", ck.to_str().unwrap(), "--inputs", inputs.to_str().unwrap(), "--out", out.to_str().unwrap()]));
            candle_core::safetensors::load(&out, &Device::Cpu).unwrap()
        };
        let before = sample(&src);
        let said = ok(&robofft(&["convert", src.to_str().unwrap(), a.to_str().unwrap(), "--layout", "openpi"]));
        assert!(said.contains("openpi-converted layout"), "{said}");
        ok(&robofft(&["convert", a.to_str().unwrap(), b.to_str().unwrap(), "--layout", "lerobot"]));
        for ck in [&a, &b] {
            let after = sample(ck);
            for k in ["actions", "velocity"] {
                assert_eq!(max_abs_diff(&before[k], &after[k]), 0.0, "{preset}: {k} changed through {}", ck.display());
            }
            let info = ok(&robofft(&["info", ck.to_str().unwrap()]));
            assert!(info.contains(if preset == "tiny" { "model           π0\n" } else { "model           π0.5\n" }), "{info}");
        }
        for f in ["policy_preprocessor.json", "policy_postprocessor.json", "tokenizer.json", "robofft_io.json"] {
            assert!(b.join(f).is_file(), "{preset}: {f} missing from the lerobot conversion");
        }
        assert!(!a.join("policy_preprocessor.json").exists(), "openpi's layout has no lerobot processors");
        let pre = std::fs::read_to_string(b.join("policy_preprocessor.json")).unwrap();
        assert!(pre.contains(if preset == "tiny" { "MEAN_STD" } else { "QUANTILES" }) && pre.contains("pi05_prepare_state") == (preset != "tiny"), "{pre}");
    }
    // An RLinf-style π0 LIBERO checkpoint: norm stats under physical-intelligence/libero, no robofft_io.json.
    let rlinf = dir.path().join("rlinf");
    ok(&robofft(&["init", "--preset", "tiny", "--out", rlinf.to_str().unwrap(), "--layout", "openpi"]));
    std::fs::remove_file(rlinf.join("robofft_io.json")).unwrap();
    std::fs::create_dir_all(rlinf.join("physical-intelligence/libero")).unwrap();
    std::fs::rename(rlinf.join("assets/robofft/random/norm_stats.json"), rlinf.join("physical-intelligence/libero/norm_stats.json")).unwrap();
    let out = dir.path().join("rlinf-lerobot");
    ok(&robofft(&["convert", rlinf.to_str().unwrap(), out.to_str().unwrap(), "--layout", "lerobot"]));
    assert!(out.join("assets/physical-intelligence/libero/norm_stats.json").is_file());
    let io = std::fs::read_to_string(out.join("robofft_io.json")).unwrap();
    assert!(io.contains("true"), "the pi0_libero delta mask travels: {io}");
    let pre = std::fs::read_to_string(out.join("policy_preprocessor.json")).unwrap();
    assert!(
        pre.contains("\"enabled\": true") && pre.contains("joint_5") && pre.contains("absolute_6"),
        "lerobot's relative-action step carries the mask: {pre}"
    );
    // Refusals name the problem.
    let e = robofft(&["convert", out.to_str().unwrap(), out.to_str().unwrap(), "--layout", "openpi", "--force"]);
    assert!(!e.status.success() && String::from_utf8_lossy(&e.stderr).contains("is or holds the input"));
    let e = robofft(&["convert", out.to_str().unwrap(), dir.path().join("x").to_str().unwrap(), "--layout", "jax"]);
    assert!(
        !e.status.success() && String::from_utf8_lossy(&e.stderr).contains("invalid value 'jax' for '--layout <LAYOUT>'\n  [possible values: lerobot, openpi]")
    );
    // A checkpoint robofft did not write (RLinf's) is never replaced, not even with --force.
    for force in [&[][..], &["--force"][..]] {
        let mut args = vec!["convert", out.to_str().unwrap(), rlinf.to_str().unwrap(), "--layout", "openpi"];
        args.extend_from_slice(force);
        let e = robofft(&args);
        assert!(!e.status.success() && String::from_utf8_lossy(&e.stderr).contains("did not write"), "{}", String::from_utf8_lossy(&e.stderr));
    }
}
