//! Runs never lose or mix work: resume finds the newest checkpoint that verifies (not a link), sets corrupt
//! ones aside, never writes over a newer one; one process per run directory; a refused resume changes
//! nothing; each iteration is recorded once; and random SIGKILLs with resumes end exactly where an
//! uninterrupted run ends.

use super::common::*;
use std::process::Stdio;

fn final_files(run: &Path, it: usize) -> Vec<Vec<u8>> {
    ["pretrained_model/trained.safetensors", "training_state/state.safetensors"]
        .iter()
        .map(|f| std::fs::read(run.join(format!("checkpoints/{it:06}/{f}"))).unwrap())
        .collect()
}

fn iterations(run: &Path) -> Vec<u64> {
    metrics_without_times(run).iter().map(|r| r["iteration"].as_u64().unwrap()).collect()
}

#[test]
fn resume_never_goes_back_nor_mixes_runs() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let q = quick.to_str().unwrap();
    let a = dir.path().join("a");
    ok(&robofft(&small_run_args(a.to_str().unwrap(), q)));
    let done = final_files(&a, 4);

    // 1. No `last` link: resume finds iteration 4 by scanning and has nothing left to do. A checkpoint temp
    // directory a killed process left (its scratch marker proves it robofft's) is removed and named; what only
    // looks like a leftover by its name (an unmarked `.tmp-*` directory, a `.last.tmp*` link, an atomic write's
    // `*.tmp<pid>`) is named and left where it is.
    let b = dir.path().join("b");
    copy_tree(&a, &b);
    std::fs::remove_file(b.join("checkpoints/last")).unwrap();
    let marked = b.join("checkpoints/.tmp-000005-4242-00000000deadbeef");
    std::fs::create_dir_all(marked.join("pretrained_model")).unwrap();
    std::fs::write(marked.join(".robofft"), r#"{"kind": "scratch"}"#).unwrap();
    let look_alikes = [b.join("checkpoints/.tmp-000005"), b.join("checkpoints/.last.tmp"), b.join("metrics.jsonl.tmp4242")];
    std::fs::create_dir_all(&look_alikes[0]).unwrap();
    std::os::unix::fs::symlink("000005", &look_alikes[1]).unwrap();
    std::fs::write(&look_alikes[2], "x").unwrap();
    let res = robofft(&["finetune", "--resume", b.to_str().unwrap()]);
    let (out, err) = (ok(&res), String::from_utf8_lossy(&res.stderr).into_owned());
    assert!(out.contains("resumed from") && out.contains("iteration 4"), "{out}");
    assert!(!marked.exists() && out.contains(&format!("removed {}", marked.display())), "{out}");
    for l in &look_alikes {
        assert!(std::fs::symlink_metadata(l).is_ok() && err.contains(&l.display().to_string()), "{}: {err}", l.display());
    }
    assert!(err.contains("left as they are"), "{err}");
    std::fs::remove_dir(&look_alikes[0]).unwrap();
    std::fs::remove_file(&look_alikes[1]).unwrap();
    std::fs::remove_file(&look_alikes[2]).unwrap();
    assert_eq!(final_files(&b, 4), done);
    assert_eq!(iterations(&b), vec![1, 2, 3, 4]);

    // 4. A truncated latest weights file: set aside, resumed from iteration 3, iteration 4 re-done exactly.
    let w = b.join("checkpoints/000004/pretrained_model/trained.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let out = ok(&robofft(&["finetune", "--resume", b.to_str().unwrap()]));
    assert!(out.contains("is unusable") && out.contains("moved it to") && out.contains("iteration 3"), "{out}");
    assert_eq!(final_files(&b, 4), done, "the re-done iteration equals the original");
    assert_eq!(iterations(&b), vec![1, 2, 3, 4], "each iteration recorded once");
    assert!(
        std::fs::read_dir(b.join("checkpoints")).unwrap().any(|e| e.unwrap().file_name().to_string_lossy().starts_with("000004.unusable-")),
        "nothing deleted"
    );
    // A corrupt or edited training state: the same.
    std::fs::write(b.join("checkpoints/000004/training_state/state.json"), "{\"iteration\": 2").unwrap();
    let out = ok(&robofft(&["finetune", "--resume", b.to_str().unwrap()]));
    assert!(out.contains("state.json") && out.contains("iteration 3"), "{out}");
    assert_eq!(final_files(&b, 4), done);
    let mut edited: serde_json::Value = serde_json::from_slice(&std::fs::read(b.join("checkpoints/000004/training_state/state.json")).unwrap()).unwrap();
    edited["iteration"] = 2.into();
    std::fs::write(b.join("checkpoints/000004/training_state/state.json"), edited.to_string()).unwrap();
    let out = ok(&robofft(&["finetune", "--resume", b.to_str().unwrap()]));
    assert!(out.contains("says iteration 2, its directory says 4"), "{out}");
    assert_eq!(iterations(&b), vec![1, 2, 3, 4]);
    // export takes the newest valid checkpoint.
    ok(&robofft(&["export", "--run", b.to_str().unwrap(), "--out", dir.path().join("e").to_str().unwrap()]));
    // 6. An export that runs out of space (a file-size limit, the write fails with EFBIG) leaves nothing at
    // --out and no temp files; the retry succeeds. An existing export is replaced only by a complete one.
    let exe = env!("CARGO_BIN_EXE_robofft");
    let limited = |out: &Path, force: bool| {
        let cmd = format!("trap '' XFSZ; ulimit -f 64; exec {exe} export --run {} --out {}{}", b.display(), out.display(), if force { " --force" } else { "" });
        Command::new("bash").args(["-c", &cmd]).output().unwrap()
    };
    let f = dir.path().join("full");
    let out = limited(&f, false);
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!f.exists(), "no half export");
    assert!(std::fs::read_dir(dir.path()).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().contains(".tmp")), "no temp files left");
    ok(&robofft(&["export", "--run", b.to_str().unwrap(), "--out", f.to_str().unwrap()]));
    assert!(!limited(&f, true).status.success());
    ok(&robofft(&["info", f.to_str().unwrap()]));
    let e = err_of(&robofft(&["export", "--run", b.to_str().unwrap(), "--out", dir.path().to_str().unwrap(), "--force"]));
    assert!(e.contains("is or holds the run"), "an output holding the run is never replaced: {e}");
    let other = dir.path().join("other");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("notes.txt"), "mine").unwrap();
    let e = err_of(&robofft(&["export", "--run", b.to_str().unwrap(), "--out", other.to_str().unwrap(), "--force"]));
    assert!(e.contains("notes.txt") && e.contains("robofft did not write it"), "a directory that is not a checkpoint is never replaced: {e}");

    // 3. A refused --set changes nothing; the run still resumes.
    let config = std::fs::read(b.join("config.toml")).unwrap();
    let e = err_of(&robofft(&["finetune", "--resume", b.to_str().unwrap(), "--set", "rl.critic.hidden=[32]"]));
    assert!(e.contains("`--set rl.critic.hidden=[32]` cannot change on resume") && e.contains("[64, 64]"), "{e}");
    assert_eq!(std::fs::read(b.join("config.toml")).unwrap(), config, "config.toml untouched by a refused resume");
    let e = err_of(&robofft(&["finetune", "--resume", b.to_str().unwrap(), "--set", "rl.optim.actor_lr=-1"]));
    assert!(e.contains("rl.optim.actor_lr = -1 is out of range (> 0)"), "{e}");
    assert_eq!(std::fs::read(b.join("config.toml")).unwrap(), config);
    let out = ok(&robofft(&["finetune", "--resume", b.to_str().unwrap(), "--set", "rl.iterations=5"]));
    assert!(out.contains("[it    5/5]"), "{out}");
    assert_eq!(iterations(&b), vec![1, 2, 3, 4, 5]);

    // 2. One process per run directory: a second --resume or --overwrite against a live run is refused.
    let c = dir.path().join("c");
    let mut args = small_run_args(c.to_str().unwrap(), q);
    args.extend(["--set", "rl.iterations=400", "--set", "run.save_every=1000"]);
    let mut live = Command::new(env!("CARGO_BIN_EXE_robofft")).args(&args).stdout(Stdio::null()).spawn().unwrap();
    let t0 = std::time::Instant::now();
    while !c.join("metrics.jsonl").exists() || std::fs::read_to_string(c.join("metrics.jsonl")).unwrap().is_empty() {
        assert!(t0.elapsed().as_secs() < 120 && live.try_wait().unwrap().is_none(), "the live run never started");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let e = err_of(&robofft(&["finetune", "--resume", c.to_str().unwrap()]));
    assert!(e.contains("in use by another robofft process") && e.contains(&live.id().to_string()), "{e}");
    let mut over = small_run_args(c.to_str().unwrap(), q);
    over.push("--overwrite");
    let e = err_of(&robofft(&over));
    assert!(e.contains("in use by another robofft process"), "{e}");
    assert!(c.join("initial_policy").exists(), "the live run's files are intact");
    // A killed holder leaves a lock file but no lock: resuming works.
    live.kill().unwrap();
    live.wait().unwrap();
    assert!(c.join(".lock").exists());
    let out = ok(&robofft(&["finetune", "--resume", c.to_str().unwrap(), "--set", "rl.iterations=1"]));
    assert!(out.contains("no usable checkpoint yet"), "{out}");

    // 5. Killed before the first checkpoint, after the baseline evaluation: iteration 0 is recorded once.
    let d = dir.path().join("d");
    let mut args = small_run_args(d.to_str().unwrap(), q);
    args.extend(["--set", "eval.every=2", "--set", "rl.iterations=400", "--set", "run.save_every=1000"]);
    let mut child = Command::new(env!("CARGO_BIN_EXE_robofft")).args(&args).stdout(Stdio::null()).spawn().unwrap();
    while !std::fs::read_to_string(d.join("metrics.jsonl")).is_ok_and(|m| m.lines().count() >= 2) {
        assert!(child.try_wait().unwrap().is_none());
        std::thread::sleep(std::time::Duration::from_millis(10));
    }
    child.kill().unwrap();
    child.wait().unwrap();
    ok(&robofft(&["finetune", "--resume", d.to_str().unwrap(), "--set", "rl.iterations=2"]));
    assert_eq!(iterations(&d), vec![0, 1, 2]);
}

