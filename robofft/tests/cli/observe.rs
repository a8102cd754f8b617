//! Runs researchers can watch and reproduce (#35): TensorBoard's own reader (the `tensorboard` package of the
//! reference venv) reads a run's event files back equal to metrics.jsonl, value for value and step for step,
//! also after a resume from an older checkpoint; train.log and provenance.json stay whole across sessions;
//! `--print-config` writes nothing; usage errors exit 2.

use crate::common::*;
use std::collections::BTreeMap;
use std::path::Path;

/// What TensorBoard's EventAccumulator reads from one event directory: scalars by tag as (step, value) in file
/// order, and text summaries by tag.
struct Read {
    scalars: BTreeMap<String, Vec<(i64, Option<f32>)>>,
    text: BTreeMap<String, Vec<(i64, String)>>,
}

const READER: &str = r#"
import json, math, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
ea = EventAccumulator(sys.argv[1], size_guidance={"scalars": 0, "tensors": 0})
ea.Reload()
tags = ea.Tags()
num = lambda v: None if math.isnan(v) else v
print(json.dumps({
    "scalars": {t: [[e.step, num(e.value)] for e in ea.Scalars(t)] for t in tags["scalars"]},
    "text": {t: [[e.step, e.tensor_proto.string_val[0].decode()] for e in ea.Tensors(t)] for t in tags["tensors"]},
}))
"#;

fn read_events(dir: &Path) -> Read {
    let out = Command::new(reference_python()).args(["-c", READER, dir.to_str().unwrap()]).output().unwrap();
    assert!(out.status.success(), "TensorBoard's reader failed on {}: {}", dir.display(), String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let pairs =
        |v: &serde_json::Value| -> Vec<(i64, serde_json::Value)> { v.as_array().unwrap().iter().map(|p| (p[0].as_i64().unwrap(), p[1].clone())).collect() };
    Read {
        // Values as f32, the event files' scalar type (the JSON between carries TensorBoard's widened f64).
        scalars: v["scalars"]
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, x)| (k.clone(), pairs(x).into_iter().map(|(s, v)| (s, v.as_f64().map(|v| v as f32))).collect()))
            .collect(),
        text: v["text"]
            .as_object()
            .unwrap()
            .iter()
            .map(|(k, x)| (k.clone(), pairs(x).into_iter().map(|(s, v)| (s, v.as_str().unwrap().to_string())).collect()))
            .collect(),
    }
}

/// metrics.jsonl as TensorBoard should show it: every numeric value but the step and time keys, by tag, at
/// step = `step_key`, as f32 (the event files' scalar type).
fn expected(run: &Path, step_key: &str) -> BTreeMap<String, Vec<(i64, Option<f32>)>> {
    let mut out: BTreeMap<String, Vec<(i64, Option<f32>)>> = BTreeMap::new();
    for l in std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().lines() {
        let r: serde_json::Value = serde_json::from_str(l).unwrap();
        let step = r[step_key].as_i64().unwrap();
        for (k, v) in r.as_object().unwrap() {
            if ["iteration", "env_steps", "wall_time"].contains(&k.as_str()) {
                continue;
            }
            if let Some(x) = v.as_f64() {
                out.entry(k.clone()).or_default().push((step, Some(x as f32).filter(|x| !x.is_nan())));
            }
        }
    }
    out
}

/// The event files of `run` hold exactly metrics.jsonl (both views), one value per step, and the config.
fn assert_board_matches(run: &Path) {
    for (dir, key) in [(run.join("tensorboard"), "iteration"), (run.join("tensorboard/by_env_steps"), "env_steps")] {
        let got = read_events(&dir);
        let want = expected(run, key);
        assert_eq!(got.scalars.keys().collect::<Vec<_>>(), want.keys().collect::<Vec<_>>(), "{}: the tags", dir.display());
        for (tag, w) in &want {
            let g = &got.scalars[tag];
            // f32 both sides: equal exactly.
            assert_eq!(g, w, "{}: {tag} step for step", dir.display());
        }
        let config = &got.text["config"];
        assert_eq!(config.len(), 1, "one config summary");
        assert!(config[0].1.contains("[rl]") && config[0].1.contains("preset = \"none\""), "{}", config[0].1);
    }
}

