//! The LIBERO bridge against real LIBERO (robosuite 1.4 + MuJoCo, EGL on Mesa): the venv that
//! `scripts/setup_libero.sh` installs, worker processes that are this package's `robofft` binary.
//! Kept small (a few envs, tens of steps): one rendered step costs about 0.1–0.25 s on a CPU core.

use robofft_env::VecEnv;
use robofft_libero_bridge::{LiberoConfig, LiberoEnv, StepLimit, Suite};
use std::time::Duration;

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

#[test]
fn robofft_eval_writes_the_openpi_protocol_results() {
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("tiny");
    ok(&robofft(&["init", "--out", ck.to_str().unwrap()]));
    let out = dir.path().join("eval");
    let stdout = ok(&robofft(&[
        "eval",
        "--checkpoint",
        ck.to_str().unwrap(),
        "--suite",
        "libero_object",
        "--tasks",
        "2,5",
        "--trials",
        "2",
        "--workers",
        "2",
        "--max-steps",
        "5",
        "--video",
        "1",
        "--denoise-steps",
        "2",
        "--fast-render",
        "--out",
        out.to_str().unwrap(),
    ]));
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
        assert!(v.exists() && v.to_str().unwrap().contains("eval_episode_0_failure"), "{v:?}");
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
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let cfg = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/libero_smoke.toml");
    let out = ok(&robofft(&["finetune", "--config", cfg.to_str().unwrap(), "--run-dir", run.to_str().unwrap()]));
    assert!(out.contains("[it    2/2]"), "{out}");
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.iter().map(|l| l["iteration"].as_u64().unwrap()).collect::<Vec<_>>(), vec![0, 1, 2]);
    assert_eq!(lines[1]["env/episodes"].as_f64(), Some(2.0));
    assert_eq!(lines[1]["env/episode_len"].as_f64(), Some(10.0));
    assert_eq!(lines[2]["env_steps"].as_u64(), Some(40));
    assert!(lines[2].get("eval/success").is_some() && lines[1].get("train/actor/ratio").is_some());
    assert!(run.join("plots/success.png").exists());
    let videos: Vec<_> = std::fs::read_dir(run.join("videos/iteration_000002/libero_spatial_0")).unwrap().collect();
    assert_eq!(videos.len(), 1);
    assert!(run.join("eval/iteration_000002/eval_info.json").exists());
    assert!(run.join("checkpoints/000002/pretrained_model/trained.safetensors").exists());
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
        state: Stats { mean: vec![0.0; 8], std: vec![1.0; 8], q01: None, q99: None },
        actions: Stats { mean: vec![0.01, -0.02, 0.03, 0.0, 0.0, 0.0, 0.0, 0.0], std: vec![0.5; 8], q01: None, q99: None },
    };
    std::fs::create_dir_all(ck.join("physical-intelligence/libero")).unwrap();
    stats.to_openpi_json(&ck.join("physical-intelligence/libero/norm_stats.json")).unwrap();
    let info = ok(&robofft(&["info", ck.to_str().unwrap()]));
    assert!(info.contains("delta actions: dims 0,1,2,3,4,5 relative to the state") && info.contains("pi0_libero"), "{info}");
    let policy = LoadedPolicy::from_dir(&ck, &Device::Cpu).unwrap();
    assert_eq!(policy.io.delta_action_mask, vec![true, true, true, true, true, true, false]);

    let mut env = LiberoEnv::new(config(Suite::Spatial, 1, 1)).unwrap();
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
    let spec = SimSpec {
        name: "fake".into(),
        exe: env!("CARGO_BIN_EXE_robofft").into(),
        module: "fake_sim".into(),
        source: None,
        sys_path: vec![python_dir.clone()],
        site_packages: None,
        python: None,
        env: vec![],
        verbose: false,
        setup_hint: "(a test simulator)".into(),
    };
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

/// A local Ray cluster of two nodes (a head and a second raylet) on this machine, each offering `sim` units of
/// the custom resource `sim`; stopped when dropped, also when the test fails.
struct LocalRay {
    child: std::process::Child,
    address: String,
}

