//! The LIBERO bridge against real LIBERO (robosuite 1.4 + MuJoCo, EGL on Mesa): the venv that
//! `scripts/setup_libero.sh` installs, worker processes that are this package's `robofft` binary.
//! Kept small (a few envs, tens of steps): one rendered step costs about 0.1–0.25 s on a CPU core.
// Tests plant and read files freely (links, FIFOs, a user's files): the std calls robofft itself avoids.
#![allow(clippy::disallowed_methods)]

use robofft_env::VecEnv;
use robofft_libero_bridge::{LiberoConfig, LiberoEnv, StepLimit, Suite};
use std::time::Duration;

#[path = "shared/local_ray.rs"]
mod local_ray;
use local_ray::LocalRay;

fn config(suite: Suite, envs: usize, workers: usize) -> LiberoConfig {
    LiberoConfig { suite, num_envs: envs, num_workers: workers, worker_exe: Some(env!("CARGO_BIN_EXE_robofft").into()), ..Default::default() }
}

fn max_abs_u8(a: &[u8], b: &[u8]) -> u8 {
    a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap_or(0)
}

#[test]
fn observations_state_and_actions_follow_openpi_conventions() {
    let mut env = LiberoEnv::new(config(Suite::Spatial, 1, 1)).expect("LIBERO env");
    assert_eq!(env.tasks.len(), 10);
    assert!(env.tasks.iter().all(|t| t.num_init_states == 50), "the benchmark's 50 fixed init states per task");
    assert_eq!(env.max_steps(), 220, "openpi's eval limit for libero_spatial");
    assert_eq!(env.action_dim(), 7);

    let obs = env.reset(0, 3).unwrap();
    assert_eq!(env.episode_task(3), (0, 3));
    assert_eq!(obs.prompt, env.tasks[0].language);
    assert_eq!(obs.images.len(), 3);
    assert_eq!(obs.image_masks, vec![true, true, false], "agentview, wrist, masked right wrist");
    for img in &obs.images {
        assert_eq!((img.height, img.width, img.data.len()), (256, 256, 256 * 256 * 3));
    }
    assert!(obs.images[2].data.iter().all(|&x| x == 0));

    // The 180° rotation, against robosuite's raw frames.
    let (meta, raw) = env.raw_frame(0).unwrap();
    for (cam, raw) in raw.iter().enumerate() {
        assert_eq!(obs.images[cam], raw.rotate_180(), "camera {cam} is the raw frame rotated by 180°");
        assert_ne!(&obs.images[cam], raw, "camera {cam}: a rendered scene is not rotation-symmetric");
    }
    assert_eq!(meta.images, vec![[256, 256, 3], [256, 256, 3]]);

    // The 8-D state, against robosuite's own values and its quat2axisangle.
    let r = env.raw_state(0).unwrap();
    let want: Vec<f64> = ["eef_pos", "axis_angle", "gripper_qpos"]
        .iter()
        .flat_map(|k| r[*k].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect::<Vec<_>>())
        .collect();
    assert_eq!(obs.state.len(), 8);
    for (i, (&got, &w)) in obs.state.iter().zip(&want).enumerate() {
        assert!((got as f64 - w).abs() < 1e-6, "state[{i}] = {got}, robosuite gives {w}");
    }

    // An init state reproduces the same first observation; another init state is another scene.
    let again = env.reset(0, 3).unwrap();
    assert_eq!(again.state, obs.state);
    assert!(max_abs_u8(&again.images[0].data, &obs.images[0].data) <= 1, "same init state, same agentview");
    let other = env.reset(0, 4).unwrap();
    assert_ne!(other.state, obs.state, "init state 4 differs from init state 3");

    // Scripted delta-EEF actions move the end effector in the commanded direction.
    let start = other.state.clone();
    let mut last = start.clone();
    for _ in 0..8 {
        let (o, out) = env.step(&[0], &[vec![1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]]).unwrap().pop().unwrap();
        assert!(!out.done());
        last = o.state;
    }
    let dx = last[0] - start[0];
    assert!(dx > 0.03, "+x for 8 steps moved the eef by {dx} m in x");
    assert!((last[1] - start[1]).abs() < dx / 3.0 && (last[2] - start[2]).abs() < dx / 3.0, "motion stays mostly along x: {start:?} → {last:?}");
    let before_up = last.clone();
    for _ in 0..6 {
        last = env.step(&[0], &[vec![0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]]).unwrap().pop().unwrap().0.state;
    }
    assert!(last[2] - before_up[2] > 0.02, "+z moved the eef up: {before_up:?} → {last:?}");
    assert!(last[6] < before_up[6], "closing the gripper (+1) brings the fingers together: {} → {}", before_up[6], last[6]);

    // Bad input is refused with a message, not sent to the simulator.
    let e = env.step(&[0], &[vec![0.0; 6]]).unwrap_err().to_string();
    assert!(e.contains("7-D"), "{e}");
    let e = env.step(&[0], &[vec![f32::NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]).unwrap_err().to_string();
    assert!(e.contains("non-finite"), "{e}");
}

#[test]
fn success_is_detected_when_the_goal_holds_and_episodes_are_recorded() {
    let mut cfg = config(Suite::Object, 1, 1);
    cfg.record_frames = true;
    // Frames are counted, not looked at: llvmpipe renders them 3× faster without shadows, reflections and MSAA
    // (BENCHMARKS "LIBERO: env steps/s"); the observation test keeps the default render.
    cfg.fast_render = true;
    cfg.step_limit = StepLimit::Custom(40);
    let mut env = LiberoEnv::new(cfg).unwrap();
    let obs = env.reset(0, 0).unwrap();
    assert_eq!(obs.prompt, "pick up the alphabet soup and place it in the basket");
    let goal = env.goal_state(0).unwrap();
    assert_eq!(goal, vec![vec!["in".to_string(), "alphabet_soup_1".into(), "basket_1_contain_region".into()]]);
    let noop = vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
    for _ in 0..3 {
        let (_, out) = env.step(&[0], std::slice::from_ref(&noop)).unwrap().pop().unwrap();
        assert!(!out.success && out.reward == 0.0);
    }
    env.place_object(0, "alphabet_soup_1", "basket_1", 0.06).unwrap();
    let mut steps = 3;
    let out = loop {
        let (_, out) = env.step(&[0], std::slice::from_ref(&noop)).unwrap().pop().unwrap();
        steps += 1;
        if out.done() || steps >= 30 {
            break out;
        }
        assert_eq!(out.reward, 0.0);
    };
    assert!(out.success && out.terminated && !out.truncated && !out.infra_failure, "the soup in the basket is a success: {out:?}");
    assert_eq!(out.reward, 1.0, "+1 at the first success");
    let eps = env.take_episodes();
    assert_eq!(eps.len(), 1);
    let e = &eps[0];
    assert!(e.record.success && !e.record.infra_failure);
    assert_eq!((e.task, e.init_state, e.record.length), (0, 0, steps));
    assert_eq!(e.frames.len(), steps + 1, "the first observation and one frame per step");

    // A time limit without success is a truncation, not a termination.
    env.reset(0, 1).unwrap();
    let mut last = None;
    for _ in 0..40 {
        let (_, out) = env.step(&[0], std::slice::from_ref(&noop)).unwrap().pop().unwrap();
        last = Some(out);
        if out.done() {
            break;
        }
    }
    let last = last.unwrap();
    assert!(last.truncated && !last.terminated && !last.success, "{last:?}");
    assert_eq!(env.take_episodes()[0].record.length, 40);
}

#[test]
fn a_killed_or_hung_worker_is_restarted_and_the_batch_completes() {
    let mut cfg = config(Suite::Spatial, 2, 2);
    cfg.fast_render = true;
    let mut env = LiberoEnv::new(cfg).unwrap();
    env.reset_batch(&[(0, 0), (1, 51)]).unwrap();
    assert_eq!((env.episode_task(51)), (1, 1));
    let a = vec![vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]; 2];
    let out = env.step(&[0, 1], &a).unwrap();
    assert!(out.iter().all(|(_, o)| !o.done()));

    // SIGKILL: the reply channel closes at once.
    let pids = env.worker_pids();
    assert_eq!(pids.len(), 2);
    unsafe { libc::kill(pids[1] as i32, libc::SIGKILL) };
    let out = env.step(&[0, 1], &a).unwrap();
    assert!(!out[0].1.done(), "env 0's worker is untouched");
    assert!(out[1].1.infra_failure && !out[1].1.success, "env 1's episode is an infrastructure failure: {:?}", out[1].1);
    assert_eq!(env.restarts(), 1);
    assert_ne!(env.worker_pids()[1], pids[1], "a new worker took its place");
    let eps = env.take_episodes();
    assert_eq!(eps.len(), 1);
    assert!(eps[0].record.infra_failure && eps[0].record.episode == 51);

    // The batch goes on: env 1 resets on the fresh worker, env 0 continues its episode.
    let o1 = env.reset_batch(&[(1, 52)]).unwrap();
    assert_eq!(o1[0].images.len(), 3);
    let out = env.step(&[0, 1], &a).unwrap();
    assert!(out.iter().all(|(_, o)| !o.done()));

    // SIGSTOP: a hung worker is found by the timeout, killed and replaced.
    env.set_step_timeout(Duration::from_secs(5));
    let pid0 = env.worker_pids()[0];
    unsafe { libc::kill(pid0 as i32, libc::SIGSTOP) };
    let out = env.step(&[0, 1], &a).unwrap();
    assert!(out[0].1.infra_failure && !out[1].1.done(), "{:?}", out.iter().map(|o| o.1).collect::<Vec<_>>());
    assert_eq!(env.restarts(), 2);
    env.reset_batch(&[(0, 2)]).unwrap();
    let out = env.step(&[0, 1], &a).unwrap();
    assert!(out.iter().all(|(_, o)| !o.done()));
}