/// ≥ 20 SIGKILLs at seeded random moments (BC, baseline and periodic evaluations, updates, checkpoint
/// saves), each followed by `--resume`: the final weights, training state and metrics equal those of a run
/// that was never interrupted.
#[test]
fn random_kills_and_resumes_end_where_an_uninterrupted_run_ends() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let q = quick.to_str().unwrap();
    let total = 10;
    let settings = ["--set", "rl.iterations=10", "--set", "eval.every=3", "--set", "eval.episodes=10"];
    let straight = dir.path().join("straight");
    let mut args = small_run_args(straight.to_str().unwrap(), q);
    args.extend(settings);
    let t0 = std::time::Instant::now();
    ok(&robofft(&args));
    let full = t0.elapsed().as_secs_f64();

    let run = dir.path().join("killed");
    let mut first = small_run_args(run.to_str().unwrap(), q);
    first.extend(settings);
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let mut kills = 0;
    let mut finished = false;
    while !finished {
        let resume = run.join("config.toml").exists();
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_robofft"));
        if resume {
            cmd.args(["finetune", "--resume", run.to_str().unwrap()]);
        } else {
            // Killed before its config was written: nothing to resume, start again.
            cmd.args(&first).arg("--overwrite");
        }
        let mut child = cmd.stdout(Stdio::null()).stderr(Stdio::piped()).spawn().unwrap();
        if kills < 20 {
            // xorshift64*: a kill at a uniform moment of (most of) the time the remaining iterations take.
            state ^= state >> 12;
            state ^= state << 25;
            state ^= state >> 27;
            let u = (state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64;
            let done = std::fs::read_dir(run.join("checkpoints"))
                .map(|d| d.filter_map(|e| e.ok()?.file_name().to_str()?.parse::<usize>().ok()).max().unwrap_or(0))
                .unwrap_or(0);
            let remaining = full * (total - done.min(total)) as f64 / total as f64;
            std::thread::sleep(std::time::Duration::from_secs_f64(0.02 + 0.3 * remaining * u));
            if child.try_wait().unwrap().is_none() {
                child.kill().unwrap();
                child.wait().unwrap();
                kills += 1;
                continue;
            }
        }
        let out = child.wait_with_output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        finished = true;
    }
    assert!(kills >= 20, "{kills} kills");
    assert_eq!(final_files(&run, total), final_files(&straight, total), "final weights and training state");
    assert_eq!(metrics_without_times(&run), metrics_without_times(&straight), "metrics, each iteration once, in order");
}