impl LocalRay {
    fn start(sim: usize) -> Self {
        use std::io::BufRead;
        let venv = robofft_libero_bridge::libero_venv(None).expect("the LIBERO venv (scripts/setup_libero.sh)");
        let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../libero_bridge/python/ray_local_cluster.py");
        let mut child = std::process::Command::new(venv.root.join("bin/python"))
            .arg(&script)
            .arg(sim.to_string())
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .spawn()
            .expect("starting the local Ray cluster");
        let mut line = String::new();
        std::io::BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
        let v: serde_json::Value = serde_json::from_str(&line).unwrap_or_else(|e| panic!("the cluster script said {line:?}: {e}"));
        LocalRay { child, address: v["address"].as_str().expect("an address").to_string() }
    }

    fn ray(&self, actors: usize) -> robofft_libero_bridge::ray::RayConfig {
        robofft_libero_bridge::ray::RayConfig {
            address: self.address.clone(),
            actors,
            resources: [("sim".to_string(), 1.0)].into(),
            max_restarts: 3,
            host: "loopback".into(),
            namespace: robofft_libero_bridge::ray::run_namespace(),
        }
    }
}

impl Drop for LocalRay {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        for _ in 0..600 {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(100));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The TCP ports listening on this machine (IPv4 and IPv6), from /proc/net.
fn listening_ports() -> std::collections::HashSet<u16> {
    let mut ports = std::collections::HashSet::new();
    for f in ["/proc/net/tcp", "/proc/net/tcp6"] {
        for line in std::fs::read_to_string(f).unwrap_or_default().lines().skip(1) {
            let cols: Vec<&str> = line.split_whitespace().collect();
            // State 0A is LISTEN.
            if cols.len() > 3 && cols[3] == "0A" {
                if let Some(port) = cols[1].rsplit(':').next().and_then(|p| u16::from_str_radix(p, 16).ok()) {
                    ports.insert(port);
                }
            }
        }
    }
    ports
}

fn process_alive(pid: u32) -> bool {
    // A zombie counts as gone: its listener and memory are released.
    std::fs::read_to_string(format!("/proc/{pid}/stat")).is_ok_and(|s| s.rsplit(')').next().is_some_and(|r| !r.trim_start().starts_with('Z')))
}

/// Metrics of a run with the timings left out (they differ between any two runs).
fn metrics_without_timings(run: &std::path::Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            v.as_object_mut().unwrap().retain(|k, _| !(k.starts_with("time/") || k.ends_with("_s") || k.contains("seconds")));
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
    let cluster = LocalRay::start(1);
    let dir = tempfile::tempdir().unwrap();
    let ck = dir.path().join("tiny");
    ok(&robofft(&["init", "--out", ck.to_str().unwrap()]));

    // 1. An evaluation: the same per-task results as the local pool, same seeds.
    let eval = |out: &std::path::Path, ray: bool| {
        let mut args = vec!["eval", "--checkpoint", ck.to_str().unwrap(), "--suite", "libero_object", "--tasks", "2,5", "--trials", "2", "--workers", "2"];
        args.extend(["--max-steps", "6", "--denoise-steps", "2", "--fast-render", "--out", out.to_str().unwrap()]);
        if ray {
            args.extend(["--ray-address", &cluster.address, "--ray-host", "loopback", "--ray-resources", r#"{"sim": 1}"#]);
        }
        let o = robofft(&args);
        ok(&o);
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
        (per_task, String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let (local, _) = eval(&dir.path().join("eval-local"), false);
    let (remote, stderr) = eval(&dir.path().join("eval-ray"), true);
    assert_eq!(local, remote, "Ray actors give the local pool's per-task results");
    let places: Vec<&str> = stderr.lines().filter(|l| l.starts_with("[env] ray: ")).collect();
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
    ok(&finetune(&dir.path().join("ft-local"), &[]));
    let out = finetune(&dir.path().join("ft-ray"), &ray_sets);
    ok(&out);
    assert_eq!(metrics_without_timings(&dir.path().join("ft-local")), metrics_without_timings(&dir.path().join("ft-ray")));
    let ray_lines: Vec<String> = String::from_utf8_lossy(&out.stderr).lines().filter(|l| l.starts_with("[env] ray: ")).map(|l| l.to_string()).collect();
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
        use robofft_libero_bridge::pool::{Pool, SimSpec, WorkerFailure};
        use robofft_libero_bridge::protocol::Request;
        use serde_json::json;
        let spec = SimSpec {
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
        };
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