#[test]
fn tiny_pi0_drives_real_libero_through_the_rollout() {
    use candle_core::Device;
    use rand::SeedableRng;
    use robofft_model::{Pi0, Pi0Config};
    use robofft_policy::loaded_policy::LoadedPolicy;
    use robofft_rl::rollout::success_rate;

    let mcfg = Pi0Config::tiny();
    let dev = Device::Cpu;
    let LoadedPolicy { params, io, .. } = LoadedPolicy::random(mcfg.clone(), 0, None, &dev).unwrap();
    let model = Pi0::new(&mcfg, &params, &dev).unwrap();
    // 3 envs in 2 workers: worker 0 holds envs 0 and 2.
    let mut cfg = config(Suite::Spatial, 3, 2);
    cfg.fast_render = true;
    cfg.step_limit = StepLimit::Custom(10);
    let mut env = LiberoEnv::new(cfg).unwrap();
    assert_eq!((env.worker_of(0), env.worker_of(1), env.worker_of(2)), (0, 1, 0));
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    // Episodes 0, 50, 100: tasks 0, 1, 2 from init state 0; 10 steps = two chunks of 5 (the tiny horizon).
    let mut actor = robofft_rl::eval_actor::trainer_actor(&model, &io, 3, 5);
    let recs = robofft_env::evaluation::run_episodes(&mut actor, &mut env, &[0, 50, 100], &mut rng, &mut |_| {}).unwrap();
    assert_eq!(recs.len(), 3);
    for r in &recs {
        assert_eq!(r.length, 10, "{r:?}");
        assert!(!r.infra_failure);
    }
    assert_eq!(success_rate(&recs), 0.0, "a random policy does not solve LIBERO in 10 steps");
    let eps = env.take_episodes();
    let mut tasks: Vec<usize> = eps.iter().map(|e| e.task).collect();
    tasks.sort();
    assert_eq!(tasks, vec![0, 1, 2]);

    // The same episodes through openpi's protocol on the same workers: the typed report holds, per task,
    // the records the loop gave (same seed, same draws, same steps).
    let protocol = robofft_env::evaluation::EvalProtocol {
        tasks: vec![0, 1, 2],
        episodes: 1,
        denoise_steps: 3,
        replan_steps: 5,
        seed: 0,
        max_steps: Some(10),
        videos_per_task: 0,
    };
    let mut actor = robofft_policy::actor::OdeActor::new(&model, &io, 3, 5);
    let report = robofft_libero_bridge::evaluate_libero(&mut env, &mut actor, &protocol, &mut |_| {}).unwrap();
    assert_eq!(report.tasks.iter().map(|t| t.task_id).collect::<Vec<_>>(), vec![0, 1, 2]);
    for (t, r) in report.tasks.iter().zip(&recs) {
        assert_eq!(t.episodes.len(), 1);
        let e = &t.episodes[0];
        assert_eq!((e.init_state, e.record.episode, e.record.length, e.record.success, e.record.infra_failure), (0, r.episode, r.length, r.success, false));
        assert_eq!((t.n_episodes(), t.pc_success(), t.language.as_str()), (1, 0.0, env.tasks[t.task_id].language.as_str()));
    }
    assert_eq!((report.n_episodes(), report.infra_failures(), report.success(), report.episode_len_mean()), (3, 0, 0.0, 10.0));
    let p = report.protocol.as_ref().unwrap();
    assert_eq!((p.group.as_str(), p.trials_per_task, p.max_steps, p.num_steps_wait), ("libero_spatial", 1, 10, 10));
    assert_eq!(env.max_steps(), 10, "the training settings come back after the evaluation");
}

#[test]
fn missing_venv_and_oversized_pools_are_refused_with_a_fix() {
    let mut cfg = config(Suite::Spatial, 1, 1);
    cfg.venv = Some("/nonexistent/venv".into());
    let e = format!("{:#}", LiberoEnv::new(cfg).err().expect("no venv"));
    assert!(e.contains("/nonexistent/venv") && e.contains("setup_libero.sh"), "{e}");

    let cfg = config(Suite::Spatial, 4000, 2);
    let e = format!("{:#}", LiberoEnv::new(cfg).err().expect("too many envs"));
    assert!(e.contains("GiB") && e.contains("at most"), "{e}");

    let cfg = config(Suite::Spatial, 2, 3);
    assert!(LiberoEnv::new(cfg).is_err(), "more workers than envs");
    assert!(Suite::parse("libero_11").unwrap_err().to_string().contains("libero_spatial"));
}

fn robofft(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_robofft")).args(args).output().expect("robofft runs")
}

