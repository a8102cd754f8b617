//! The corruption sweep (issue #22): random corruptions of every file of a run directory and of a checkpoint —
//! truncated, bytes flipped, replaced by a symlink (to a file outside, to /dev/zero, dangling), a FIFO or a
//! directory — each on a fresh copy, followed by `info`, `export`/`convert` and `finetune --resume`. Every
//! command ends with rc 0 or 1 within its time limit (a panic, an abort, a signal or a hang fails), nothing
//! outside the scratch directory changes, and a resume that succeeds keeps every metrics record up to the
//! iteration it resumed from, byte for byte. Seeded: a failure prints the case, which reruns the same way.

use super::common::*;
use super::planted::{mkfifo, robofft_timed, small_run};
use std::time::{Duration, Instant, SystemTime};

const SEED: u64 = 22;
/// Cases: the sweep runs in about a minute on 2 cores.
const CASES: usize = 240;
/// Longer than any command on these tiny inputs takes (a resume redoing an iteration: seconds): past it, a hang.
const CHILD_LIMIT: Duration = Duration::from_secs(20);

/// Every non-directory entry below `root` (files and symlinks), relative, sorted.
fn entries(root: &Path, rel: &Path, out: &mut Vec<PathBuf>) {
    let mut v: Vec<_> = std::fs::read_dir(root.join(rel)).unwrap().map(|e| e.unwrap()).collect();
    v.sort_by_key(|e| e.file_name());
    for e in v {
        let r = rel.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            entries(root, &r, out);
        } else {
            out.push(r);
        }
    }
}

#[derive(Debug, Clone, Copy)]
enum Corruption {
    Truncate,
    Flip,
    LinkOutside,
    LinkDevZero,
    LinkDangling,
    Fifo,
    Dir,
}

const ALL: [Corruption; 7] =
    [Corruption::Truncate, Corruption::Flip, Corruption::LinkOutside, Corruption::LinkDevZero, Corruption::LinkDangling, Corruption::Fifo, Corruption::Dir];

/// Applies `c` to `p`; returns a description of exactly what was done (to reproduce it).
fn corrupt(p: &Path, c: Corruption, rng: &mut rand::rngs::StdRng, outside: &Path) -> String {
    let meta = std::fs::symlink_metadata(p).unwrap();
    let len = if meta.file_type().is_symlink() { 0 } else { meta.len() };
    let replace = |p: &Path| {
        if std::fs::symlink_metadata(p).is_ok_and(|m| m.is_dir()) {
            std::fs::remove_dir_all(p).unwrap()
        } else {
            std::fs::remove_file(p).unwrap()
        }
    };
    match c {
        Corruption::Truncate | Corruption::Flip if meta.file_type().is_symlink() || len == 0 => {
            // Nothing to cut or flip: replace by a FIFO instead (the link `checkpoints/last`, an empty file).
            replace(p);
            mkfifo(p);
            "fifo (instead of truncating/flipping a link or an empty file)".into()
        }
        Corruption::Truncate => {
            let to = rng.random_range(0..len);
            std::fs::OpenOptions::new().write(true).open(p).unwrap().set_len(to).unwrap();
            format!("truncated {len} → {to} bytes")
        }
        Corruption::Flip => {
            let mut b = std::fs::read(p).unwrap();
            let n = rng.random_range(1..=4usize);
            // Half of the flips land in the first 256 bytes, where headers and JSON structure are.
            let at: Vec<usize> =
                (0..n).map(|_| if rng.random_bool(0.5) { rng.random_range(0..b.len().min(256)) } else { rng.random_range(0..b.len()) }).collect();
            for &i in &at {
                b[i] ^= rng.random_range(1..=255u8);
            }
            std::fs::write(p, &b).unwrap();
            format!("flipped bytes at {at:?} of {len}")
        }
        Corruption::LinkOutside => {
            replace(p);
            std::os::unix::fs::symlink(outside.join("sentinel"), p).unwrap();
            "symlink to the sentinel outside".into()
        }
        Corruption::LinkDevZero => {
            replace(p);
            std::os::unix::fs::symlink("/dev/zero", p).unwrap();
            "symlink to /dev/zero".into()
        }
        Corruption::LinkDangling => {
            replace(p);
            std::os::unix::fs::symlink(outside.join("no-such-file"), p).unwrap();
            "dangling symlink".into()
        }
        Corruption::Fifo => {
            replace(p);
            mkfifo(p);
            "fifo".into()
        }
        Corruption::Dir => {
            replace(p);
            std::fs::create_dir(p).unwrap();
            "directory".into()
        }
    }
}

/// What outside the scratch directory must not change: the sentinel's bytes and mtime, the directory's listing.
fn outside_state(outside: &Path) -> (Vec<u8>, SystemTime, Vec<std::ffi::OsString>) {
    let s = outside.join("sentinel");
    let mut names: Vec<_> = std::fs::read_dir(outside).unwrap().map(|e| e.unwrap().file_name()).collect();
    names.sort();
    (std::fs::read(&s).unwrap(), std::fs::metadata(&s).unwrap().modified().unwrap(), names)
}

/// The iteration a successful resume continued from (`resumed from … (iteration N, …`), 0 when it started over.
fn resumed_from(stdout: &str) -> u64 {
    stdout.split("(iteration ").nth(1).and_then(|r| r.split(|c: char| !c.is_ascii_digit()).next()).and_then(|n| n.parse().ok()).unwrap_or(0)
}