#[test]
fn tensorboard_reads_back_metrics_jsonl_across_a_resume_from_an_older_checkpoint_and_logs_stay_whole() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let q = quick.to_str().unwrap();
    let run = dir.path().join("run");
    let r = run.to_str().unwrap();
    let mut args = small_run_args(r, q);
    args.extend(["--set", "eval.every=2", "--set", "eval.episodes=4"]);
    ok(&robofft(&args));
    let iters = |run: &Path| metric_series(run, "env/success_once").iter().map(|p| p.0).collect::<Vec<_>>();
    assert_eq!(iters(&run), vec![1, 2, 3, 4]);
    assert_eq!(metric_series(&run, "eval/success").iter().map(|p| p.0).collect::<Vec<_>>(), vec![0, 2, 4]);
    assert_board_matches(&run);

    // Resume from iteration 2 (the newer checkpoints gone), with a change: iterations 3 and 4 are done again, 5
    // is new; TensorBoard must show one value per step, the new ones.
    let before: Vec<f64> = metric_series(&run, "train/actor/lr").iter().map(|p| p.1).collect();
    for it in ["000003", "000004"] {
        std::fs::remove_dir_all(run.join("checkpoints").join(it)).unwrap();
    }
    let out = ok(&robofft(&["finetune", "--resume", r, "--set", "rl.iterations=5", "--set", "rl.optim.actor_lr=0.0002"]));
    assert!(out.contains("resumed from") && out.contains("iteration 2"), "{out}");
    assert_eq!(iters(&run), vec![1, 2, 3, 4, 5]);
    let after: Vec<f64> = metric_series(&run, "train/actor/lr").iter().map(|p| p.1).collect();
    assert_eq!(after[..2], before[..2]);
    assert_ne!(after[2], before[2], "iteration 3 was done again with the new learning rate");
    assert_board_matches(&run);
    let files = |d: &Path| std::fs::read_dir(d).unwrap().filter_map(|e| e.ok()).filter(|e| e.path().is_file()).count();
    assert_eq!((files(&run.join("tensorboard")), files(&run.join("tensorboard/by_env_steps"))), (1, 1), "the replaced event files are gone");

    // `robofft tensorboard` makes them again from metrics.jsonl (a run from before event files).
    std::fs::remove_dir_all(run.join("tensorboard")).unwrap();
    let out = ok(&robofft(&["tensorboard", "--run", r]));
    assert!(out.contains("tensorboard --logdir"), "{out}");
    assert_board_matches(&run);

    // train.log: both sessions, every line stamped with its UTC time, the first session's lines kept.
    let log = std::fs::read_to_string(run.join("train.log")).unwrap();
    let stamp = |l: &str| {
        let b = l.as_bytes();
        l.len() > 25 && b[4] == b'-' && b[10] == b'T' && b[19] == b'.' && b[23] == b'Z' && b[24] == b' ' && l[..4].bytes().all(|c| c.is_ascii_digit())
    };
    assert!(log.lines().all(stamp), "an unstamped line in train.log:\n{log}");
    let pos = |needle: &str| log.find(needle).unwrap_or_else(|| panic!("train.log lacks {needle:?}:\n{log}"));
    assert!(pos("[finetune] start of") < pos("[it    4/4]"));
    assert!(pos("[it    4/4]") < pos("[finetune] resume of") && pos("[finetune] resume of") < pos("[it    5/5]"));
    assert!(log.contains("elapsed") && log.contains("eta "), "the iteration line's elapsed time and ETA");
    // metrics records carry their wall-clock time.
    let first: serde_json::Value = serde_json::from_str(std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().lines().next().unwrap()).unwrap();
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64();
    assert!(first["wall_time"].as_f64().is_some_and(|t| t > now - 3600.0 && t <= now), "{first}");

    // provenance.json: both sessions; the first one's config and overrides kept after the resume rewrote config.toml.
    let p: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("provenance.json")).unwrap()).unwrap();
    let s = p["sessions"].as_array().unwrap();
    assert_eq!(s.iter().map(|x| x["kind"].as_str().unwrap()).collect::<Vec<_>>(), ["start", "resume"]);
    assert!(s[0]["config"].as_str().unwrap().contains("iterations = 4") && s[1]["config"].as_str().unwrap().contains("iterations = 5"));
    assert!(std::fs::read_to_string(run.join("config.toml")).unwrap().contains("iterations = 5"));
    assert!(s[0]["overrides"].as_array().unwrap().iter().any(|o| o == "rl.iterations=4"), "{}", s[0]["overrides"]);
    assert_eq!(s[1]["overrides"], serde_json::json!(["rl.iterations=5", "rl.optim.actor_lr=0.0002"]));
    for x in s {
        let commit = x["robofft"]["git_commit"].as_str().unwrap();
        assert!(commit.len() == 40 && commit.bytes().all(|b| b.is_ascii_hexdigit()), "built from a git checkout: {commit}");
        assert!(x["robofft"]["git_dirty"].is_boolean(), "whether the build had uncommitted changes: {}", x["robofft"]);
        assert_eq!(x["robofft"]["version"].as_str(), Some(env!("CARGO_PKG_VERSION")));
        assert!(x["command_line"].as_array().unwrap().iter().any(|a| a == "finetune"));
        assert!(x["host"].as_str().is_some_and(|h| !h.is_empty()) && x["cpu"]["logical_cpus"].as_u64().is_some_and(|n| n >= 1));
        assert!(x["started_at"].as_str().is_some_and(|t| t.ends_with('Z')));
    }
}