fn ok(out: &std::process::Output) -> String {
    assert!(out.status.success(), "robofft failed:\n{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The arguments of the LIBERO evaluation that two tests read (tiny π0, libero_object tasks 2 and 5, 2 trials each
/// on 2 workers, 5 steps, one video per task), without the checkpoint and output paths.
const EVAL_ARGS: &str = "--suite libero_object --tasks 2,5 --trials 2 --workers 2 --max-steps 5 --video 1 --denoise-steps 2 --fast-render";

/// That evaluation on the local worker pool, run once for the two tests that read it (the protocol test's checks,
/// the Ray test's reference results; the other waits): its checkpoint, output directory and stdout, under cargo's
/// temp dir for integration tests, remade by each process of this binary.
fn local_eval() -> (&'static std::path::Path, &'static std::path::Path, &'static str) {
    static RUN: std::sync::OnceLock<(std::path::PathBuf, std::path::PathBuf, String)> = std::sync::OnceLock::new();
    let (ck, out, stdout) = RUN.get_or_init(|| {
        let root = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("libero_eval_local");
        // This test's own directory from an earlier process.
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let (ck, out) = (root.join("tiny"), root.join("eval"));
        ok(&robofft(&["init", "--out", ck.to_str().unwrap()]));
        let stdout = ok(&robofft(&eval_args(&ck, &out)));
        (ck, out, stdout)
    });
    (ck.as_path(), out.as_path(), stdout.as_str())
}

fn eval_args<'a>(ck: &'a std::path::Path, out: &'a std::path::Path) -> Vec<&'a str> {
    let mut args = vec!["eval", "--checkpoint", ck.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend(EVAL_ARGS.split(' '));
    args
}

#[test]
fn robofft_eval_writes_the_openpi_protocol_results() {
    let (ck, out, stdout) = local_eval();
    assert!(stdout.contains("| all |"), "{stdout}");
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("eval_info.json")).unwrap()).unwrap();
    let p = &info["protocol"];
    assert_eq!(
        (p["suite"].as_str(), p["trials_per_task"].as_u64(), p["num_steps_wait"].as_u64(), p["replan_steps"].as_u64(), p["max_steps"].as_u64()),
        (Some("libero_object"), Some(2), Some(10), Some(5), Some(5))
    );
    let tasks = info["per_task"].as_array().unwrap();
    assert_eq!(tasks.iter().map(|t| t["task_id"].as_u64().unwrap()).collect::<Vec<_>>(), vec![2, 5]);
    for t in tasks {
        assert!(t["language"].as_str().unwrap().starts_with("pick up the"), "{t}");
        let m = &t["metrics"];
        assert_eq!(m["init_states"], serde_json::json!([0, 1]), "trial i runs init state i");
        assert_eq!(m["episode_lengths"], serde_json::json!([5, 5]));
        assert_eq!(m["successes"], serde_json::json!([false, false]));
        assert_eq!((t["n_episodes"].as_u64(), t["pc_success"].as_f64()), (Some(2), Some(0.0)));
        let videos = m["video_paths"].as_array().unwrap();
        assert_eq!(videos.len(), 1, "one video per task");
        let v = std::path::Path::new(videos[0].as_str().unwrap());
        assert!(v.exists() && v.to_str().unwrap().contains("eval_episode_0_failure.mp4"), "{v:?}");
        // FFmpeg's decoder (PyAV in the reference venv) reads it: H.264, one frame per observation the policy
        // saw (the first after the settle steps, then one per executed step: 1 + 5), square agentview frames.
        let probe = "import av,json,sys\nwith av.open(sys.argv[1]) as c:\n s=c.streams.video[0]\n n=sum(1 for _ in c.decode(s))\n print(json.dumps([s.codec_context.name,s.codec_context.width,s.codec_context.height,n]))";
        let py = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv-ref/bin/python");
        let o = std::process::Command::new(&py).args(["-c", probe, v.to_str().unwrap()]).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let (codec, w, h, n): (String, u64, u64, u64) = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!((codec.as_str(), w == h && w > 0, n), ("h264", true, 6), "{w}x{h}");
    }
    let o = &info["overall"];
    assert_eq!((o["n_episodes"].as_u64(), o["infra_failures"].as_u64(), o["pc_success"].as_f64()), (Some(4), Some(0), Some(0.0)));
    assert!(info["per_group"]["libero_object"]["n_episodes"].as_u64() == Some(4));

    // Bad input: an unknown suite and an out-of-range task are refused with the fix named.
    let e = robofft(&["eval", "--checkpoint", ck.to_str().unwrap(), "--suite", "libero_100"]);
    assert!(String::from_utf8_lossy(&e.stderr).contains("libero_spatial"));
    let e = robofft(&["eval", "--checkpoint", ck.to_str().unwrap(), "--suite", "libero_goal", "--tasks", "10", "--fast-render"]);
    assert!(!e.status.success() && String::from_utf8_lossy(&e.stderr).contains("not 10"), "{}", String::from_utf8_lossy(&e.stderr));
    // A refused or failed evaluation leaves no output directory behind (the default is under ./runs).
    let runs = std::path::Path::new("runs");
    let left: Vec<_> = std::fs::read_dir(runs)
        .map(|d| d.filter_map(|e| e.ok()).map(|e| e.file_name()).filter(|n| n.to_string_lossy().starts_with("eval-libero_goal")).collect())
        .unwrap_or_default();
    assert!(left.is_empty(), "a failed eval left {left:?} under {}", runs.display());
}

#[test]
fn libero_smoke_config_runs_finetuning_end_to_end() {
    let (run, out) = local_smoke_run();
    assert!(out.contains("[it    2/2]"), "{out}");
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.iter().map(|l| l["iteration"].as_u64().unwrap()).collect::<Vec<_>>(), vec![0, 1, 2]);
    assert_eq!(lines[1]["env/episodes"].as_f64(), Some(2.0));
    assert_eq!(lines[1]["env/episode_len"].as_f64(), Some(10.0));
    assert_eq!(lines[2]["env_steps"].as_u64(), Some(40));
    assert!(lines[2].get("eval/success").is_some() && lines[1].get("train/actor/ratio").is_some());
    assert!(run.join("plots/success.png").exists());
    // The two-task evaluations (iterations 0 and 2): one success per task beside the mean, in metrics.jsonl
    // and — read by TensorBoard's own reader (the reference venv) — as scalars at step = iteration.
    let keys = ["eval/success/libero_spatial_0", "eval/success/libero_spatial_1"];
    let mut want: std::collections::BTreeMap<String, Vec<(i64, f64)>> = Default::default();
    for it in [0, 2] {
        let per_task: Vec<f64> = keys.iter().map(|k| lines[it][*k].as_f64().unwrap_or_else(|| panic!("{k} missing from {}", lines[it]))).collect();
        assert_eq!(lines[it]["eval/success"].as_f64().unwrap(), per_task.iter().sum::<f64>() / 2.0, "one episode per task");
        for (k, v) in keys.iter().zip(per_task) {
            want.entry(k.to_string()).or_default().push((it as i64, v));
        }
    }
    assert!(keys.iter().all(|k| lines[1].get(*k).is_none()), "no evaluation at iteration 1");
    let reader = "import json,sys\nfrom tensorboard.backend.event_processing.event_accumulator import EventAccumulator as E\na=E(sys.argv[1]);a.Reload()\nprint(json.dumps({t:[[e.step,e.value] for e in a.Scalars(t)] for t in a.Tags()['scalars'] if t.startswith('eval/success/')}))";
    let py = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv-ref/bin/python");
    let o = std::process::Command::new(&py).args(["-c", reader, run.join("tensorboard").to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let board: std::collections::BTreeMap<String, Vec<(i64, f64)>> = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(board, want, "TensorBoard's per-task curves");
    for task in ["libero_spatial_0", "libero_spatial_1"] {
        let videos: Vec<_> = std::fs::read_dir(run.join("videos/iteration_000002").join(task)).unwrap().collect();
        assert_eq!(videos.len(), 1, "{task}");
    }
    assert!(run.join("eval/iteration_000002/eval_info.json").exists());
    assert!(run.join("checkpoints/000002/pretrained_model/trained.safetensors").exists());
}

/// `configs/libero_smoke.toml` finetuned once on the local worker pool, for the two tests that read it (this
/// binary's first to ask runs it, the other waits): the smoke test's checks and the Ray test's reference metrics.
/// Its run directory and stdout; the directory is under cargo's temp dir for integration tests, remade by each
/// process of this binary (cargo runs one at a time).
fn local_smoke_run() -> (&'static std::path::Path, &'static str) {
    static RUN: std::sync::OnceLock<(std::path::PathBuf, String)> = std::sync::OnceLock::new();
    let (run, out) = RUN.get_or_init(|| {
        let root = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("libero_smoke_local");
        // This test's own directory from an earlier process.
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        let run = root.join("run");
        let cfg = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/libero_smoke.toml");
        let out = ok(&robofft(&["finetune", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap()]));
        (run, out)
    });
    (run.as_path(), out.as_str())
}

/// openpi's `pi0_libero` convention (`extra_delta_transform`): the model's first 6 action dims are relative
/// to the state. A checkpoint whose norm stats are openpi's LIBERO asset (`physical-intelligence/libero`) is
/// driven with the state added back, as openpi's output chain (`Unnormalize` → `AbsoluteActions` → first 7
/// dims) does; with the convention turned off the same model output sends LIBERO other actions, which move
/// the arm elsewhere.
#[test]
fn delta_actions_follow_openpi_pi0_libero_on_real_libero() {
    use candle_core::{Device, Tensor};
    use robofft_model::norm_stats::{NormMode, NormStats, Stats};
    use robofft_policy::loaded_policy::LoadedPolicy;

    // A tiny π0 checkpoint laid out as openpi's LIBERO export: norm stats under physical-intelligence/libero.
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("ck");
    ok(&robofft(&["init", "--out", ck.to_str().unwrap(), "--layout", "openpi"]));
    std::fs::remove_file(ck.join("robofft_io.json")).unwrap();
    std::fs::remove_dir_all(ck.join("assets")).unwrap();
    let stats = NormStats {
        state: Stats { mean: vec![0.0; 8], std: vec![1.0; 8], q01: None, q99: None, min: None, max: None },
        actions: Stats { mean: vec![0.01, -0.02, 0.03, 0.0, 0.0, 0.0, 0.0, 0.0], std: vec![0.5; 8], q01: None, q99: None, min: None, max: None },
    };
    std::fs::create_dir_all(ck.join("physical-intelligence/libero")).unwrap();
    stats.to_openpi_json(&ck.join("physical-intelligence/libero/norm_stats.json")).unwrap();
    let info = ok(&robofft(&["info", ck.to_str().unwrap()]));
    assert!(info.contains("delta actions: dims 0,1,2,3,4,5 relative to the state") && info.contains("pi0_libero"), "{info}");
    let policy = LoadedPolicy::from_dir(&ck, &Device::Cpu).unwrap();
    assert_eq!(policy.io.delta_action_mask, vec![true, true, true, true, true, true, false]);

    // The state is what is checked: the fast render (as the success test).
    let mut env = LiberoEnv::new(LiberoConfig { fast_render: true, ..config(Suite::Spatial, 1, 1) }).unwrap();
    let obs = env.reset(0, 0).unwrap();
    let s = obs.state.clone();
    // What LIBERO should receive: a small move along +x, gripper open.
    let wanted = [0.5f32, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
    // The model output a pi0_libero model gives for it: DeltaActions, then Normalize (openpi's input chain).
    let mut model = vec![0f32; 5 * 8];
    for h in 0..5 {
        for d in 0..8 {
            let target = if d < 7 { wanted[d] } else { 0.0 };
            let delta = if d < 6 { target - s[d] } else { target };
            model[h * 8 + d] = (delta - stats.actions.mean[d]) / (stats.actions.std[d] + 1e-6);
        }
    }
    let chunk = Tensor::from_vec(model, (1, 5, 8), &Device::Cpu).unwrap();
    let plan = policy.io.env_actions(&chunk, &[&s], 5, 7).unwrap();
    // openpi's output chain, written out: x·(std + 1e-6) + mean, + state on the masked dims, first 7.
    for a in &plan[0] {
        for (d, (&got, &w)) in a.iter().zip(&wanted).enumerate() {
            assert!((got - w).abs() < 1e-4, "dim {d}: {got} vs {w}");
        }
    }
    let mut absolute = LoadedPolicy::from_dir(&ck, &Device::Cpu).unwrap().io;
    absolute.delta_action_mask = vec![];
    assert_eq!(absolute.norm_mode, NormMode::Zscore);
    let wrong = absolute.env_actions(&chunk, &[&s], 5, 7).unwrap();
    assert!(wrong[0][0].iter().zip(&wanted).any(|(g, w)| (g - w).abs() > 0.05), "without the convention the env gets other actions: {:?}", wrong[0][0]);

    // On LIBERO: the right convention moves the end effector along +x; the wrong one does not.
    let x0 = obs.state[0];
    let step_all = |env: &mut LiberoEnv, actions: &[Vec<f32>]| {
        let mut last = None;
        for a in actions {
            last = Some(env.step(&[0], std::slice::from_ref(a)).unwrap().remove(0).0);
        }
        last.unwrap()
    };
    let moved = step_all(&mut env, &plan[0]).state[0] - x0;
    env.reset(0, 0).unwrap();
    let moved_wrong = step_all(&mut env, &wrong[0]).state[0] - x0;
    assert!(moved > 0.005, "the EEF moves along +x with openpi's convention: {moved}");
    assert!((moved - moved_wrong).abs() > 0.003, "the wrong convention moves it elsewhere: {moved} vs {moved_wrong}");
}

/// The fake simulator (`libero_bridge/python/fake_sim.py`) as a worker's module, its source sent in the handshake:
/// no LIBERO import, so the framing and restart checks cost no simulator.
fn fake_sim_spec() -> robofft_libero_bridge::pool::SimSpec {
    robofft_libero_bridge::pool::SimSpec {
        name: "fake".into(),
        exe: env!("CARGO_BIN_EXE_robofft").into(),
        module: "fake_sim".into(),
        source: Some(include_str!("../../libero_bridge/python/fake_sim.py").into()),
        sys_path: vec![],
        site_packages: None,
        python: None,
        env: vec![],
        verbose: false,
        setup_hint: "(a test simulator)".into(),
        requires: "json".into(),
    }
}

/// The generic Python-simulator worker with a second client described in a few lines: a pure-Python fake
/// simulator (`libero_bridge/python/fake_sim.py`) imported by name. Framing both ways (floats exactly, byte
/// arrays as the blob), Python errors that leave the worker alive, and the restart of a crashed or hung worker.
/// The frame contract every worker honours, in-process (`worker.rs`) or as a Ray actor (`sim_server.py`):
/// JSON values both ways, floats exactly, byte arrays as the blob, Python errors failing only the request.
fn frames_cross_exactly(pool: &mut robofft_libero_bridge::pool::Pool, t: Duration) {
    use robofft_libero_bridge::pool::WorkerFailure;
    use robofft_libero_bridge::protocol::Request;
    use serde_json::json;
    // Slots 0 and 2 live in worker 0, slot 1 in worker 1; each worker answers its requests in order.
    let resets: Vec<(usize, Request)> = [(0, 10), (1, 11), (2, 12)].iter().map(|&(s, seed)| (s, Request::call("reset", vec![json!(s), json!(seed)]))).collect();
    let (replies, restarted) = pool.batch(&resets, t).unwrap();
    assert!(restarted.is_empty());
    for (k, r) in replies.into_iter().enumerate() {
        let (reply, blob) = r.unwrap();
        let v = reply.value.unwrap();
        assert_eq!((v["x"].as_u64(), v["slot"].as_u64(), &v["flags"]), (Some(10 + k as u64), Some(k as u64), &json!([true, null, "s"])));
        assert!(v.get("_blob").is_none(), "the blob is not repeated in the value");
        assert_eq!(reply.arrays, vec![vec![6], vec![2]]);
        assert_eq!(blob, [vec![k as u8; 6], vec![(10 + k) as u8, 7]].concat());
    }
    // Floats cross exactly: Python's 11 + (0.1 + 0.2) is Rust's.
    let (reply, _) = pool.call(1, &Request::call("step", vec![json!(1), json!([0.1, 0.2])]), t).unwrap();
    assert_eq!(reply.value.unwrap()["x"].as_f64().unwrap().to_bits(), (11.0 + (0.1f64 + 0.2)).to_bits());

    // A Python error fails the request, not the worker.
    let pid0 = pool.pids()[0];
    match pool.call(0, &Request::call("fail", vec![json!("no such object")]), t) {
        Err(WorkerFailure::Python(m)) => assert!(m.contains("ValueError") && m.contains("no such object"), "{m}"),
        other => panic!("expected a Python error, got {other:?}"),
    }
    match pool.call(0, &Request::call("opaque", vec![]), t) {
        Err(WorkerFailure::Python(m)) => assert!(m.contains("cannot cross the protocol"), "{m}"),
        other => panic!("expected a Python error, got {other:?}"),
    }
    assert_eq!(pool.call(0, &Request::call("pid", vec![]), t).unwrap().0.value.unwrap().as_u64(), Some(pid0 as u64));
}

#[test]
fn the_generic_worker_serves_a_second_simulator_and_restarts_crashed_or_hung_workers() {
    use robofft_libero_bridge::pool::{Pool, SimSpec, WorkerFailure};
    use robofft_libero_bridge::protocol::Request;
    use serde_json::json;

    let python_dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../libero_bridge/python");
    // Imported by name from the directory on sys.path, not sent in the handshake.
    let spec = SimSpec { source: None, sys_path: vec![python_dir.clone()], ..fake_sim_spec() };
    let t = Duration::from_secs(60);
    let mut pool = Pool::start(spec.clone(), 2, t).unwrap();
    assert_eq!(pool.versions()["fake_sim"], json!("1"));
    assert!(pool.versions()["python"].as_str().unwrap().starts_with("3."));

    frames_cross_exactly(&mut pool, t);

    // A crash (EOF) fails that worker's requests of the batch at once; the other worker's complete.
    let pids = pool.pids();
    let (replies, restarted) = pool.batch(&[(1, Request::call("crash", vec![])), (0, Request::call("pid", vec![]))], t).unwrap();
    assert!(matches!(&replies[0], Err(WorkerFailure::Dead(m)) if m.contains("closed its output")), "{:?}", replies[0]);
    assert_eq!(replies[1].as_ref().unwrap().0.value.as_ref().unwrap().as_u64(), Some(pids[0] as u64));
    assert_eq!((restarted, pool.restarts), (vec![1], 1));
    assert_ne!(pool.pids()[1], pids[1], "a fresh worker took its place");
    let (reply, _) = pool.call(1, &Request::call("reset", vec![json!(1), json!(5)]), t).unwrap();
    assert_eq!(reply.value.unwrap()["x"], json!(5));

    // A hang is found by the timeout.
    let (replies, restarted) = pool.batch(&[(0, Request::call("hang", vec![json!(60)]))], Duration::from_secs(2)).unwrap();
    assert!(matches!(&replies[0], Err(WorkerFailure::Dead(m)) if m.contains("no reply within")), "{:?}", replies[0]);
    assert_eq!((restarted, pool.restarts), (vec![0], 2));
    assert!(pool.call(0, &Request::call("pid", vec![]), t).is_ok());

    // A module that does not import is refused at start-up, naming it.
    let e = Pool::start(SimSpec { module: "no_such_sim".into(), ..spec }, 1, t).err().expect("no such module").to_string();
    assert!(e.contains("no_such_sim") && e.contains("(a test simulator)"), "{e}");
}

// ---- Ray: simulator workers as Ray actors on a local two-node cluster (loopback only) --------------------

/// A file of /proc (the kernel's, never a FIFO planted by anyone), or "" when it is gone.
fn proc_text(path: &str) -> String {
    #[allow(clippy::disallowed_methods)]
    std::fs::read_to_string(path).unwrap_or_default()
}

/// Listening TCP sockets of a /proc/…/net/tcp or tcp6 table, as (socket inode, address).
fn listeners_in(table: &str) -> Vec<(String, std::net::SocketAddr)> {
    let mut out = Vec::new();
    for line in proc_text(table).lines().skip(1) {
        let cols: Vec<&str> = line.split_whitespace().collect();
        // State 0A is LISTEN; the address is hex, each 32-bit word in host (little-endian) order.
        if cols.len() < 10 || cols[3] != "0A" {
            continue;
        }
        let Some((ip, port)) = cols[1].split_once(':') else { continue };
        let Ok(port) = u16::from_str_radix(port, 16) else { continue };
        let words: Vec<u32> = (0..ip.len() / 8).filter_map(|i| u32::from_str_radix(&ip[i * 8..i * 8 + 8], 16).ok()).collect();
        let bytes: Vec<u8> = words.iter().flat_map(|w| w.to_le_bytes()).collect();
        let ip: std::net::IpAddr = match bytes.len() {
            4 => std::net::Ipv4Addr::new(bytes[0], bytes[1], bytes[2], bytes[3]).into(),
            16 => std::net::Ipv6Addr::from(<[u8; 16]>::try_from(bytes.as_slice()).unwrap()).into(),
            _ => continue,
        };
        out.push((cols[9].to_string(), std::net::SocketAddr::new(ip, port)));
    }
    out
}

/// The TCP ports listening in the calling thread's network namespace (IPv4 and IPv6).
fn listening_ports() -> std::collections::HashSet<u16> {
    ["/proc/thread-self/net/tcp", "/proc/thread-self/net/tcp6"].iter().flat_map(|t| listeners_in(t)).map(|(_, a)| a.port()).collect()
}

/// Every live process below `root` (Ray's workers call setsid: a process group would miss them).
fn descendants(root: u32) -> Vec<u32> {
    let mut children: std::collections::HashMap<u32, Vec<u32>> = std::collections::HashMap::new();
    for e in std::fs::read_dir("/proc").unwrap().filter_map(|e| e.ok()) {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        let stat = proc_text(&format!("/proc/{pid}/stat"));
        if let Some(ppid) = stat.rsplit(')').next().and_then(|r| r.split_whitespace().nth(1)).and_then(|p| p.parse().ok()) {
            children.entry(ppid).or_default().push(pid);
        }
    }
    let (mut out, mut todo) = (Vec::new(), vec![root]);
    while let Some(p) = todo.pop() {
        for &c in children.get(&p).map(|v| v.as_slice()).unwrap_or(&[]) {
            out.push(c);
            todo.push(c);
        }
    }
    out
}

/// #32.6: no listening socket of the cluster's processes can be reached from off this machine's loopback.
/// A listener is unreachable when it is on a loopback address, or when its network namespace is not this
/// machine's and holds no interface but `lo` (then even a wildcard listener answers loopback only). Also tried
/// from the outside: the GCS port at this machine's outward address refuses.
fn assert_cluster_unreachable_from_outside(cluster: &LocalRay) {
    let host_ns = std::fs::read_link("/proc/self/ns/net").unwrap();
    let mut seen = Vec::new();
    for pid in descendants(cluster.pid).into_iter().chain([cluster.pid]) {
        let inodes: std::collections::HashSet<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
            .into_iter()
            .flatten()
            .filter_map(|e| std::fs::read_link(e.ok()?.path()).ok())
            .filter_map(|t| t.to_str()?.strip_prefix("socket:[")?.strip_suffix(']').map(str::to_string))
            .collect();
        let Ok(ns) = std::fs::read_link(format!("/proc/{pid}/ns/net")) else { continue };
        let interfaces: Vec<String> =
            proc_text(&format!("/proc/{pid}/net/dev")).lines().skip(2).filter_map(|l| l.split(':').next()).map(|i| i.trim().to_string()).collect();
        let private = ns != host_ns && interfaces == ["lo"];
        let cmd = proc_text(&format!("/proc/{pid}/comm")).trim().to_string();
        for (inode, addr) in ["tcp", "tcp6"].iter().flat_map(|t| listeners_in(&format!("/proc/{pid}/net/{t}"))) {
            if inodes.contains(&inode) {
                assert!(
                    addr.ip().is_loopback() || private,
                    "{cmd} (pid {pid}) of the cluster listens on {addr} in a network with interfaces {interfaces:?}: reachable from outside"
                );
                seen.push(addr.port());
            }
        }
    }
    let gcs_port: u16 = cluster.address.rsplit(':').next().unwrap().parse().unwrap();
    assert!(seen.contains(&gcs_port), "the GCS's listener was found among the cluster's sockets ({seen:?})");
    // From this machine's own network: a thread that joins it first (this one may be in the cluster's namespace,
    // which a new thread would inherit); /proc/self is the main thread's, which never leaves it.
    let answered = std::thread::spawn(move || {
        use std::os::fd::AsRawFd;
        #[allow(clippy::disallowed_methods)]
        let host = std::fs::File::open("/proc/self/ns/net").expect("this machine's network namespace");
        assert_eq!(unsafe { libc::setns(host.as_raw_fd(), libc::CLONE_NEWNET) }, 0, "setns: {}", std::io::Error::last_os_error());
        let s = std::net::UdpSocket::bind("0.0.0.0:0").ok()?;
        s.connect("8.8.8.8:53").ok()?; // no packet is sent: this only picks the route's source address, as Ray does
        let ip = s.local_addr().ok().map(|a| a.ip()).filter(|ip| !ip.is_loopback())?;
        Some((ip, std::net::TcpStream::connect_timeout(&(ip, gcs_port).into(), Duration::from_secs(3)).is_ok()))
    })
    .join()
    .unwrap();
    if let Some((ip, true)) = answered {
        panic!("the GCS port {gcs_port} answers at this machine's address {ip}");
    }
}

fn process_alive(pid: u32) -> bool {
    // A zombie counts as gone: its listener and memory are released.
    let stat = proc_text(&format!("/proc/{pid}/stat"));
    stat.rsplit(')').next().is_some_and(|r| !r.trim().is_empty() && !r.trim_start().starts_with('Z'))
}

/// Metrics of a run with the timings left out (they differ between any two runs).
fn metrics_without_timings(run: &std::path::Path) -> Vec<serde_json::Value> {
    // A file the test's own run just wrote in the test's temp directory.
    #[allow(clippy::disallowed_methods)]
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().retain(|k, _| !(k.starts_with("time/") || k.ends_with("_s") || k.contains("seconds") || k == "wall_time"));
            v
        })
        .collect()
}

/// The five checks of #26 on one cluster (start-up is most of their cost): an evaluation and the
/// `libero_smoke` finetune over 2 actors on 2 nodes equal the local pool's; an actor killed mid-episode is
/// restarted by Ray and its episode counted as an infrastructure failure; an unauthenticated connection and a
/// corrupt frame are refused without harm; nothing of the run is left afterwards.
#[test]
fn ray_actors_on_two_nodes_match_the_local_pool_survive_faults_and_leave_nothing() {
    let cluster = LocalRay::start_in(&robofft_libero_bridge::libero_venv(None).expect("the LIBERO venv (scripts/setup_libero.sh)"), 1);
    assert_cluster_unreachable_from_outside(&cluster);
    cluster.in_net(|| ray_actors_on_two_nodes(&cluster));
}

fn ray_actors_on_two_nodes(cluster: &LocalRay) {
    let dir = tempfile::tempdir().unwrap();

    // 1. An evaluation: the same per-task results as the local pool (the protocol test's run), same seeds.
    let per_task_of = |out: &std::path::Path, stderr: String| {
        // A file a command of this test binary wrote in its temp directory.
        #[allow(clippy::disallowed_methods)]
        let info: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("eval_info.json")).unwrap()).unwrap();
        let per_task: Vec<serde_json::Value> = info["per_task"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| {
                let m = &t["metrics"];
                serde_json::json!([t["task_id"], m["init_states"], m["episode_lengths"], m["successes"], m["sum_rewards"], t["pc_success"]])
            })
            .collect();
        (per_task, stderr)
    };
    let eval = |out: &std::path::Path| {
        let mut args = eval_args(local_eval().0, out);
        args.extend(["--ray-address", &cluster.address, "--ray-host", "loopback", "--ray-resources", r#"{"sim": 1}"#]);
        let o = robofft(&args);
        ok(&o);
        per_task_of(out, String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let (local, _) = per_task_of(local_eval().1, String::new());
    let (remote, stderr) = eval(&dir.path().join("eval-ray"));
    assert_eq!(local, remote, "Ray actors give the local pool's per-task results");
    let places: Vec<&str> = stderr.lines().filter(|l| l.starts_with("[env] ray: Ray actor ")).collect();
    let joined = format!("[env] ray: joined the Ray cluster at {} (2 nodes alive)", cluster.address);
    assert!(stderr.lines().any(|l| l == joined), "the run names the cluster it joined: {stderr}");
    assert_eq!(places.len(), 2, "{stderr}");
    let node = |l: &str| l.split(" node ").nth(1).map(|s| s.trim_end_matches(')').to_string());
    assert_ne!(node(places[0]), node(places[1]), "one actor per node ({{\"sim\": 1}} each): {places:?}");

    // 2. The libero_smoke finetune: the same metrics over Ray as over the local pool.
    let smoke = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/libero_smoke.toml");
    let finetune = |run: &std::path::Path, extra: &[String]| {
        let mut args: Vec<String> =
            vec!["finetune".into(), "--config".into(), smoke.to_str().unwrap().into(), "--run-dir".into(), run.to_str().unwrap().into()];
        for s in extra {
            args.extend(["--set".into(), s.clone()]);
        }
        let args: Vec<&str> = args.iter().map(|s| s.as_str()).collect();
        robofft(&args)
    };
    let ray_sets = vec![
        "env.backend=\"ray\"".to_string(),
        format!("env.ray.address=\"{}\"", cluster.address),
        "env.ray.host=\"loopback\"".to_string(),
        "env.ray.resources={ sim = 1 }".to_string(),
    ];
    let out = finetune(&dir.path().join("ft-ray"), &ray_sets);
    ok(&out);
    assert_eq!(metrics_without_timings(local_smoke_run().0), metrics_without_timings(&dir.path().join("ft-ray")));
    let ray_lines: Vec<String> =
        String::from_utf8_lossy(&out.stderr).lines().filter(|l| l.starts_with("[env] ray: Ray actor ")).map(|l| l.to_string()).collect();
    assert_eq!(ray_lines.len(), 2);

    // 3, as a run: an actor killed by SIGKILL in the second iteration's rollout. The run completes (exit 0, every
    // iteration in its metrics), the actor was restarted, and nothing hangs (a run left hanging fails here).
    let faulted = dir.path().join("ft-ray-kill");
    let mut sets = ray_sets.clone();
    sets.extend(["rl.iterations=3".to_string(), "env.step_limit=40".to_string(), "eval.every=0".to_string()]);
    let mut args: Vec<String> =
        vec!["finetune".into(), "--config".into(), smoke.to_str().unwrap().into(), "--run-dir".into(), faulted.to_str().unwrap().into()];
    for s in &sets {
        args.extend(["--set".into(), s.clone()]);
    }
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_robofft"))
        .args(&args)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let stderr = child.stderr.take().unwrap();
    let err_text = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
    let sink = err_text.clone();
    let err_thread = std::thread::spawn(move || {
        use std::io::BufRead;
        for line in std::io::BufReader::new(stderr).lines().map_while(|l| l.ok()) {
            let mut t = sink.lock().unwrap();
            t.push_str(&line);
            t.push('\n');
        }
    });
    {
        use std::io::BufRead;
        let stdout = std::io::BufReader::new(child.stdout.take().unwrap());
        let mut lines = stdout.lines().map_while(|l| l.ok());
        assert!(lines.any(|l| l.starts_with("[it    1/3]")), "the run reached its first iteration: {}", err_text.lock().unwrap());
        std::thread::sleep(Duration::from_millis(2500));
        let text = err_text.lock().unwrap().clone();
        let line = text.lines().rfind(|l| l.starts_with("[env] ray: Ray actor 1 ")).expect("actor 1's line").to_string();
        let pid: i32 = line.split("(pid ").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap();
        unsafe { libc::kill(pid, libc::SIGKILL) };
        lines.for_each(drop);
    }
    let deadline = std::time::Instant::now() + Duration::from_secs(300);
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break st;
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("the run hung after its actor was killed");
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    err_thread.join().unwrap();
    let text = err_text.lock().unwrap().clone();
    assert!(status.success(), "the run completes after losing an actor: {text}");
    assert!(text.contains("failed, restarting it"), "the actor was restarted: {text}");
    let iterations: Vec<u64> = metrics_without_timings(&faulted).iter().map(|m| m["iteration"].as_u64().unwrap()).collect();
    assert!(iterations.ends_with(&[1, 2, 3]), "every iteration in the metrics: {iterations:?}");

    // 5 (for the runs above). Nothing of a finished run remains: its actor processes and their listeners.
    let finished: Vec<(u32, u16)> = places
        .iter()
        .chain(ray_lines.iter().map(|s| s.as_str()).collect::<Vec<_>>().iter())
        .map(|l| {
            let port = l.split(" at ").nth(1).unwrap().split(' ').next().unwrap().rsplit(':').next().unwrap().parse().unwrap();
            let pid = l.split("(pid ").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap();
            (pid, port)
        })
        .collect();
    std::thread::sleep(Duration::from_secs(3));
    let listening = listening_ports();
    for (pid, port) in &finished {
        assert!(!process_alive(*pid), "actor pid {pid} outlived its run");
        assert!(!listening.contains(port), "port {port} still listens after its run");
    }

    // The frame contract, now served by sim_server.py on the actors (the fake simulator's source travels in the
    // handshake), and Ray's two ways back: a crashed actor restarted by Ray, a hung one killed, then restarted.
    {
        use robofft_libero_bridge::pool::{Pool, WorkerFailure};
        use robofft_libero_bridge::protocol::Request;
        use serde_json::json;
        let spec = fake_sim_spec();
        let venv = robofft_libero_bridge::libero_venv(None).unwrap();
        let t = Duration::from_secs(60);
        let mut pool = Pool::start_ray(spec, &cluster.ray(2), &venv.root, t).unwrap();
        assert_eq!(pool.versions()["fake_sim"], json!("1"));
        frames_cross_exactly(&mut pool, t);
        let pids = pool.pids();
        let (replies, restarted) = pool.batch(&[(1, Request::call("crash", vec![])), (0, Request::call("pid", vec![]))], t).unwrap();
        assert!(matches!(&replies[0], Err(WorkerFailure::Dead(_))), "{:?}", replies[0]);
        assert_eq!(replies[1].as_ref().unwrap().0.value.as_ref().unwrap().as_u64(), Some(pids[0] as u64));
        assert_eq!((restarted, pool.restarts), (vec![1], 1));
        assert_ne!(pool.pids()[1], pids[1], "Ray restarted the crashed actor");
        let (replies, restarted) = pool.batch(&[(0, Request::call("hang", vec![json!(60)]))], Duration::from_secs(2)).unwrap();
        assert!(matches!(&replies[0], Err(WorkerFailure::Dead(m)) if m.contains("no reply within")), "{:?}", replies[0]);
        assert_eq!((restarted, pool.restarts), (vec![0], 2));
        assert_ne!(pool.pids()[0], pids[0], "the hung actor was killed and Ray restarted it");
        assert!(pool.call(0, &Request::call("pid", vec![]), t).is_ok());
    }

    // 3 and 4, in-process: real episodes on two actors.
    let mut cfg = config(Suite::Spatial, 2, 2);
    cfg.fast_render = true;
    cfg.ray = Some(cluster.ray(2));
    let mut env = LiberoEnv::new(cfg).unwrap();
    // With actors listening too, nothing of the cluster is reachable from outside.
    assert_cluster_unreachable_from_outside(cluster);
    env.reset_batch(&[(0, 0), (1, 51)]).unwrap();
    let a = vec![vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]; 2];
    assert!(env.step(&[0, 1], &a).unwrap().iter().all(|(_, o)| !o.done()));

    // 4. A connection without the secret, and an authenticated one sending a corrupt frame: both closed by the
    // actor, and the run's own connection goes on.
    use std::io::{Read, Write};
    let eps = env.ray_endpoints().unwrap();
    let mut stranger = std::net::TcpStream::connect((eps[0].host.as_str(), eps[0].port)).unwrap();
    stranger.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    let mut challenge = [0u8; 13 + 32];
    stranger.read_exact(&mut challenge).unwrap();
    stranger.write_all(&[0u8; 32]).unwrap();
    let mut rest = Vec::new();
    assert!(matches!(stranger.read_to_end(&mut rest), Ok(0) | Err(_)) && rest.is_empty(), "a wrong MAC gets no OK: {rest:?}");
    let secret = env.ray_secret().unwrap().to_vec();
    let mut corrupt = robofft_libero_bridge::ray::connect_authenticated(&eps[0], &secret, Duration::from_secs(20)).unwrap();
    corrupt.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    corrupt.write_all(&u32::MAX.to_le_bytes()).unwrap();
    let mut rest = Vec::new();
    assert!(matches!(corrupt.read_to_end(&mut rest), Ok(0) | Err(_)) && rest.is_empty(), "a corrupt frame closes its connection: {rest:?}");
    let out = env.step(&[0, 1], &a).unwrap();
    assert!(out.iter().all(|(_, o)| !o.done() && !o.infra_failure), "the run is unaffected: {:?}", out.iter().map(|o| o.1).collect::<Vec<_>>());
    assert_eq!(env.restarts(), 0);

    // 3. An actor process killed mid-episode: Ray restarts it, robofft reconnects, the episode it held is an
    // infrastructure failure, and the batch goes on.
    let pids = env.worker_pids();
    unsafe { libc::kill(pids[1] as i32, libc::SIGKILL) };
    let out = env.step(&[0, 1], &a).unwrap();
    assert!(!out[0].1.done(), "env 0's actor is untouched");
    assert!(out[1].1.infra_failure && !out[1].1.success, "{:?}", out[1].1);
    assert_eq!(env.restarts(), 1);
    assert_ne!(env.worker_pids()[1], pids[1], "Ray restarted the actor: a new process");
    let eps_now = env.ray_endpoints().unwrap();
    assert!(env.take_episodes().iter().any(|e| e.record.infra_failure && e.record.episode == 51));
    env.reset_batch(&[(1, 52)]).unwrap();
    assert!(env.step(&[0, 1], &a).unwrap().iter().all(|(_, o)| !o.done()));

    // 5. Dropping the env stops its actors: no process, no listener.
    drop(env);
    std::thread::sleep(Duration::from_secs(3));
    let listening = listening_ports();
    for ep in eps.iter().chain(&eps_now) {
        assert!(!process_alive(ep.pid), "actor pid {} outlived its env", ep.pid);
        assert!(!listening.contains(&ep.port), "port {} still listens", ep.port);
    }
}

/// A robofft command running in the background, its stdout and stderr collected as they come.
struct Running {
    child: std::process::Child,
    out: std::sync::Arc<std::sync::Mutex<String>>,
    err: std::sync::Arc<std::sync::Mutex<String>>,
}

impl Running {
    /// `own_group`: the command leads a process group of its own, as a shell's foreground job does (so a
    /// signal to that group is a terminal's Ctrl-C, and the test harness is not in it).
    fn spawn(args: &[String], env: &[(&str, &str)], own_group: bool) -> Self {
        use std::os::unix::process::CommandExt;
        let mut cmd = std::process::Command::new(env!("CARGO_BIN_EXE_robofft"));
        cmd.args(args).envs(env.iter().copied()).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::piped());
        if own_group {
            cmd.process_group(0);
        }
        let mut child = cmd.spawn().expect("robofft starts");
        let collect = |stream: Box<dyn std::io::Read + Send>| {
            let text = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
            let sink = text.clone();
            std::thread::spawn(move || {
                use std::io::BufRead;
                for line in std::io::BufReader::new(stream).lines().map_while(|l| l.ok()) {
                    let mut t = sink.lock().unwrap();
                    t.push_str(&line);
                    t.push('\n');
                }
            });
            text
        };
        let out = collect(Box::new(child.stdout.take().unwrap()));
        let err = collect(Box::new(child.stderr.take().unwrap()));
        Running { child, out, err }
    }

    fn texts(&self) -> (String, String) {
        (self.out.lock().unwrap().clone(), self.err.lock().unwrap().clone())
    }

    /// Waits until `seen(stdout, stderr)` holds; false after `timeout` or once the command has ended without it.
    fn wait_for(&mut self, timeout: Duration, seen: impl Fn(&str, &str) -> bool) -> bool {
        let t0 = std::time::Instant::now();
        loop {
            let (out, err) = self.texts();
            if seen(&out, &err) {
                return true;
            }
            if t0.elapsed() > timeout || self.child.try_wait().unwrap().is_some() {
                std::thread::sleep(Duration::from_millis(300)); // the last lines of an ended command
                let (out, err) = self.texts();
                return seen(&out, &err);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// The exit status within `timeout`, or None (the command is then killed).
    fn wait_exit(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let t0 = std::time::Instant::now();
        while t0.elapsed() < timeout {
            if let Some(st) = self.child.try_wait().unwrap() {
                std::thread::sleep(Duration::from_millis(300));
                return Some(st);
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
        None
    }
}

/// The pid of the one Ray driver this test process started in the cluster's network namespace.
fn our_ray_driver(cluster: &LocalRay) -> u32 {
    let ns = std::fs::read_link(format!("/proc/{}/ns/net", cluster.pid)).unwrap();
    let me = std::process::id().to_string();
    let drivers: Vec<u32> = std::fs::read_dir("/proc")
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| proc_text(&format!("/proc/{pid}/stat")).rsplit(')').next().and_then(|r| r.split_whitespace().nth(1)) == Some(me.as_str()))
        .filter(|pid| proc_text(&format!("/proc/{pid}/cmdline")).contains("robofft's Ray driver"))
        .filter(|pid| std::fs::read_link(format!("/proc/{pid}/ns/net")).is_ok_and(|n| n == ns))
        .collect();
    assert_eq!(drivers.len(), 1, "one Ray driver of this test: {drivers:?}");
    drivers[0]
}

/// #32.4 and #32.3 without a cluster: Ray settings beyond what Ray can represent or honour are refused when the
/// config is read, naming the key, the value and the valid range; an address where something other than a Ray
/// GCS listens is named within seconds, not after the start-up timeout.
#[test]
fn ray_settings_beyond_rays_limits_and_an_address_that_is_no_gcs_are_refused_at_once() {
    use robofft_libero_bridge::factory::RaySection;
    let section = |resources: &[(&str, f64)], address: &str| RaySection {
        address: address.into(),
        actors: Some(1),
        envs_per_actor: None,
        resources: resources.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
        max_restarts: 3,
        host: "node".into(),
    };
    let refused = |s: &RaySection| {
        let e = format!("{:#}", s.validate(2, 1).expect_err("refused at validation"));
        let c = format!("{:#}", s.config(2, 1, "ns".into()).expect_err("refused by config() too"));
        assert_eq!(e, c, "one message for both");
        e
    };
    let cases: [(&str, f64, &[&str]); 11] = [
        // 1e15 × 10^4 overflows Ray's int64 fixed point: the actor would be placed as if it asked for nothing.
        ("sim", 1e15, &["env.ray.resources.sim = 1000000000000000", "0.0001 to 1e14"]),
        ("sim", 2e14, &["env.ray.resources.sim = 200000000000000", "0.0001 to 1e14"]),
        ("sim", 0.00001, &["env.ray.resources.sim = 0.00001", "0.0001 to 1e14"]),
        ("sim", 0.0, &["env.ray.resources.sim = 0", "0.0001 to 1e14"]),
        ("sim", f64::INFINITY, &["env.ray.resources.sim = inf", "0.0001 to 1e14"]),
        ("sim", 0.33333, &["env.ray.resources.sim = 0.33333", "multiple of 0.0001", "0.3333"]),
        ("sïm", 1.0, &["env.ray.resources.sïm", "printable ASCII"]),
        ("CPU", 1.0, &["env.ray.resources.CPU", "one of Ray's own resources"]),
        ("memory", 1.0, &["env.ray.resources.memory", "one of Ray's own resources"]),
        ("object_store_memory", 1.0, &["env.ray.resources.object_store_memory", "one of Ray's own resources"]),
        ("node:127.0.0.2", 2.0, &["env.ray.resources.node:127.0.0.2 = 2", "at most 1"]),
    ];
    for (name, amount, words) in cases {
        let e = refused(&section(&[(name, amount)], "10.0.0.1:6379"));
        assert!(words.iter().all(|w| e.contains(w)), "{name} = {amount}: {e}");
    }
    for ok in [[("sim", 1.0)], [("sim", 0.5)], [("sim", 1e14)], [("sim", 0.0001)], [("node:127.0.0.2", 0.01)]] {
        assert!(section(&ok, "10.0.0.1:6379").validate(2, 1).is_ok(), "{ok:?} is a request Ray honours");
    }
    for bad in ["10.0.0.1", "10.0.0.1:0", "10.0.0.1:70000", ":6379"] {
        let e = refused(&section(&[], bad));
        assert!(e.contains("env.ray.address") && e.contains(bad), "{e}");
    }
    for good in ["auto", "10.0.0.1:6379", "[::1]:6379", "ray://10.0.0.1:10001"] {
        assert!(section(&[], good).validate(2, 1).is_ok(), "{good}");
    }
    // Through the CLI too: a run config is refused when it is read, before anything starts.
    let dir = tempfile::tempdir().unwrap();
    let smoke = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/libero_smoke.toml");
    let run = dir.path().join("run");
    let o = robofft(&[
        "finetune",
        "--config",
        smoke.to_str().unwrap(),
        "--run-dir",
        run.to_str().unwrap(),
        "--set",
        "env.backend=\"ray\"",
        "--set",
        "env.ray.address=\"10.0.0.1:6379\"",
        "--set",
        "env.ray.resources={ sim = 1e15 }",
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(1) && e.contains("env.ray.resources.sim = 1000000000000000") && e.contains("0.0001 to 1e14"), "{e}");
    assert!(!run.exists(), "nothing was made for a refused config");

    // Something else at the address: a service that accepts and stays silent, and a web server. 127.0.0.2, since
    // Ray replaces 127.0.0.1 by this machine's outward address.
    let silent = std::net::TcpListener::bind("127.0.0.2:0").unwrap();
    let web = std::net::TcpListener::bind("127.0.0.2:0").unwrap();
    let (silent_addr, web_addr) = (silent.local_addr().unwrap(), web.local_addr().unwrap());
    std::thread::spawn(move || {
        let kept: Vec<_> = silent.incoming().map_while(|c| c.ok()).collect();
        drop(kept);
    });
    std::thread::spawn(move || {
        use std::io::Write;
        for mut c in web.incoming().map_while(|c| c.ok()) {
            let _ = c.write_all(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n");
        }
    });
    let venv = robofft_libero_bridge::libero_venv(None).expect("the LIBERO venv (scripts/setup_libero.sh)");
    for (addr, found) in [(silent_addr, "answered nothing"), (web_addr, "HTTP/1.1 400 Bad Request")] {
        let cfg = robofft_libero_bridge::ray::RayConfig {
            address: addr.to_string(),
            actors: 1,
            resources: Default::default(),
            max_restarts: 0,
            host: "loopback".into(),
            namespace: robofft_libero_bridge::ray::run_namespace(),
        };
        let t0 = std::time::Instant::now();
        let e = robofft_libero_bridge::ray::RayCluster::start(&cfg, &venv.root, &fake_sim_spec(), Duration::from_secs(120)).err().expect("no GCS there");
        let e = format!("{e:#}");
        assert!(t0.elapsed() < Duration::from_secs(30), "named after {:?}, not after the start-up timeout: {e}", t0.elapsed());
        assert!(e.contains(&format!("{addr} (env.ray.address)")) && e.contains("not a Ray GCS") && e.contains(found), "{e}");
    }
}

/// #32.3, #32.4 and the colour codes, on a real cluster: SIGTERM while the actors start ends robofft with 143 at
/// once (and `auto` says which cluster it joined); a Ctrl-C to the run's whole process group (a terminal's) stops
/// it at its next safe point with 130 and its resume message, its actors untouched by the signal; actors on a
/// wildcard host are advertised at their node's address; the Ray driver's stderr tail in an error is plain text.
#[test]
fn ray_runs_stop_on_signals_with_their_exit_codes_and_actors_advertise_reachable_addresses() {
    let cluster = LocalRay::start_in(&robofft_libero_bridge::libero_venv(None).expect("the LIBERO venv (scripts/setup_libero.sh)"), 1);
    assert_cluster_unreachable_from_outside(&cluster);
    cluster.in_net(|| ray_signals_hosts_and_tails(&cluster));
}

fn ray_signals_hosts_and_tails(cluster: &LocalRay) {
    use robofft_libero_bridge::pool::Pool;
    use robofft_libero_bridge::protocol::Request;
    let dir = tempfile::tempdir().unwrap();
    let smoke = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/libero_smoke.toml");
    let finetune = |run: &str, sets: &[String]| {
        let mut args: Vec<String> = vec!["finetune".into(), "--config".into(), smoke.to_str().unwrap().into()];
        args.extend(["--run-dir".into(), dir.path().join(run).to_str().unwrap().into()]);
        for s in sets {
            args.extend(["--set".into(), s.clone()]);
        }
        args
    };

    // SIGTERM while the actors wait for a placement they cannot get ({ sim = 2 }, each node offers 1): robofft
    // stops within seconds, exit 143, instead of waiting out the 300 s start-up timeout. `auto` (here resolved
    // through RAY_ADDRESS) names the cluster it joined.
    let sets = ["env.backend=\"ray\"", "env.ray.address=\"auto\"", "env.ray.host=\"loopback\"", "env.ray.resources={ sim = 2 }"].map(String::from);
    let mut r = Running::spawn(&finetune("ft-term", &sets), &[("RAY_ADDRESS", &cluster.address)], false);
    let joined = format!("[env] ray: joined the Ray cluster at {} (2 nodes alive) for env.ray.address = \"auto\"", cluster.address);
    assert!(r.wait_for(Duration::from_secs(180), |_, err| err.lines().any(|l| l == joined)), "{joined:?} in: {:?}", r.texts());
    std::thread::sleep(Duration::from_secs(2));
    let t0 = std::time::Instant::now();
    unsafe { libc::kill(r.child.id() as i32, libc::SIGTERM) };
    let status = r.wait_exit(Duration::from_secs(90));
    let (_, err) = r.texts();
    assert_eq!(status.and_then(|s| s.code()), Some(143), "SIGTERM during the actors' start-up: {err}");
    assert!(t0.elapsed() < Duration::from_secs(30), "stopped after {:?}: {err}", t0.elapsed());
    assert!(err.contains("interrupted (SIGTERM)") && !err.contains("[env] ray: Ray actor"), "{err}");

    // Actors on a wildcard host listen on every interface of their node and are advertised at the node's address
    // (the fake simulator's source travels in the handshake; no LIBERO import).
    let spec = fake_sim_spec();
    let venv = robofft_libero_bridge::libero_venv(None).unwrap();
    let t = Duration::from_secs(60);
    let mut cfg = cluster.ray(2);
    cfg.host = "0.0.0.0".into();
    let mut pool = Pool::start_ray(spec, &cfg, &venv.root, t).unwrap();
    let eps = pool.endpoints().unwrap().to_vec();
    for ep in &eps {
        assert!(ep.host == ep.node_ip && ep.host.starts_with("127.0.0."), "advertised at its node's address, not the wildcard: {ep:?}");
    }
    frames_cross_exactly(&mut pool, t);
    assert_cluster_unreachable_from_outside(cluster);

    // The driver's stderr tail in an error: a refused connection that actor 0 logs (Ray forwards it to the driver,
    // colour-coded by default), then the driver killed: the failure shows that line, without escape codes.
    {
        use std::io::{Read, Write};
        let mut stranger = std::net::TcpStream::connect((eps[0].host.as_str(), eps[0].port)).unwrap();
        stranger.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
        let mut challenge = [0u8; 13 + 32];
        stranger.read_exact(&mut challenge).unwrap();
        stranger.write_all(&[0u8; 32]).unwrap();
        let _ = stranger.read_to_end(&mut Vec::new());
    }
    std::thread::sleep(Duration::from_secs(4)); // Ray's log monitor forwards within about a second
    unsafe { libc::kill(our_ray_driver(cluster) as i32, libc::SIGKILL) };
    std::thread::sleep(Duration::from_millis(500));
    let e = format!("{:#}", pool.batch(&[(0, Request::call("crash", vec![]))], t).expect_err("no driver to restore the actor"));
    assert!(e.contains("Ray driver") && e.contains("RobofftSimActor pid=") && e.contains("HMAC mismatch"), "the driver's tail: {e}");
    assert!(!e.contains('\u{1b}'), "no ANSI escape codes in the error: {e:?}");
    drop(pool);

    // Ctrl-C in a terminal: SIGINT to the run's whole process group while it waits on a step (actor 1 stopped for
    // a moment). The driver is in a group of its own, so the actors serve on; the run stops at its next safe
    // point: exit 130, iteration 1 saved, the resume command named.
    let mut sets: Vec<String> = ["env.backend=\"ray\"", "env.ray.host=\"loopback\"", "env.ray.resources={ sim = 1 }"].map(String::from).to_vec();
    sets.extend([format!("env.ray.address=\"{}\"", cluster.address), "rl.iterations=3".into(), "run.save_every=100".into(), "eval.every=0".into()]);
    let mut r = Running::spawn(&finetune("ft-int", &sets), &[], true);
    assert!(r.wait_for(Duration::from_secs(300), |out, _| out.contains("[it    1/3]")), "the run reached its first iteration: {:?}", r.texts());
    let (_, err) = r.texts();
    let line = err.lines().find(|l| l.starts_with("[env] ray: Ray actor 1 ")).expect("actor 1's line").to_string();
    let actor: i32 = line.split("(pid ").nth(1).unwrap().split(' ').next().unwrap().parse().unwrap();
    unsafe { libc::kill(actor, libc::SIGSTOP) };
    std::thread::sleep(Duration::from_secs(1));
    unsafe { libc::kill(-(r.child.id() as i32), libc::SIGINT) };
    std::thread::sleep(Duration::from_secs(2));
    unsafe { libc::kill(actor, libc::SIGCONT) };
    let status = r.wait_exit(Duration::from_secs(120));
    let (_, err) = r.texts();
    assert_eq!(status.and_then(|s| s.code()), Some(130), "Ctrl-C to the process group: {err}");
    assert!(err.contains("stop requested") && err.contains("iteration 1 is saved") && err.contains("--resume"), "{err}");
    assert!(!err.contains("could not restore") && !err.contains("failed, restarting it"), "the actors were not shut down under the run: {err}");
}