#[test]
fn random_corruptions_of_every_file_end_in_rc_0_or_1_and_touch_nothing_outside() {
    let t0 = Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let outside = dir.path().join("outside");
    std::fs::create_dir(&outside).unwrap();
    std::fs::write(outside.join("sentinel"), b"the user's file: must keep these bytes\n").unwrap();
    let scratch = dir.path().join("scratch");
    std::fs::create_dir(&scratch).unwrap();
    let ck = dir.path().join("ck");
    ok(&robofft(&["init", "--preset", "tiny", "--out", ck.to_str().unwrap()]));
    let run = small_run();
    let before = outside_state(&outside);
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();

    // (which tree, relative file) over every file of both.
    let mut targets: Vec<(bool, PathBuf)> = vec![];
    for (is_run, root) in [(true, run), (false, ck.as_path())] {
        let mut v = vec![];
        entries(root, Path::new(""), &mut v);
        targets.extend(v.into_iter().filter(|r| !r.starts_with(".lock")).map(|r| (is_run, r)));
    }
    let mut rng = rand::rngs::StdRng::seed_from_u64(SEED);
    // Every file once (in a random order), then random picks for the rest of the cases.
    let mut order: Vec<usize> = (0..targets.len()).collect();
    for i in (1..order.len()).rev() {
        order.swap(i, rng.random_range(0..=i));
    }
    while order.len() < CASES {
        order.push(rng.random_range(0..targets.len()));
    }
    let mut failures = vec![];
    for (case, &t) in order.iter().enumerate() {
        let (is_run, rel) = &targets[t];
        let c = ALL[rng.random_range(0..ALL.len())];
        let copy = scratch.join(format!("case{case}"));
        copy_tree(if *is_run { run } else { &ck }, &copy);
        let what = corrupt(&copy.join(rel), c, &mut rng, &outside);
        let label = format!("case {case} (seed {SEED}): {} {} — {what}", if *is_run { "run" } else { "checkpoint" }, rel.display());
        let (cs, os) = (copy.to_str().unwrap().to_string(), scratch.join(format!("out{case}")).to_str().unwrap().to_string());
        let pm = format!("{cs}/checkpoints/000002/pretrained_model");
        // One case in eight resumes one iteration more (a real training step on the corrupt copy).
        let more = *is_run && rng.random_range(0..8) == 0;
        let mut cmds: Vec<Vec<String>> = vec![];
        let v = |a: &[&str]| a.iter().map(|s| s.to_string()).collect::<Vec<String>>();
        if *is_run {
            cmds.push(v(&["info", &pm]));
            cmds.push(v(&["export", "--run", &cs, "--out", &os]));
            let mut r = v(&["finetune", "--resume", &cs]);
            if more {
                r.extend(v(&["--set", "rl.iterations=3"]));
            }
            cmds.push(r);
        } else {
            cmds.push(v(&["info", &cs]));
            cmds.push(v(&["convert", &cs, &os, "--layout", "openpi"]));
        }
        for cmd in &cmds {
            let args: Vec<&str> = cmd.iter().map(String::as_str).collect();
            let out = match robofft_timed(&args, Some(&scratch), &[], CHILD_LIMIT) {
                Ok(o) => o,
                Err(e) => {
                    failures.push(format!("{label}: {e}"));
                    continue;
                }
            };
            let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
            if !matches!(out.status.code(), Some(0 | 1)) || stderr.contains("panicked") {
                failures.push(format!("{label}: `{}` ended with {:?}\n{stderr}", cmd.join(" "), out.status));
            }
            // A resume that succeeds keeps every record up to where it resumed, byte for byte, and loses none at all:
            // what it does not keep is in metrics.set-aside.jsonl, unchanged.
            if cmd[0] == "finetune" && out.status.success() && rel != Path::new("metrics.jsonl") {
                let from = resumed_from(&stdout);
                let now = std::fs::read_to_string(copy.join("metrics.jsonl")).unwrap_or_default();
                for line in metrics
                    .lines()
                    .filter(|l| serde_json::from_str::<serde_json::Value>(l).ok().and_then(|r| r["iteration"].as_u64()).is_some_and(|i| i <= from))
                {
                    if !now.lines().any(|l| l == line) {
                        failures.push(format!("{label}: the resume from iteration {from} lost the record {}…", &line[..line.len().min(120)]));
                    }
                }
                let aside = std::fs::read_to_string(copy.join("metrics.set-aside.jsonl")).unwrap_or_default();
                for line in metrics.lines().filter(|l| !l.is_empty()) {
                    if !now.lines().chain(aside.lines()).any(|l| l == line) {
                        failures.push(format!("{label}: the resume from iteration {from} neither kept nor set aside {}…", &line[..line.len().min(120)]));
                    }
                }
            }
        }
        if outside_state(&outside) != before {
            failures.push(format!("{label}: changed what is outside the scratch directory"));
        }
        let _ = std::fs::remove_dir_all(&copy);
        let _ = std::fs::remove_dir_all(scratch.join(format!("out{case}")));
    }
    eprintln!("sweep: {} cases over {} files in {:.1} s", order.len(), targets.len(), t0.elapsed().as_secs_f64());
    assert!(failures.is_empty(), "{} failures:\n{}", failures.len(), failures.join("\n\n"));
}