#[test]
fn print_config_writes_nothing_and_its_output_loads_back() {
    let dir = tempfile::tempdir().unwrap();
    let quick = workspace_root().join("configs/quickstart.toml");
    let run_in = |args: &[&str]| Command::new(env!("CARGO_BIN_EXE_robofft")).args(args).current_dir(dir.path()).output().unwrap();
    let out = run_in(&["finetune", "--config", quick.to_str().unwrap(), "--set", "rl.iterations=7", "--print-config"]);
    let printed = ok(&out);
    assert!(printed.contains("iterations = 7") && printed.contains("preset = \"none\""), "{printed}");
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "--print-config made something in the working directory");
    // The printed config is a config: printed again from a file, it is the same.
    let saved = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(saved.path(), &printed).unwrap();
    assert_eq!(ok(&run_in(&["finetune", "--config", saved.path().to_str().unwrap(), "--print-config"])), printed);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

#[test]
fn usage_errors_exit_2_and_work_errors_exit_1() {
    for args in [&["convert", "a", "b", "--layout", "jax"][..], &["finetune", "--no-such-flag"], &["eval", "--checkpoint", "x", "--device", "tpu"]] {
        let out = robofft(args);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {}", String::from_utf8_lossy(&out.stderr));
    }
    let e = robofft(&["convert", "a", "b", "--layout", "jax"]);
    assert!(String::from_utf8_lossy(&e.stderr).contains("invalid value 'jax' for '--layout <LAYOUT>'"));
    assert_eq!(robofft(&["info", "/no/such/checkpoint"]).status.code(), Some(1));
}

/// Decodes a video with PyAV (FFmpeg's libavcodec, the reference venv's `av` package) and compares every
/// decoded frame with the source frames (raw RGB, `w*h*3` bytes each, in `raw`): codec, size, frame count,
/// frame rate and the mean absolute error per frame.
const DECODER: &str = r#"
import json, sys
import av, numpy as np
path, raw, w, h = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
src = np.fromfile(raw, dtype=np.uint8).reshape(-1, h, w, 3).astype(np.int32) if raw else None
with av.open(path) as c:
    s = c.streams.video[0]
    out = {"container": c.format.name, "codec": s.codec_context.name, "width": s.codec_context.width,
           "height": s.codec_context.height, "rate": float(s.average_rate), "mae": [], "frames": 0}
    for i, f in enumerate(c.decode(s)):
        out["frames"] += 1
        if src is not None:
            img = f.to_ndarray(format="rgb24").astype(np.int32)[:h, :w]
            out["mae"].append(float(np.abs(img - src[i]).mean()))
