//! Issue #32's classes, one test each (each fails on the code before it): ownership proved by a marker or by
//! an exclusive create, never by a name; every check before the work; success never reported where nothing
//! happened.

use crate::common::*;
use crate::data_loss::snapshot;
use crate::planted::{mkfifo, robofft_timed, small_run};
use std::time::Duration;

fn copy_of_small_run(to: &Path) -> PathBuf {
    let run = to.join("run");
    copy_tree(small_run(), &run);
    run
}

/// Class 1 — a name proves nothing: a user's `checkpoints/.tmp-notes/` and `*.unusable-*` survive `--resume`
/// and `--overwrite`; what robofft set aside itself carries a marker and goes with `--overwrite`; prune
/// deletes only what a checkpoint's marker and the training state list.
#[test]
fn ownership_is_proved_by_a_marker_never_by_a_name() {
    let dir = tempfile::tempdir().unwrap();
    let run = copy_of_small_run(dir.path());
    let r = run.to_str().unwrap();
    let notes = run.join("checkpoints/.tmp-notes");
    std::fs::create_dir_all(&notes).unwrap();
    std::fs::write(notes.join("notes.txt"), "mine").unwrap();
    let aside = run.join("checkpoints/000001.unusable-mine");
    std::fs::create_dir_all(&aside).unwrap();
    std::fs::write(aside.join("keep.txt"), "mine too").unwrap();
    let temp_like = run.join("metrics.jsonl.tmp4194303");
    std::fs::write(&temp_like, "a user's file with a leftover's name").unwrap();
    let users = [notes.join("notes.txt"), aside.join("keep.txt"), temp_like.clone()];
    let before: Vec<Vec<u8>> = users.iter().map(|p| std::fs::read(p).unwrap()).collect();

    // --resume of a finished run: nothing to do, nothing of the user's removed; the look-alikes are named.
    let out = robofft(&["finetune", "--resume", r]);
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{text}");
    assert!(text.contains(".tmp-notes") && text.contains("left as they are"), "{text}");
    assert_eq!(users.iter().map(|p| std::fs::read(p).unwrap()).collect::<Vec<_>>(), before);

    // --overwrite: refused, naming both directories; nothing removed.
    let quick = workspace_root().join("configs/quickstart.toml");
    let mut args = small_run_args(r, quick.to_str().unwrap());
    args.extend(["--set", "rl.iterations=2", "--overwrite"]);
    let e = err_of(&robofft(&args));
    assert!(e.contains(".tmp-notes") && e.contains("000001.unusable-mine") && e.contains("metrics.jsonl.tmp4194303"), "{e}");
    assert_eq!(users.iter().map(|p| std::fs::read(p).unwrap()).collect::<Vec<_>>(), before);

    // What robofft sets aside itself is provably its own: a truncated newest checkpoint is moved aside (with a
    // marker), the run resumes, and --overwrite then replaces the whole run.
    for p in [&notes, &aside] {
        std::fs::remove_dir_all(p).unwrap();
    }
    std::fs::remove_file(&temp_like).unwrap();
    let w = run.join("checkpoints/000002/training_state/state.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    let out = ok(&robofft(&["finetune", "--resume", r]));
    assert!(out.contains("moved it to"), "{out}");
    let set_aside: Vec<PathBuf> = std::fs::read_dir(run.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with("000002.unusable-"))
        .collect();
    assert_eq!(set_aside.len(), 1);
    let marker: serde_json::Value = serde_json::from_slice(&std::fs::read(set_aside[0].join(".robofft")).unwrap()).unwrap();
    assert_eq!(marker["kind"], "set_aside", "{marker}");
    assert!(marker["files"].as_array().unwrap().iter().any(|f| f == "training_state/state.safetensors"), "{marker}");
    ok(&robofft(&args));
    assert!(!set_aside[0].exists(), "--overwrite replaced the set-aside checkpoint robofft had marked");

    // Prune (run.keep) deletes only what robofft wrote in an old checkpoint: a user's file there stays.
    let pruned = dir.path().join("pruned");
    let p = pruned.to_str().unwrap();
    let mut args = small_run_args(p, quick.to_str().unwrap());
    args.extend(["--set", "rl.iterations=2"]);
    ok(&robofft(&args));
    std::fs::write(pruned.join("checkpoints/000001/my_notes.txt"), "mine").unwrap();
    let out = robofft(&["finetune", "--resume", p, "--set", "rl.iterations=3", "--set", "run.keep=1"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(std::fs::read_to_string(pruned.join("checkpoints/000001/my_notes.txt")).unwrap(), "mine");
    assert!(!pruned.join("checkpoints/000001/pretrained_model").exists(), "robofft's own files of the pruned checkpoint went");
    assert!(String::from_utf8_lossy(&out.stderr).contains("my_notes.txt"), "{}", String::from_utf8_lossy(&out.stderr));
}

/// Class 1 — scratch directories are made new, never taken over: a directory planted at the name robofft used
/// to choose (`robofft-<what>-<pid>`) is left alone, the new one is private (0700) and carries the marker.
#[test]
fn scratch_directories_are_made_new_and_private() {
    use std::os::unix::fs::PermissionsExt;
    let planted = std::env::temp_dir().join(format!("robofft-test-scratch-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&planted);
    std::fs::create_dir(&planted).unwrap();
    let a = robofft_policy::scratch::temp_dir("test-scratch").unwrap();
    let b = robofft_policy::scratch::temp_dir("test-scratch").unwrap();
    assert_ne!(a, planted, "a directory someone else made at the predictable name is never used");
    assert_ne!(a, b, "each call makes a new directory");
    assert!(std::fs::read_dir(&planted).unwrap().next().is_none(), "nothing written into the planted directory");
    for d in [&a, &b] {
        let m = std::fs::symlink_metadata(d).unwrap();
        assert!(m.is_dir() && m.permissions().mode() & 0o777 == 0o700, "{}: {:o}", d.display(), m.permissions().mode());
        assert!(d.join(".robofft").is_file());
        std::fs::remove_dir_all(d).unwrap();
    }
    std::fs::remove_dir(&planted).unwrap();
}

/// Class 1 — no output may be, hold or lie inside an input: `export --force` into the run's own checkpoint
/// (which would replace its trained tensors, rounded with `--dtype bf16`) or anywhere in the run is refused;
/// `quickstart --out` replaces an earlier checkpoint only with `--force`, like every writer.
#[test]
fn an_output_over_or_inside_an_input_is_refused_and_nothing_is_replaced_without_force() {
    let dir = tempfile::tempdir().unwrap();
    let run = copy_of_small_run(dir.path());
    let before = snapshot(&run);
    for out in [run.join("checkpoints/000002/pretrained_model"), run.join("exported"), run.clone()] {
        let e = err_of(&robofft(&["export", "--run", run.to_str().unwrap(), "--out", out.to_str().unwrap(), "--force", "--dtype", "bf16"]));
        assert!(e.contains("never writes an output over or into its own input"), "{}: {e}", out.display());
    }
    assert_eq!(snapshot(&run), before, "the run is as it was");
    // convert: the output inside the input checkpoint.
    let ck = dir.path().join("ck");
    ok(&robofft(&["init", "--preset", "tiny", "--out", ck.to_str().unwrap()]));
    let e = err_of(&robofft(&["convert", ck.to_str().unwrap(), ck.join("sub").to_str().unwrap(), "--layout", "openpi"]));
    assert!(e.contains("lies inside"), "{e}");
    // quickstart: an earlier checkpoint at --out is replaced only with --force (refused before the run starts).
    let before = snapshot(&ck);
    let out = robofft_timed(&["quickstart", "--out", ck.to_str().unwrap()], None, &[], Duration::from_secs(30)).unwrap();
    let e = err_of(&out);
    assert!(e.contains("pass --force"), "{e}");
    assert_eq!(snapshot(&ck), before);
    // π0's quickstart runs one seed: --seeds is refused, not ignored.
    let e = err_of(&robofft(&["quickstart", "--seeds", "2", "--out", dir.path().join("q").to_str().unwrap()]));
    assert!(e.contains("--seeds") && e.contains("rl.seed"), "{e}");
}

/// Class 1 — videos go through no link found below an output directory: a link at `videos/<group>_<task>`
/// (or at a video's own name) is refused or replaced, and the file it points to keeps its bytes.
#[test]
fn videos_are_never_written_through_a_link() {
    use robofft_env::report::EvalReport;
    let dir = tempfile::tempdir().unwrap();
    let (out, outside) = (dir.path().join("report"), dir.path().join("outside"));
    std::fs::create_dir_all(out.join("videos")).unwrap();
    std::fs::create_dir_all(&outside).unwrap();
    let victim = outside.join("eval_episode_0_failure.mp4");
    std::fs::write(&victim, "precious").unwrap();
    let report = || {
        let record = robofft_env::EpisodeRecord { episode: 0, success: false, length: 2, ret: 0.0, infra_failure: false };
        let mut r = EvalReport::untitled(vec![record], 0.0);
        let frame = robofft_model::preprocess::RgbImage { height: 4, width: 4, data: vec![128; 48] };
        r.tasks[0].episodes[0].frames = vec![frame.clone(), frame];
        r
    };
    let task_dir = out.join("videos").join(format!("_{}", report().tasks[0].task_id));
    // A link at the task's directory.
    std::os::unix::fs::symlink(&outside, &task_dir).unwrap();
    let e = report().write_videos(&out, &out.join("videos"), &robofft_run::video::write_video).unwrap_err();
    assert!(format!("{e:#}").contains("symbolic link"), "{e:#}");
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
    // A link at the video's own name: replaced by the video, the target untouched.
    std::fs::remove_file(&task_dir).unwrap();
    std::fs::create_dir(&task_dir).unwrap();
    std::os::unix::fs::symlink(&victim, task_dir.join("eval_episode_0_failure.mp4")).unwrap();
    let mut r = report();
    r.write_videos(&out, &out.join("videos"), &robofft_run::video::write_video).unwrap();
    let written = r.tasks[0].episodes[0].video.clone().unwrap();
    assert!(std::fs::symlink_metadata(&written).unwrap().is_file(), "{}", written.display());
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
}

/// Class 2 — an output that cannot be made is found before the work, and a FIFO in a run's place never hangs
/// `study`.
#[test]
fn an_output_that_cannot_be_made_is_refused_before_the_work_and_fifos_never_hang_study() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("a_file");
    std::fs::write(&file, "x").unwrap();
    let under_file = file.join("out");
    let u = under_file.to_str().unwrap();
    let ck = dir.path().join("ck");
    ok(&robofft(&["init", "--preset", "tiny", "--out", ck.to_str().unwrap()]));
    let study = dir.path().join("study.toml");
    write_two_arm_study(&study, "fifo study", "[0]", 1, 1, "");
    let limit = Duration::from_secs(30);
    for args in [
        vec!["quickstart", "--policy", "mlp", "--seeds", "1", "--out", u],
        vec!["study", "--config", study.to_str().unwrap(), "--out", u],
        vec!["eval", "--checkpoint", ck.to_str().unwrap(), "--suite", "libero_spatial", "--out", u],
    ] {
        let out = robofft_timed(&args, None, &[], limit).unwrap_or_else(|e| panic!("{e}: the job ran before its output was checked"));
        let e = err_of(&out);
        assert!(e.contains("cannot be made") && e.contains("is a file, not a directory"), "{args:?}: {e}");
    }
    // A FIFO in place of a study run's config.toml: read with the bounded regular-file reader, never opened.
    let out = dir.path().join("study_out");
    let run = out.join("runs/robofft-s0");
    std::fs::create_dir_all(&run).unwrap();
    // A report of an earlier study (robofft's marker), one of whose runs now has a FIFO for its config.
    std::fs::write(out.join(".robofft"), r#"{"kind": "report"}"#).unwrap();
    mkfifo(&run.join("config.toml"));
    let res = robofft_timed(
        &["study", "--config", study.to_str().unwrap(), "--out", out.to_str().unwrap(), "--arms", "RoboFFT"],
        None,
        &[],
        Duration::from_secs(240),
    )
    .unwrap_or_else(|e| panic!("{e}"));
    let stderr = String::from_utf8_lossy(&res.stderr);
    assert!(matches!(res.status.code(), Some(0 | 1)) && !stderr.contains("panicked"), "{:?} {stderr}", res.status);
}

/// Class 5 — GRPO: a success band no group mean can fall into is refused; a run in which every group falls
/// outside the band trains nothing, says so each iteration, and fails instead of exiting 0.
#[test]
fn a_run_that_trains_nothing_fails_and_an_empty_grpo_band_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let run = dir.path().join("grpo");
    let all = small_run_args(run.to_str().unwrap(), quick.to_str().unwrap());
    // Random weights, no BC: the tiny policy never reaches its target, so every group's success rate is 0.
    let mut args: Vec<&str> = Vec::new();
    for (i, a) in all.iter().enumerate() {
        let pretrain = |s: &&str| s.starts_with("pretrain.");
        if !(pretrain(a) || (*a == "--set" && all.get(i + 1).is_some_and(pretrain))) {
            args.push(a);
        }
    }
    args.extend(["--set", "rl.advantage=\"grpo\"", "--set", "rl.grpo.group_size=2", "--set", "rl.iterations=2"]);
    let mut bad = args.clone();
    bad.extend(["--set", "rl.grpo.success_band=[0.3, 0.45]", "--set", "rl.grpo.group_size=4"]);
    let e = err_of(&robofft(&bad));
    assert!(e.contains("rl.grpo.success_band = [0.3, 0.45] holds no success rate") && e.contains("group_size = 4"), "{e}");
    assert!(!run.exists());
    let out = robofft(&args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("trained nothing (GRPO kept none of the rollout's 2 groups"), "{stderr}");
    assert!(stderr.contains("none of the run's 2 iterations trained anything"), "{stderr}");
    assert_eq!(metric_series(&run, "train/optimizer_steps"), vec![(1, 0.0), (2, 0.0)]);
}

/// Class 5 — `info` checks a run checkpoint's base weights as `eval` and `export` do: changed in place (same
/// size), the checkpoint is unusable and info says so with a non-zero exit.
#[test]
fn info_checks_the_base_weights_of_a_run_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let run = copy_of_small_run(dir.path());
    let pm = run.join("checkpoints/000002/pretrained_model");
    let out = ok(&robofft(&["info", pm.to_str().unwrap()]));
    assert!(out.contains("verified"), "{out}");
    // The copy's base reference names the shared run's file: point it at a copy of that file of its own.
    let mut base: serde_json::Value = serde_json::from_slice(&std::fs::read(pm.join("base_weights.json")).unwrap()).unwrap();
    let weights = dir.path().join("base.safetensors");
    std::fs::copy(pm.join(base["weights"].as_str().unwrap()), &weights).unwrap();
    base["weights"] = weights.to_str().unwrap().into();
    std::fs::write(pm.join("base_weights.json"), base.to_string()).unwrap();
    let out = ok(&robofft(&["info", pm.to_str().unwrap()]));
    assert!(out.contains("verified"), "{out}");
    let mut bytes = std::fs::read(&weights).unwrap();
    let n = bytes.len();
    bytes[n - 1] ^= 0x55;
    std::fs::write(&weights, &bytes).unwrap();
    let out = robofft(&["info", pm.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("changed since this checkpoint was written") && String::from_utf8_lossy(&out.stdout).contains("NOT the file"), "{stderr}");
}

/// Class 5 — a `ROBOFFT_MEMORY_GIB` that does not parse is refused before any work, not ignored.
#[test]
fn a_memory_cap_that_does_not_parse_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ck");
    for v in ["4G", "-1", "nan", "inf", "0"] {
        let res =
            robofft_timed(&["init", "--preset", "tiny", "--out", out.to_str().unwrap()], None, &[("ROBOFFT_MEMORY_GIB", v)], Duration::from_secs(30)).unwrap();
        let e = err_of(&res);
        assert!(e.contains(&format!("ROBOFFT_MEMORY_GIB = \"{v}\" is not a memory size")), "{v}: {e}");
        assert!(!out.exists());
    }
    let res =
        robofft_timed(&["init", "--preset", "tiny", "--out", out.to_str().unwrap()], None, &[("ROBOFFT_MEMORY_GIB", "8")], Duration::from_secs(30)).unwrap();
    ok(&res);
}

/// Also seen — a run directory another robofft holds (a racing new run) is "in use", not "not robofft's".
#[test]
fn a_run_directory_held_by_another_process_is_in_use() {
    use std::os::fd::AsRawFd;
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("racing");
    std::fs::create_dir_all(&run).unwrap();
    let lock = std::fs::OpenOptions::new().create(true).truncate(false).write(true).open(run.join(".lock")).unwrap();
    std::fs::write(run.join(".lock"), "12345").unwrap();
    // SAFETY: flock on a descriptor this test owns, released when it closes.
    assert_eq!(unsafe { libc::flock(lock.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) }, 0);
    let quick = workspace_root().join("configs/quickstart.toml");
    let e = err_of(&robofft(&small_run_args(run.to_str().unwrap(), quick.to_str().unwrap())));
    assert!(e.contains("is in use by another robofft process (pid 12345)"), "{e}");
    drop(lock);
}

/// Also seen — a save that runs out of disk says the OS error once, exits 1 and leaves no temp directory: the
/// run directory on a 1.5 MB tmpfs (in a private mount namespace, so nothing outside the test sees it) holds
/// the initial policy but not the first checkpoint.
#[test]
fn a_disk_full_save_says_so_once_and_leaves_nothing_half_written() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let mut args: Vec<String> = small_run_args("r", quick.to_str().unwrap()).iter().map(|s| s.to_string()).collect();
    args.extend(["--set".into(), "pretrain.steps=5".into(), "--set".into(), "rl.iterations=1".into()]);
    let script = format!(
        "mount -t tmpfs -o size=1500k tmpfs {d} && cd {d} && {exe} {a}; rc=$?; echo \"rc=$rc\"; ls -A r/checkpoints",
        d = dir.path().display(),
        exe = env!("CARGO_BIN_EXE_robofft"),
        a = args.iter().map(|a| format!("'{a}'")).collect::<Vec<_>>().join(" ")
    );
    let out = Command::new("unshare").args(["--mount", "--propagation", "private", "bash", "-c", &script]).output().unwrap();
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("rc=1"), "{stdout}\n{stderr}");
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errors.len(), 1, "{stderr}");
    assert_eq!(errors[0].matches("No space left on device").count(), 1, "the OS error once: {}", errors[0]);
    let listing: Vec<&str> = stdout.lines().skip_while(|l| !l.starts_with("rc=")).skip(1).collect();
    assert!(listing.iter().all(|l| !l.starts_with(".tmp-")), "no half-written checkpoint left: {listing:?}");
}
