//! Nothing robofft did not write is ever deleted or replaced (#22): outputs replace only a directory whose
//! `.robofft` marker proves robofft wrote it, and only with --force/--overwrite; an output holding its input is
//! refused; a resume keeps the metrics history byte for byte; nothing is written through a link planted in a
//! run directory; an interrupted run exits non-zero and exports nothing; changes a resume cannot honour are
//! refused; fallbacks are announced.

use super::common::*;
use std::process::Stdio;

/// A directory of a user's own files, and a snapshot of them to compare with.
fn user_dir(dir: &Path, extra: &[(&str, &str)]) -> Vec<(PathBuf, Vec<u8>)> {
    std::fs::create_dir_all(dir.join("chapters")).unwrap();
    let mut files = vec![("thesis.txt", "five years of work"), ("chapters/one.tex", "\\chapter{One}")];
    files.extend_from_slice(extra);
    for (name, text) in &files {
        std::fs::write(dir.join(name), text).unwrap();
    }
    snapshot(dir)
}

/// Every file under `dir` with its bytes (a link as its target's name), sorted.
pub fn snapshot(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap().map(|e| e.unwrap()) {
            let t = e.file_type().unwrap();
            if t.is_dir() {
                stack.push(e.path());
            } else if t.is_symlink() {
                out.push((e.path(), std::fs::read_link(e.path()).unwrap().into_os_string().into_encoded_bytes()));
            } else {
                out.push((e.path(), std::fs::read(e.path()).unwrap()));
            }
        }
    }
    out.sort();
    out
}