/// A run whose updates go non-finite (an absurd learning rate) skips those steps, stops after
/// `rl.optim.max_nonfinite_updates` in a row with an error, and never saves a non-finite checkpoint;
/// non-finite weights in a checkpoint are refused on load.
#[test]
fn non_finite_updates_stop_the_run_and_nothing_non_finite_is_saved() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let run = dir.path().join("run");
    // What a killed process left in $TMPDIR (named after its pid, which is gone) is removed by the next run.
    let tmp = tempfile::tempdir().unwrap();
    let dead = Command::new("true").spawn().unwrap();
    let pid = dead.id();
    let mut dead = dead;
    dead.wait().unwrap();
    // What a killed robofft leaves (marked as its scratch directory) is removed; a directory of that name that
    // robofft did not make (no marker) is not.
    let stale = tmp.path().join(format!("robofft-arena_bc-{pid}"));
    std::fs::create_dir_all(stale.join("assets")).unwrap();
    std::fs::write(stale.join(".robofft"), r#"{"kind": "scratch"}"#).unwrap();
    let foreign = tmp.path().join("robofft-arena_bc-4194303");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("mine.txt"), "not robofft's").unwrap();
    let mut args = vec!["finetune", "--config", quick.to_str().unwrap(), "--run-dir", run.to_str().unwrap()];
    for s in [
        "rl.optim.actor_lr=1e30",
        "rl.iterations=6",
        "rl.rollout.num_envs=4",
        "rl.rollout.episodes_per_env=1",
        "rl.ppo.minibatch_size=8",
        "rl.ppo.micro_batch_size=8",
        "eval.every=0",
        "eval.episodes=5",
    ] {
        args.extend(["--set", s]);
    }
    let out = Command::new(env!("CARGO_BIN_EXE_robofft")).args(&args).env("TMPDIR", tmp.path()).output().unwrap();
    assert!(!stale.exists(), "the dead process's scratch directory is removed");
    assert!(foreign.join("mine.txt").exists(), "an unmarked directory is never removed");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("skipped an optimiser step") && err.contains("3 optimiser steps in a row had a non-finite loss"), "{err}");
    for e in std::fs::read_dir(run.join("checkpoints")).into_iter().flatten().filter_map(|e| e.ok()) {
        let w = e.path().join("pretrained_model/trained.safetensors");
        if w.exists() {
            let t = candle_core::safetensors::load(&w, &Device::Cpu).unwrap();
            assert!(
                t.values().all(|x| x.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().all(|v| v.is_finite())),
                "{} holds a non-finite tensor",
                w.display()
            );
        }
    }
    // A checkpoint with a NaN weight: refused on load, naming the tensor.
    let ck = dir.path().join("ck");
    ok(&robofft(&["init", "--out", ck.to_str().unwrap()]));
    let wpath = ck.join("model.safetensors");
    let mut t = candle_core::safetensors::load(&wpath, &Device::Cpu).unwrap();
    let n = t["model.state_proj.bias"].dims().to_vec();
    t.insert("model.state_proj.bias".into(), Tensor::full(f32::NAN, n, &Device::Cpu).unwrap());
    candle_core::safetensors::save(&t, &wpath).unwrap();
    let inputs = dir.path().join("in.safetensors");
    write_inputs(&inputs, false);
    let e = err_of(&robofft(&[
        "sample",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--inputs",
        inputs.to_str().unwrap(),
        "--out",
        dir.path().join("o.safetensors").to_str().unwrap(),
    ]));
    assert!(e.contains("1 tensors hold NaN or ±inf: model.state_proj.bias"), "{e}");
}