print(json.dumps(out))
"#;

pub(crate) fn decode_video(path: &Path, raw: Option<(&Path, usize, usize)>) -> serde_json::Value {
    let (raw, w, h) = raw.map_or((String::new(), 0, 0), |(p, w, h)| (p.to_str().unwrap().to_string(), w, h));
    let out = Command::new(reference_python()).args(["-c", DECODER, path.to_str().unwrap(), &raw, &w.to_string(), &h.to_string()]).output().unwrap();
    assert!(out.status.success(), "PyAV failed on {}: {}", path.display(), String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Evaluation videos are H.264 in MP4, encoded in-process (no ffmpeg binary is looked for): FFmpeg's own
/// decoder reads back every frame at the source's size and 10 fps, close to the source pixels. Tolerance: a
/// mean absolute error below 8 (of 255) per frame — QP 18–24 on this scene measured 1.3–3.9 (64×48, 63×47 and
/// 4×4 sources); a wrong colour conversion, a swapped channel or a frame out of order gives tens. An odd side
/// is padded to even (4:2:0 chroma), a side under 16 to one macroblock; the source's pixels are the top-left.
#[test]
fn eval_videos_are_h264_mp4_that_ffmpeg_decodes_frame_for_frame() {
    let dir = tempfile::tempdir().unwrap();
    for (w, h, n) in [(64usize, 48usize, 23usize), (63, 47, 7), (4, 4, 2)] {
        let frames: Vec<_> = (0..n)
            .map(|t| {
                let mut data = vec![0u8; w * h * 3];
                for y in 0..h {
                    for x in 0..w {
                        // A saturated square moving 2 pixels a frame, its edges on even pixels: 4:2:0 chroma
                        // (one colour per 2×2 block) then never mixes square and background in one block.
                        let (dx, dy) = (x as isize - 2 * t as isize, y as isize - (h as isize / 4) * 2 + 4);
                        let inside = (0..8).contains(&dx) && (0..8).contains(&dy);
                        let px = if inside { [230, 60, 40] } else { [(40 + x * 2) as u8, (50 + y * 3) as u8, 120] };
                        data[(y * w + x) * 3..][..3].copy_from_slice(&px);
                    }
                }
                robofft_model::preprocess::RgbImage { width: w, height: h, data }
            })
            .collect();
        let stem = dir.path().join(format!("eval_episode_0_success_{w}x{h}"));
        let path = robofft_run::video::write_video(&stem, &frames).unwrap();
        assert_eq!(path.extension().unwrap(), "mp4");
        let raw = dir.path().join(format!("src_{w}x{h}.rgb"));
        std::fs::write(&raw, frames.iter().flat_map(|f| f.data.iter().copied()).collect::<Vec<u8>>()).unwrap();
        let v = decode_video(&path, Some((&raw, w, h)));
        assert_eq!(v["codec"], "h264", "{v}");
        assert!(v["container"].as_str().unwrap().contains("mp4"), "{v}");
        let padded = |n: usize| (n + n % 2).max(16) as u64;
        assert_eq!((v["width"].as_u64(), v["height"].as_u64()), (Some(padded(w)), Some(padded(h))), "{v}");
        assert_eq!(v["frames"].as_u64(), Some(n as u64), "{v}");
        assert!((v["rate"].as_f64().unwrap() - 10.0).abs() < 1e-6, "{v}");
        let mae: Vec<f64> = v["mae"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
        assert!(mae.iter().all(|&e| e < 8.0), "per-frame mean absolute error {mae:?}");
        // Written through a temp file and renamed: nothing else is left beside it.
        let left: Vec<_> =
            std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).filter(|n| n.starts_with('.')).collect();
        assert!(left.is_empty(), "{left:?}");
    }
}