fn init(out: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["init", "--preset", "tiny", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    robofft(&args)
}

/// A finished 4-iteration run (checkpoints 1–4), made once per test that needs one.
fn small_run(at: &Path) -> PathBuf {
    let quick = workspace_root().join("configs/quickstart.toml");
    ok(&robofft(&small_run_args(at.to_str().unwrap(), quick.to_str().unwrap())));
    at.to_path_buf()
}

#[test]
fn outputs_never_replace_a_directory_robofft_did_not_write() {
    let dir = tempfile::tempdir().unwrap();
    let user = dir.path().join("user");
    // A user's directory, with and without files that look like a checkpoint's.
    for (cmd, looks_like_a_checkpoint) in [("init", false), ("init --force", true), ("pretrain --force", false), ("pretrain", true)] {
        let _ = std::fs::remove_dir_all(&user);
        let before = user_dir(&user, if looks_like_a_checkpoint { &[("config.json", "{\"mine\": 1}"), ("model.safetensors", "x")] } else { &[] });
        let mut args: Vec<&str> = cmd.split(' ').collect();
        args.extend(["--out", user.to_str().unwrap()]);
        if args[0] == "pretrain" {
            args.extend(["--steps", "1", "--demos", "1", "--eval-episodes", "0"]);
        } else {
            args.extend(["--preset", "tiny"]);
        }
        let e = err_of(&robofft(&args));
        assert!(e.contains("thesis.txt") && e.contains("robofft did not write it"), "{cmd}: {e}");
        assert_eq!(snapshot(&user), before, "{cmd} touched the user's files");
    }

    // A checkpoint robofft wrote is replaced with --force only; one a user added a file to is not replaced at all.
    let ck = dir.path().join("ck");
    ok(&init(&ck, &[]));
    assert!(ck.join(".robofft").is_file());
    let e = err_of(&init(&ck, &[]));
    assert!(e.contains("already holds a robofft checkpoint; pass --force"), "{e}");
    ok(&init(&ck, &["--force", "--seed", "1"]));
    std::fs::write(ck.join("notes.md"), "my notes").unwrap();
    let before = snapshot(&ck);
    let e = err_of(&init(&ck, &["--force"]));
    assert!(e.contains("notes.md") && e.contains("did not write there"), "{e}");
    assert_eq!(snapshot(&ck), before);

    // export --force, convert --force, quickstart --out: the same rule (checked before any work).
    let run = small_run(&dir.path().join("run"));
    let _ = std::fs::remove_dir_all(&user);
    let before = user_dir(&user, &[("config.json", "{}")]);
    let e = err_of(&robofft(&["export", "--run", run.to_str().unwrap(), "--out", user.to_str().unwrap(), "--force"]));
    assert!(e.contains("thesis.txt"), "{e}");
    let e = err_of(&robofft(&["convert", ck.to_str().unwrap(), user.to_str().unwrap(), "--layout", "openpi", "--force"]));
    assert!(e.contains("thesis.txt"), "{e}");
    let e = err_of(&robofft(&["quickstart", "--out", user.to_str().unwrap()]));
    assert!(e.contains("thesis.txt"), "{e}");
    // eval --out: refused before the simulator starts.
    let e = err_of(&robofft(&["eval", "--checkpoint", ck.to_str().unwrap(), "--suite", "libero_spatial", "--out", user.to_str().unwrap()]));
    assert!(e.contains("thesis.txt") && e.contains("no .robofft marker"), "{e}");
    assert_eq!(snapshot(&user), before);

    // The report writers (quickstart --policy mlp, study): a directory of the user's own `summary.md` /
    // `study.md` is not theirs to replace, and a planted link in a report robofft wrote is refused too.
    let report = dir.path().join("report");
    std::fs::create_dir_all(&report).unwrap();
    std::fs::write(report.join("summary.md"), "my summary").unwrap();
    std::fs::write(report.join("study.md"), "my study").unwrap();
    let before_report = snapshot(&report);
    let e = err_of(&robofft(&["quickstart", "--policy", "mlp", "--seeds", "1", "--out", report.to_str().unwrap()]));
    assert!(e.contains("summary.md") && e.contains("no .robofft marker"), "{e}");
    let study = dir.path().join("study.toml");
    write_two_arm_study(&study, "refused study", "[0]", 2, 1, "");
    let e = err_of(&robofft(&["study", "--config", study.to_str().unwrap(), "--out", report.to_str().unwrap()]));
    assert!(e.contains("study.md") && e.contains("no .robofft marker"), "{e}");
    assert_eq!(snapshot(&report), before_report);
    let marked = dir.path().join("marked");
    std::fs::create_dir_all(&marked).unwrap();
    std::fs::write(marked.join(".robofft"), r#"{"kind": "report", "files": ["curves.png"]}"#).unwrap();
    std::os::unix::fs::symlink(&study, marked.join("curves.png")).unwrap();
    let e = err_of(&robofft(&["quickstart", "--policy", "mlp", "--seeds", "1", "--out", marked.to_str().unwrap()]));
    assert!(e.contains("curves.png") && e.contains("did not write there"), "{e}");
    assert!(std::fs::symlink_metadata(marked.join("curves.png")).unwrap().file_type().is_symlink());

    // An export replaces its own earlier export.
    let out = dir.path().join("exported");
    ok(&robofft(&["export", "--run", run.to_str().unwrap(), "--out", out.to_str().unwrap()]));
    let e = err_of(&robofft(&["export", "--run", run.to_str().unwrap(), "--out", out.to_str().unwrap(), "--step", "2"]));
    assert!(e.contains("pass --force"), "{e}");
    ok(&robofft(&["export", "--run", run.to_str().unwrap(), "--out", out.to_str().unwrap(), "--step", "2", "--force"]));

    // finetune --overwrite: never a directory of other files, a run robofft wrote only when nothing else is in it.
    let quick = workspace_root().join("configs/quickstart.toml");
    let q = quick.to_str().unwrap();
    let mut args = small_run_args(user.to_str().unwrap(), q);
    args.push("--overwrite");
    let e = err_of(&robofft(&args));
    assert!(e.contains("thesis.txt") && e.contains("robofft did not write it"), "{e}");
    assert_eq!(snapshot(&user), before);
    std::fs::write(run.join("checkpoints/my_plot.png.txt"), "mine").unwrap();
    let mut args = small_run_args(run.to_str().unwrap(), q);
    args.push("--overwrite");
    let e = err_of(&robofft(&args));
    assert!(e.contains("my_plot.png.txt") && e.contains("did not write there"), "{e}");
    assert!(run.join("checkpoints/000004").is_dir());
    std::fs::remove_file(run.join("checkpoints/my_plot.png.txt")).unwrap();
    let out = ok(&robofft(&args));
    assert!(out.contains("[finetune]"), "{out}");
}

#[test]
fn an_output_that_holds_its_input_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let parent = dir.path().join("models");
    let ck = parent.join("tiny");
    ok(&init(&ck, &[]));
    let before = snapshot(&parent);
    // OUT is IN, OUT is IN's parent (with --force: it would be replaced, deleting IN).
    for out in [&ck, &parent] {
        let e = err_of(&robofft(&["convert", ck.to_str().unwrap(), out.to_str().unwrap(), "--layout", "openpi", "--force"]));
        assert!(e.contains("is or holds the input"), "{e}");
    }
    assert_eq!(snapshot(&parent), before);
    // export: an output holding the run.
    let runs = dir.path().join("runs");
    let run = small_run(&runs.join("r"));
    let e = err_of(&robofft(&["export", "--run", run.to_str().unwrap(), "--out", runs.to_str().unwrap(), "--force"]));
    assert!(e.contains("is or holds the run"), "{e}");
    assert!(run.join("checkpoints/000004").is_dir());
}

#[test]
fn two_exports_without_force_never_both_write() {
    let dir = tempfile::tempdir().unwrap();
    let run = small_run(&dir.path().join("run"));
    for round in 0..3 {
        let out = dir.path().join(format!("out{round}"));
        let spawn = || {
            Command::new(env!("CARGO_BIN_EXE_robofft"))
                .args(["export", "--run", run.to_str().unwrap(), "--out", out.to_str().unwrap(), "--step", if round % 2 == 0 { "3" } else { "4" }])
                .stdout(Stdio::null())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        };
        let (a, b) = (spawn(), spawn());
        let (a, b) = (a.wait_with_output().unwrap(), b.wait_with_output().unwrap());
        let wins = [&a, &b].iter().filter(|o| o.status.success()).count();
        assert_eq!(wins, 1, "exactly one export may write {}: {} / {}", out.display(), String::from_utf8_lossy(&a.stderr), String::from_utf8_lossy(&b.stderr));
        let loser = if a.status.success() { &b } else { &a };
        assert_eq!(loser.status.code(), Some(1));
    }
}

#[test]
fn resume_keeps_the_metrics_history_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let run = small_run(&dir.path().join("run"));
    let metrics = run.join("metrics.jsonl");
    let original = std::fs::read(&metrics).unwrap();
    let lines: Vec<&[u8]> = original.split(|&b| b == b'\n').filter(|l| !l.is_empty()).collect();
    assert_eq!(lines.len(), 4);
    // A clean resume of a finished run rewrites nothing.
    ok(&robofft(&["finetune", "--resume", run.to_str().unwrap()]));
    assert_eq!(std::fs::read(&metrics).unwrap(), original);

    // One stray byte that is not UTF-8, and one damaged line: every other record stays exactly as it was
    // (no re-serialised float), the damaged one is set aside unchanged, with a warning.
    let mut damaged = original.clone();
    let second = lines[0].len() + 1;
    damaged[second + 3] = 0xff; // inside line 2
    std::fs::write(&metrics, &damaged).unwrap();
    let out = robofft(&["finetune", "--resume", run.to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    ok(&out);
    assert!(stderr.contains("line(s) 2 do not parse") && stderr.contains("metrics.set-aside.jsonl"), "{stderr}");
    let kept = std::fs::read(&metrics).unwrap();
    let kept_lines: Vec<&[u8]> = kept.split(|&b| b == b'\n').filter(|l| !l.is_empty()).collect();
    assert_eq!(kept_lines, vec![lines[0], lines[2], lines[3]], "the readable records, byte for byte");
    let aside = std::fs::read(run.join("metrics.set-aside.jsonl")).unwrap();
    assert_eq!(aside, [&damaged[second..second + lines[1].len()], b"\n"].concat(), "the damaged line is kept as it was");

    // Resuming from an older checkpoint (the newest corrupted): the later records are moved aside, not lost.
    let w = run.join("checkpoints/000004/pretrained_model/trained.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    std::fs::write(&metrics, &original).unwrap();
    std::fs::remove_file(run.join("metrics.set-aside.jsonl")).unwrap();
    let mut args = vec!["finetune", "--resume", run.to_str().unwrap()];
    args.extend(["--set", "rl.iterations=3"]);
    ok(&robofft(&args));
    let kept = std::fs::read(&metrics).unwrap();
    assert_eq!(kept, [lines[0], b"\n", lines[1], b"\n", lines[2], b"\n"].concat());
    assert_eq!(std::fs::read(run.join("metrics.set-aside.jsonl")).unwrap(), [lines[3], b"\n"].concat());
}

#[test]
fn nothing_is_written_through_a_link_planted_in_a_run_directory() {
    let dir = tempfile::tempdir().unwrap();
    let run = small_run(&dir.path().join("run"));
    let outside = dir.path().join("outside");
    std::fs::create_dir_all(&outside).unwrap();
    let victim = outside.join("victim.txt");
    std::fs::write(&victim, "precious").unwrap();
    let resume_more = |extra: &str| {
        let mut args = vec!["finetune".to_string(), "--resume".into(), run.to_str().unwrap().into(), "--set".into(), "rl.iterations=5".into()];
        if !extra.is_empty() {
            args.extend(["--set".into(), extra.into()]);
        }
        robofft(&args.iter().map(String::as_str).collect::<Vec<_>>())
    };

    // `.lock` → a user's file: refused, the file keeps its bytes.
    std::fs::remove_file(run.join(".lock")).unwrap();
    std::os::unix::fs::symlink(&victim, run.join(".lock")).unwrap();
    let e = err_of(&resume_more(""));
    assert!(e.contains(".lock is a symbolic link"), "{e}");
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
    std::fs::remove_file(run.join(".lock")).unwrap();

    // metrics.jsonl → a user's file: refused before anything is appended.
    let metrics = run.join("metrics.jsonl");
    std::fs::rename(&metrics, dir.path().join("metrics.keep")).unwrap();
    std::os::unix::fs::symlink(&victim, &metrics).unwrap();
    let e = err_of(&resume_more(""));
    assert!(e.contains("metrics.jsonl"), "{e}");
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious");
    std::fs::remove_file(&metrics).unwrap();
    std::fs::rename(dir.path().join("metrics.keep"), &metrics).unwrap();

    // checkpoints/ → a directory elsewhere: its `*.tmp<pid>` files are not cleaned, nothing is saved there.
    let elsewhere = outside.join("cks");
    std::fs::rename(run.join("checkpoints"), &elsewhere).unwrap();
    std::os::unix::fs::symlink(&elsewhere, run.join("checkpoints")).unwrap();
    std::fs::write(elsewhere.join("data.tmp1"), "a user's file that looks like a leftover").unwrap();
    let before = snapshot(&outside);
    let out = resume_more("");
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("symbolic link"), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(snapshot(&outside), before, "nothing outside the run directory changed");
    std::fs::remove_file(run.join("checkpoints")).unwrap();
    std::fs::rename(&elsewhere, run.join("checkpoints")).unwrap();

    // An atomic write's temp file, a live process's or a dead one's, is never cleaned by its name (it carries no
    // proof that robofft made it): both are named and kept.
    let live = run.join(format!("config.toml.tmp{}", std::process::id()));
    let dead = run.join("config.toml.tmp4194303");
    std::fs::write(&live, "in use").unwrap();
    std::fs::write(&dead, "left by a kill, or a user's").unwrap();
    let res = robofft(&["finetune", "--resume", run.to_str().unwrap()]);
    ok(&res);
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(live.exists() && dead.exists() && err.contains(&dead.display().to_string()), "{err}");
}

#[test]
fn a_resume_refuses_what_it_cannot_honour_and_names_the_way_back() {
    let dir = tempfile::tempdir().unwrap();
    let run = small_run(&dir.path().join("run"));
    let config = std::fs::read(run.join("config.toml")).unwrap();
    let other = dir.path().join("other");
    ok(&init(&other, &[]));
    for set in [format!("policy.checkpoint={}", other.display()), "rl.critic.hidden=[16]".into(), "rl.train_scope=\"full\"".into()] {
        let e = err_of(&robofft(&["finetune", "--resume", run.to_str().unwrap(), "--set", &set, "--set", "rl.iterations=6"]));
        assert!(e.contains(&format!("`--set {set}` cannot change on resume")), "{set}: {e}");
        assert_eq!(std::fs::read(run.join("config.toml")).unwrap(), config, "a refused resume changes nothing");
    }
    // Settings that only steer what comes next may change.
    ok(&robofft(&["finetune", "--resume", run.to_str().unwrap(), "--set", "rl.iterations=5", "--set", "eval.episodes=10"]));

    // The newest checkpoint verifies but does not load (a NaN in a trained tensor): refused, naming the older
    // checkpoints that verify and how to go back to one.
    let w = run.join("checkpoints/000005/pretrained_model/trained.safetensors");
    let mut t = candle_core::safetensors::load(&w, &Device::Cpu).unwrap();
    let (k, x) = t.iter().next().map(|(k, x)| (k.clone(), x.clone())).unwrap();
    let nan = (x.ones_like().unwrap() * f64::NAN).unwrap();
    t.insert(k, nan);
    candle_core::safetensors::save(&t, &w).unwrap();
    let e = err_of(&robofft(&["finetune", "--resume", run.to_str().unwrap(), "--set", "rl.iterations=6"]));
    assert!(e.contains("older checkpoints that verify: 000004, 000003") && e.contains("move") && e.contains("000005"), "{e}");

    // export without --step announces that it passes over the unusable newest checkpoint.
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() - 7]).unwrap();
    let out = robofft(&["export", "--run", run.to_str().unwrap(), "--out", dir.path().join("e").to_str().unwrap()]);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(ok(&out).contains("exported iteration 4"));
    assert!(stderr.contains("000005 is unusable") && stderr.contains("iteration 4, instead"), "{stderr}");
}

/// Spawns robofft, waits for `ready` in its stdout, sends `signal`, and returns (exit code, stdout, stderr, seconds from
/// the signal to the exit).
fn interrupt_when(args: &[&str], ready: &str, signal: i32) -> (Option<i32>, String, String, f64) {
    use std::io::{BufRead, Read};
    let mut child = Command::new(env!("CARGO_BIN_EXE_robofft")).args(args).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let mut stdout = std::io::BufReader::new(child.stdout.take().unwrap());
    let mut seen = String::new();
    let mut line = String::new();
    while stdout.read_line(&mut line).unwrap() > 0 {
        seen.push_str(&line);
        if line.contains(ready) {
            break;
        }
        line.clear();
    }
    assert!(seen.contains(ready), "never saw `{ready}`:\n{seen}");
    let t0 = std::time::Instant::now();
    unsafe {
        libc::kill(child.id() as i32, signal);
    }
    let mut rest = String::new();
    stdout.read_to_string(&mut rest).unwrap();
    let mut err = String::new();
    child.stderr.take().unwrap().read_to_string(&mut err).unwrap();
    let status = child.wait().unwrap();
    (status.code(), seen + &rest, err, t0.elapsed().as_secs_f64())
}

#[test]
fn an_interrupted_run_exits_non_zero_says_where_it_stopped_and_exports_nothing() {
    let dir = tempfile::tempdir().unwrap();
    // quickstart: Ctrl-C during the RL iterations → no export, 130.
    let out = dir.path().join("qs");
    let (code, stdout, stderr, _) = interrupt_when(
        &["quickstart", "--out", out.to_str().unwrap(), "--set", &format!("run.out_dir={}", dir.path().join("runs").display()), "--set", "eval.every=0"],
        "[it    2/",
        libc::SIGINT,
    );
    assert_eq!(code, Some(130), "{stdout}\n{stderr}");
    assert!(stderr.contains("stop requested") && stderr.contains("interrupted"), "{stderr}");
    assert!(!out.exists(), "an interrupted quickstart exports nothing");
    assert!(!stdout.contains("exported"), "{stdout}");

    // finetune with long updates: the first Ctrl-C stops it part-way through an update, within seconds, saves
    // nothing of that iteration, and says how to resume.
    let quick = workspace_root().join("configs/quickstart.toml");
    let run = dir.path().join("long");
    let mut args = small_run_args(run.to_str().unwrap(), quick.to_str().unwrap());
    args.extend(["--set", "rl.ppo.update_epochs=400"]);
    let (code, stdout, stderr, secs) = interrupt_when(&args, "[finetune] base weights", libc::SIGINT);
    // (The signal may land in the first, short rollout; then nothing is saved either: no iteration finished.)
    assert_eq!(code, Some(130), "{stdout}\n{stderr}");
    assert!(secs < 20.0, "honoured within seconds, not after {secs:.0} s");
    assert!(stderr.contains("of iteration 1") && stderr.contains("--resume"), "{stderr}");
    assert!(!run.join("checkpoints/000001").exists());
    // SIGTERM between iterations: the finished iteration is saved, 143.
    let run = dir.path().join("term");
    let args = small_run_args(run.to_str().unwrap(), quick.to_str().unwrap());
    let (code, stdout, stderr, _) = interrupt_when(&args, "[it    1/", libc::SIGTERM);
    assert_eq!(code, Some(143), "{stdout}\n{stderr}");
    assert!(stderr.contains("interrupted") && stderr.contains(&format!("robofft finetune --resume {}", run.display())), "{stderr}");
    ok(&robofft(&["finetune", "--resume", run.to_str().unwrap()]));
    assert!(run.join("checkpoints/000004").is_dir());
}

#[test]
fn an_interrupted_study_reports_its_runs_as_interrupted_not_done() {
    let dir = tempfile::tempdir().unwrap();
    let study = dir.path().join("study.toml");
    write_two_arm_study(&study, "interrupted study", "[0]", 40, 10, "");
    let out = dir.path().join("out");
    // SIGTERM to the study alone (as a scheduler sends it): passed on to its runs, which stop and stay resumable.
    // Sent once both runs are under way (their logs show their first iteration).
    let child = Command::new(env!("CARGO_BIN_EXE_robofft"))
        .args(["study", "--config", study.to_str().unwrap(), "--out", out.to_str().unwrap()])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    let started = |arm: &str| std::fs::read_to_string(out.join(format!("runs/{arm}-s0.log"))).is_ok_and(|l| l.contains("[it    1/"));
    while !(started("robofft") && started("flow_sde")) {
        assert!(t0.elapsed().as_secs() < 300, "the runs never started: {:?}", std::fs::read_dir(out.join("runs")).map(|d| d.count()));
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    let t1 = std::time::Instant::now();
    unsafe {
        libc::kill(child.id() as i32, libc::SIGTERM);
    }
    let o = child.wait_with_output().unwrap();
    let (code, stdout, stderr, secs) =
        (o.status.code(), String::from_utf8_lossy(&o.stdout).into_owned(), String::from_utf8_lossy(&o.stderr).into_owned(), t1.elapsed().as_secs_f64());
    assert_eq!(code, Some(143), "{stdout}\n{stderr}");
    assert!(secs < 60.0, "{secs:.0} s");
    assert!(stdout.contains("[study] interrupted: RoboFFT seed 0") && stdout.contains("[study] interrupted: Flow-SDE seed 0"), "{stdout}");
    assert!(!stdout.contains("[study] done"), "{stdout}");
    assert!(!out.join("study.md").exists());
}
