//! Robomimic on real robosuite 1.5 (the venv `scripts/setup_robomimic.sh` installs), driven by the generic
//! simulator worker: the `robofft` binary's worker processes, locally and as Ray actors. A low-level step costs
//! ~10–25 ms, so each test runs a few hundred steps at most.
// Tests plant and read files freely: the std calls robofft itself avoids.
#![allow(clippy::disallowed_methods)]

use robofft_env::{StepOutcome, VecEnv};
use robofft_libero_bridge::robomimic_env::{robomimic_venv, RobomimicConfig, RobomimicEnv, Task};
use std::time::Duration;

#[path = "shared/local_ray.rs"]
mod local_ray;

fn config(task: Task, envs: usize, workers: usize) -> RobomimicConfig {
    RobomimicConfig { task, num_envs: envs, num_workers: workers, worker_exe: Some(env!("CARGO_BIN_EXE_robofft").into()), ..Default::default() }
}

/// A scripted demonstration of `task` recorded by `robomimic_demos.py` in the venv on episode `episode` of
/// robosuite seed base 0 (the env's own base, so the Rust env replays the very episode): its actions and
/// whether the demonstrator's own record says it succeeded (DPPO's criterion).
fn scripted(task: Task, episode: u64, p_bad: f64) -> (Vec<Vec<f32>>, bool) {
    let venv = robomimic_venv(None).expect("the Robomimic venv (scripts/setup_robomimic.sh)");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../libero_bridge/python");
    let code = format!(
        "import json, sys; sys.path.insert(0, {dir:?}); import robomimic_demos as d\n\
         r = d.record_demo({task:?}, 0, {episode}, p_bad={p_bad})\n\
         print(json.dumps({{'actions': r['actions'].tolist(), 'success': bool(r['success'])}}))",
        dir = dir.display().to_string(),
        task = task.name()
    );
    let out = std::process::Command::new(venv.root.join("bin/python")).arg("-c").arg(code).output().expect("the venv's python");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(out.stdout.split(|&b| b == b'\n').rfind(|l| !l.is_empty()).unwrap()).unwrap();
    let actions = v["actions"].as_array().unwrap().iter().map(|a| a.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()).collect();
    (actions, v["success"].as_bool().unwrap())
}

/// Replays `actions` in env 0 from episode `episode` (then holds the last action) until the episode ends;
/// returns every step's outcome.
fn replay(env: &mut RobomimicEnv, episode: u64, actions: &[Vec<f32>]) -> Vec<StepOutcome> {
    env.reset(0, episode).unwrap();
    let mut outs = vec![];
    for k in 0.. {
        let a = actions[k.min(actions.len() - 1)].clone();
        let (_, out) = env.step(&[0], &[a]).unwrap().pop().unwrap();
        outs.push(out);
        if out.done() {
            break;
        }
    }
    outs
}

#[test]
fn each_task_has_the_papers_widths_and_caps() {
    for task in Task::ALL {
        let mut env = RobomimicEnv::new(config(task, 1, 1)).unwrap_or_else(|e| panic!("{}: {e:#}", task.name()));
        let obs = env.reset(0, 0).unwrap();
        let want = match task {
            Task::Lift => (19, 7, 300),
            Task::Can => (23, 7, 300),
            Task::Square => (23, 7, 400),
            Task::Transport => (59, 14, 800),
        };
        assert_eq!((obs.state.len(), env.action_dim(), env.max_steps()), want, "{}: the paper's table and DPPO's caps", task.name());
        assert!(obs.images.is_empty() && obs.state.iter().all(|x| x.is_finite()), "state-only, finite");
        let (o, out) = env.step(&[0], &[vec![0.0; env.action_dim()]]).unwrap().pop().unwrap();
        assert_eq!(o.state.len(), want.0);
        assert!(!out.done() && out.reward == 0.0, "{}: a no-op step from the start neither ends nor succeeds", task.name());
    }
    // Transport's actions are both arms': a 7-D action is refused, naming the width.
    let mut env = RobomimicEnv::new(config(Task::Transport, 1, 1)).unwrap();
    env.reset(0, 0).unwrap();
    let e = env.step(&[0], &[vec![0.0; 7]]).expect_err("a 7-D action for Transport").to_string();
    assert!(e.contains("14-D") && e.contains("got 7"), "{e}");
}

#[test]
fn dppos_chunk_success_on_a_scripted_success_and_failure_and_the_cap() {
    let mut env = RobomimicEnv::new(config(Task::Lift, 1, 1)).unwrap();
    // The demonstrator's own episode, replayed through the worker: success exactly where DPPO's criterion says.
    let (good, good_ok) = scripted(Task::Lift, 0, 0.0);
    assert!(good_ok, "the clean demonstrator lifts the cube");
    let outs = replay(&mut env, 0, &good);
    let first = outs.iter().position(|o| o.success).expect("the replayed demonstration succeeds");
    assert_eq!((first + 1) % 4, 0, "success is reported at the end of a whole chunk of 4 (step {})", first + 1);
    assert!(outs[first + 1 - 4..=first].iter().all(|o| o.reward == 1.0), "every step of the successful chunk was rewarded");
    let before: Vec<usize> = (0..first + 1 - 4).filter(|&k| outs[k].reward == 1.0).collect();
    assert!(before.len() < 4, "no earlier whole chunk was rewarded: {before:?}");
    // Training episodes run to the cap (DPPO: success does not end them) and keep being rewarded.
    assert_eq!(outs.len(), 300, "a training episode runs to the cap of 300 low-level steps");
    assert!(outs.last().unwrap().truncated && !outs.iter().any(|o| o.terminated));
    let ret: f32 = outs.iter().map(|o| o.reward).sum();
    assert!(ret > 100.0, "the held cube is rewarded at every step: return {ret}");
    assert!(env.take_episodes().pop().unwrap().success);

    // A deliberately bad demonstration (grasp offset or drop) never completes a rewarded chunk.
    let (bad, bad_ok) = scripted(Task::Lift, 1, 1.0);
    assert!(!bad_ok, "the bad demonstrator fails");
    let outs = replay(&mut env, 1, &bad);
    assert!(!outs.iter().any(|o| o.success), "no chunk of the failed episode counts as a success");
    assert!(!env.take_episodes().pop().unwrap().success);

    // An evaluation ends the episode at the first successful chunk.
    env.set_end_on_success(true);
    let outs = replay(&mut env, 0, &good);
    assert_eq!(outs.len(), first + 1, "ended at its first successful chunk");
    assert!(outs.last().unwrap().terminated && outs.last().unwrap().success);
}

/// The two-arm demonstrator (lid, trash, hammer handed over in the air) replayed through the worker: Transport's
/// success is robosuite's (hammer in the target bin and trash in the trash bin at once) counted in DPPO's chunks
/// of 8. Replayed as an evaluation (ends at the first successful chunk: ~450 of the 800 steps) to keep CI short.
#[test]
fn the_transport_handover_demonstration_succeeds_by_dppos_chunks_of_8() {
    let (demo, ok) = scripted(Task::Transport, 0, 0.0);
    assert!(ok, "the clean two-arm demonstrator transports the hammer");
    assert!(demo.iter().all(|a| a.len() == 14), "both arms' 7 numbers");
    let mut env = RobomimicEnv::new(config(Task::Transport, 1, 1)).unwrap();
    env.set_end_on_success(true);
    let outs = replay(&mut env, 0, &demo);
    let last = outs.last().unwrap();
    assert!(last.success && last.terminated, "the replayed handover succeeds before the cap ({} steps)", outs.len());
    assert_eq!(outs.len() % 8, 0, "success is reported at the end of a whole chunk of 8 (step {})", outs.len());
    assert!(outs[outs.len() - 8..].iter().all(|o| o.reward == 1.0), "every step of the successful chunk was rewarded");
    assert!(outs.len() < 800 && env.take_episodes().pop().unwrap().success);
}

#[test]
fn the_same_episode_id_is_the_same_episode_on_any_worker_and_a_killed_worker_is_restarted() {
    // Two workers, one env each: episode 5 in both, then episode 6 in one.
    let mut env = RobomimicEnv::new(config(Task::Can, 2, 2)).unwrap();
    assert_ne!(env.worker_of(0), env.worker_of(1));
    let obs = env.reset_batch(&[(0, 5), (1, 5)]).unwrap();
    assert_eq!(obs[0].state, obs[1].state, "episode 5 starts the same in both workers");
    let a = vec![0.3, -0.2, 0.1, 0.0, 0.0, 0.0, -1.0];
    for _ in 0..8 {
        let out = env.step(&[0, 1], &[a.clone(), a.clone()]).unwrap();
        assert_eq!(out[0].0.state, out[1].0.state, "and stays the same under the same actions");
    }
    let other = env.reset(1, 6).unwrap();
    assert_ne!(other.state, obs[0].state, "episode 6 places the can elsewhere");
    let again = env.reset(0, 5).unwrap();
    assert_eq!(again.state, obs[0].state, "episode 5 again, after other episodes ran in that env");

    // Killed mid-episode: the env's episode ends as an infrastructure failure, the worker is restarted, and the
    // next reset runs the same episode as before.
    env.step(&[0], std::slice::from_ref(&a)).unwrap();
    let pid = env.worker_pids()[env.worker_of(0)];
    unsafe { libc::kill(pid as i32, libc::SIGKILL) };
    std::thread::sleep(Duration::from_millis(200));
    let (_, out) = env.step(&[0], std::slice::from_ref(&a)).unwrap().pop().unwrap();
    assert!(out.infra_failure && out.done(), "{out:?}");
    assert_eq!(env.restarts(), 1);
    assert_ne!(env.worker_pids()[env.worker_of(0)], pid, "a new worker process");
    assert_eq!(env.reset(0, 5).unwrap().state, obs[0].state, "the restarted worker replays episode 5 exactly");
    assert!(env.take_episodes().iter().any(|r| r.infra_failure));
}

#[test]
fn a_venv_without_robosuite_is_refused_with_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    let venv = dir.path().join("venv");
    std::fs::create_dir_all(venv.join("lib/python3.11/site-packages")).unwrap();
    std::fs::write(venv.join("pyvenv.cfg"), "home = /usr/bin\nversion = 3.11.7\n").unwrap();
    let e = match RobomimicEnv::new(RobomimicConfig { venv: Some(venv.clone()), ..config(Task::Lift, 1, 1) }) {
        Ok(_) => panic!("a venv without robosuite was taken"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("robosuite") && e.contains(&venv.display().to_string()) && e.contains("setup_robomimic.sh"), "{e}");
}

#[test]
fn ray_actors_on_two_nodes_run_the_same_episodes_as_local_workers() {
    let venv = robomimic_venv(None).expect("the Robomimic venv (scripts/setup_robomimic.sh)");
    let cluster = local_ray::LocalRay::start_in(&venv, 1);
    cluster.in_net(|| {
        let run = |ray: Option<robofft_libero_bridge::ray::RayConfig>| {
            let mut env = RobomimicEnv::new(RobomimicConfig { ray, ..config(Task::Lift, 2, 2) }).unwrap();
            let places = env.worker_places();
            let mut states = vec![env.reset_batch(&[(0, 11), (1, 12)]).unwrap().into_iter().map(|o| o.state).collect::<Vec<_>>()];
            for k in 0..6 {
                let a = vec![0.1 * k as f32, 0.2, -0.3, 0.0, 0.0, 0.0, 1.0];
                states.push(env.step(&[0, 1], &[a.clone(), a]).unwrap().into_iter().map(|(o, _)| o.state).collect());
            }
            (states, places)
        };
        let (local, _) = run(None);
        let (remote, places) = run(Some(cluster.ray(2)));
        assert_eq!(local, remote, "Ray actors step the same episodes as local workers, to the bit");
        assert_eq!(places.len(), 2);
        let node = |l: &str| l.split(" node ").nth(1).map(|s| s.trim_end_matches(')').to_string());
        assert_ne!(node(&places[0]), node(&places[1]), "one actor per node ({{\"sim\": 1}} each): {places:?}");
    });
}

// ---- datasets, the flow MLP bundle, bad input ---------------------------------------------------------------

fn exe() -> &'static std::path::Path {
    std::path::Path::new(env!("CARGO_BIN_EXE_robofft"))
}

fn robofft(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_robofft")).args(args).output().expect("running robofft")
}

fn ok(out: &std::process::Output) -> String {
    assert!(out.status.success(), "robofft failed: {}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn failed(out: &std::process::Output) -> String {
    assert!(!out.status.success(), "expected a failure: {}", String::from_utf8_lossy(&out.stdout));
    assert_ne!(out.status.code(), Some(101), "a panic is no error message: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Runs `code` in the Robomimic venv's python (numpy, h5py); panics with its stderr on failure.
fn venv_python(code: &str) {
    let venv = robomimic_venv(None).expect("the Robomimic venv (scripts/setup_robomimic.sh)");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../libero_bridge/python");
    let code = format!("import sys; sys.path.insert(0, {:?})\n{code}", dir.display().to_string());
    let out = std::process::Command::new(venv.root.join("bin/python")).arg("-c").arg(code).output().expect("the venv's python");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

/// Both layouts, built by hand here with numpy and h5py in exactly the sources' layouts (DPPO's
/// process_robomimic_dataset.py: train.npz + normalization.npz, states scaled by 2(x − min)/(max − min + 1e-6) − 1
/// with zero-started ranges; robomimic: data/demo_N/{obs/<key>, actions}, num_samples, env_args), read back raw
/// (tolerance 1e-6: the f32 the policy reads), and the project's own writer's two files read equal. A dataset
/// of the wrong width, of another env, or missing is refused naming the file and the value.
#[test]
fn both_dataset_layouts_load_raw_and_bad_ones_are_named() {
    use robofft_libero_bridge::robomimic_env::read_dataset;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path().display().to_string();
    venv_python(&format!(
        r#"
import json, os, numpy as np, h5py
rng = np.random.default_rng(0)
S = rng.normal(size=(10, 19)); A = rng.uniform(-1, 1, size=(10, 7))
lo, hi = np.minimum(0, S.min(0)), np.maximum(0, S.max(0)); alo, ahi = np.minimum(0, A.min(0)), np.maximum(0, A.max(0))
os.makedirs("{d}/dppo")
np.savez("{d}/dppo/train.npz", states=2 * (S - lo) / (hi - lo + 1e-6) - 1, actions=2 * (A - alo) / (ahi - alo + 1e-6) - 1,
         rewards=np.zeros(10), terminals=np.zeros(10, dtype=bool), traj_lengths=np.array([4, 6]))
np.savez("{d}/dppo/normalization.npz", obs_min=lo, obs_max=hi, action_min=alo, action_max=ahi)
np.save("{d}/raw_states.npy", S); np.save("{d}/raw_actions.npy", A)
with h5py.File("{d}/low_dim.hdf5", "w") as f:
    g = f.create_group("data"); g.attrs["total"] = 10
    g.attrs["env_args"] = json.dumps({{"env_name": "Lift", "type": 1, "env_kwargs": {{}}}})
    for i, (a, b) in enumerate([(0, 4), (4, 10)]):
        e = g.create_group(f"demo_{{i}}"); e.attrs["num_samples"] = b - a
        e.create_dataset("actions", data=A[a:b]); e.create_dataset("rewards", data=np.zeros(b - a))
        for k, (s0, s1) in {{"robot0_eef_pos": (0, 3), "robot0_eef_quat": (3, 7), "robot0_gripper_qpos": (7, 9), "object": (9, 19)}}.items():
            e.create_dataset(f"obs/{{k}}", data=S[a:b, s0:s1])
        e.create_dataset("obs/robot0_joint_pos", data=np.zeros((b - a, 7)))
os.makedirs("{d}/wide")
np.savez("{d}/wide/train.npz", states=np.zeros((3, 23)), actions=np.zeros((3, 7)), rewards=np.zeros(3), terminals=np.zeros(3, dtype=bool), traj_lengths=np.array([3]))
"#
    ));
    let raw = |name: &str, w: usize| -> Vec<Vec<f32>> {
        let mut v = vec![];
        venv_python(&format!(
            "import numpy as np; a = np.load('{d}/{name}.npy'); open('{d}/{name}.txt', 'w').write(' '.join(repr(float(x)) for x in a.ravel()))"
        ));
        let text = std::fs::read_to_string(format!("{d}/{name}.txt")).unwrap();
        let flat: Vec<f32> = text.split(' ').map(|x| x.parse::<f64>().unwrap() as f32).collect();
        for r in flat.chunks(w) {
            v.push(r.to_vec());
        }
        v
    };
    let (s, a) = (raw("raw_states", 19), raw("raw_actions", 7));
    let close = |x: &[Vec<f32>], y: &[Vec<f32>]| x.iter().flatten().zip(y.iter().flatten()).all(|(p, q)| (p - q).abs() <= 1e-6 * q.abs().max(1.0));
    let dppo = read_dataset(&dir.path().join("dppo"), Task::Lift, None, Some(exe())).unwrap();
    assert_eq!((dppo.layout.as_str(), dppo.traj_lengths.clone(), dppo.states.len()), ("dppo", vec![4, 6], 10));
    assert!(close(&dppo.states, &s) && close(&dppo.actions, &a), "DPPO's scaled states come back raw");
    let [omin, ..] = dppo.normalization.clone().expect("normalization.npz is read");
    assert!(omin.iter().all(|&x| x <= 0.0), "DPPO's zero-started minima");
    let h5 = read_dataset(&dir.path().join("low_dim.hdf5"), Task::Lift, None, Some(exe())).unwrap();
    assert_eq!((h5.layout.as_str(), h5.traj_lengths.clone()), ("robomimic", vec![4, 6]));
    assert!(close(&h5.states, &s) && close(&h5.actions, &a) && h5.normalization.is_none(), "the low-dim keys in DPPO's order");

    let e = format!("{:#}", read_dataset(&dir.path().join("wide"), Task::Lift, None, Some(exe())).unwrap_err());
    assert!(e.contains("wide/train.npz") && e.contains("[3, 23]") && e.contains("lift has 19"), "{e}");
    let e = format!("{:#}", read_dataset(&dir.path().join("low_dim.hdf5"), Task::Can, None, Some(exe())).unwrap_err());
    assert!(e.contains("low_dim.hdf5") && e.contains("Lift") && e.contains("PickPlaceCan"), "{e}");
    let e = format!("{:#}", read_dataset(&dir.path().join("none"), Task::Lift, None, Some(exe())).unwrap_err());
    assert!(e.contains("none does not exist"), "{e}");

    // The project's writer: one scripted demonstration in both layouts reads back the same.
    venv_python(&format!("import robomimic_demos as d\nds = d.record_demos('lift', 3, 2, p_bad=0.5)\nd.write_dppo('{d}/ours', d.demo_arrays('lift', ds))\nd.write_robomimic_hdf5('{d}/ours.hdf5', 'lift', ds)"));
    let (x, y) = (
        read_dataset(&dir.path().join("ours"), Task::Lift, None, Some(exe())).unwrap(),
        read_dataset(&dir.path().join("ours.hdf5"), Task::Lift, None, Some(exe())).unwrap(),
    );
    assert_eq!(x.traj_lengths, y.traj_lengths);
    assert!(close(&x.states, &y.states) && close(&x.actions, &y.actions), "the writer's two layouts hold the same demonstrations");
}

/// The demonstration recorder's command line (what `scripts/prepare_robomimic.sh` runs) writes only into a
/// directory that is robofft's: a dataset file a user put there (DPPO's train.npz, no marker beside it) is left
/// byte for byte and named in the error, a symlinked directory or file is refused, both before any simulator
/// starts; a directory it recorded into itself (its marker) is recorded into again.
#[test]
fn the_demonstration_recorder_never_replaces_a_dataset_it_did_not_record() {
    let venv = robomimic_venv(None).expect("the Robomimic venv (scripts/setup_robomimic.sh)");
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../libero_bridge/python/robomimic_demos.py");
    let record = |out: &std::path::Path| {
        std::process::Command::new(venv.root.join("bin/python")).arg(&script).args(["lift", "1"]).arg(out).args(["--seed", "3"]).output().unwrap()
    };
    let refused = |out: std::process::Output, needle: &str| {
        let e = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(out.status.code() == Some(2) && e.contains(needle), "expected a refusal naming {needle:?}: {e}");
        e
    };
    let dir = tempfile::tempdir().unwrap();
    let users = dir.path().join("users");
    std::fs::create_dir(&users).unwrap();
    std::fs::write(users.join("train.npz"), b"a user's DPPO dataset").unwrap();
    let e = refused(record(&users), "users/train.npz exists and robofft did not record it");
    assert!(e.contains("--dataset"), "the error says what to do instead: {e}");
    assert_eq!(std::fs::read(users.join("train.npz")).unwrap(), b"a user's DPPO dataset");
    assert_eq!(std::fs::read_dir(&users).unwrap().count(), 1, "nothing written beside it");

    let ours = dir.path().join("ours");
    std::os::unix::fs::symlink(&users, dir.path().join("link")).unwrap();
    refused(record(&dir.path().join("link")), "link is a symlink");

    for _ in 0..2 {
        let out = record(&ours);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let marker: serde_json::Value = serde_json::from_slice(&std::fs::read(ours.join("robofft_demos.json")).unwrap()).unwrap();
        assert_eq!((marker["task"].as_str(), marker["summary"]["n"].as_u64()), (Some("lift"), Some(1)), "{marker}");
        let names: std::collections::BTreeSet<String> = std::fs::read_dir(&ours).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
        assert_eq!(names, ["low_dim.hdf5", "normalization.npz", "robofft_demos.json", "train.npz"].map(String::from).into(), "no temporary file left");
    }
    std::fs::remove_file(ours.join("normalization.npz")).unwrap();
    std::os::unix::fs::symlink(users.join("train.npz"), ours.join("normalization.npz")).unwrap();
    refused(record(&ours), "normalization.npz is a symlink");
    assert_eq!(std::fs::read(users.join("train.npz")).unwrap(), b"a user's DPPO dataset", "nothing written through the link");
}

/// The flow MLP as a policy bundle, through the CLI a user runs: behaviour cloning writes it (min-max stats from
/// DPPO's normalization.npz carried into it), `info` describes it, a finetuning run on real robosuite trains it,
/// saves, resumes past its checkpoint and exports it (the stats carried out unchanged), and `eval` reports it on
/// held-out episodes. A policy of another task's widths, an unknown task and a dataset of the wrong width are
/// refused before any simulator starts, naming the value.
#[test]
fn a_flow_mlp_bundle_is_pretrained_described_finetuned_resumed_exported_and_evaluated() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).display().to_string();
    venv_python(&format!("import robomimic_demos as d\nds = d.record_demos('lift', 5, 3)\nd.write_dppo('{}', d.demo_arrays('lift', ds))", p("demos")));
    let bc = p("bc");
    let out = ok(&robofft(&["pretrain", "--robomimic", "lift", "--dataset", &p("demos"), "--out", &bc, "--steps", "30", "--width", "32", "--seed", "3"]));
    assert!(out.contains("3 demonstrations (dppo layout") && out.contains("wrote"), "{out}");
    let info = ok(&robofft(&["info", &bc]));
    assert!(
        info.contains("flow MLP") && info.contains("width 32") && info.contains("19 dims") && info.contains("min_max") && info.contains("\"task\":\"lift\""),
        "{info}"
    );
    // The bundle's min/max are DPPO's file's, to f32.
    let stats = |dir: &str| -> serde_json::Value {
        serde_json::from_str::<serde_json::Value>(&std::fs::read_to_string(format!("{dir}/assets/robofft/norm_stats.json")).unwrap()).unwrap()["norm_stats"]
            .clone()
    };
    venv_python(&format!(
        "import json, numpy as np; f = np.load('{}/normalization.npz'); json.dump({{k: f[k].tolist() for k in f.files}}, open('{}', 'w'))",
        p("demos"),
        p("npz.json")
    ));
    let npz: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(p("npz.json")).unwrap()).unwrap();
    let s = stats(&bc);
    for (ours, theirs) in [
        (&s["state"]["min"], &npz["obs_min"]),
        (&s["state"]["max"], &npz["obs_max"]),
        (&s["actions"]["min"], &npz["action_min"]),
        (&s["actions"]["max"], &npz["action_max"]),
    ] {
        let (a, b) = (ours.as_array().unwrap(), theirs.as_array().unwrap());
        assert_eq!(a.len(), b.len());
        assert!(
            a.iter().zip(b).all(|(x, y)| (x.as_f64().unwrap() - y.as_f64().unwrap()).abs() <= 1e-6 * y.as_f64().unwrap().abs().max(1.0)),
            "{ours} vs {theirs}"
        );
    }

    // Refused before any simulator starts.
    let t0 = std::time::Instant::now();
    let e = failed(&robofft(&["eval", "--checkpoint", &bc, "--robomimic", "can", "--episodes", "1"]));
    assert!(e.contains("19-D states") && e.contains("can has 23-D states"), "{e}");
    let e = failed(&robofft(&["pretrain", "--robomimic", "stack", "--dataset", &p("demos"), "--out", &p("x")]));
    assert!(e.contains("\"stack\"") && e.contains("\"lift\", \"can\", \"square\", \"transport\""), "{e}");
    let e = failed(&robofft(&["pretrain", "--robomimic", "can", "--dataset", &p("demos"), "--out", &p("x")]));
    assert!(e.contains("demos/train.npz") && e.contains("can has 23"), "{e}");
    let cfg = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/robomimic_lift_robofft.toml");
    let runs = p("runs");
    let set = |k: &str, v: &str| format!("{k}={v}");
    let common = [
        set("policy.checkpoint", &format!("{bc:?}")),
        set("run.out_dir", &format!("{runs:?}")),
        set("rl.rollout.num_envs", "2"),
        set("rl.rollout.denoise_steps", "2"),
        set("rl.surrogate.t_sampling.grid.steps", "2"),
        set("eval.episodes", "1"),
        set("eval.every", "0"),
        // The first iteration trains the critic alone (DPPO's warm-up; the preset's 2, shortened), the resumed
        // second the policy: the running reward scale's moments cross the resume.
        set("rl.critic.warmup_iters", "1"),
    ];
    let args = |extra: &[String]| -> Vec<String> {
        let mut a = vec!["finetune".to_string(), "--config".into(), cfg.into()];
        for s in common.iter().chain(extra) {
            a.extend(["--set".to_string(), s.clone()]);
        }
        a
    };
    let run = |a: Vec<String>| robofft(&a.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    let e = failed(&run(args(&[set("env.task", "\"can\"")])));
    assert!(e.contains("can has 23-D states"), "{e}");
    assert!(t0.elapsed() < Duration::from_secs(60), "refused at once, not after simulating: {:?}", t0.elapsed());

    // One iteration on real robosuite, resumed for a second, exported, evaluated.
    ok(&run(args(&[set("rl.iterations", "1")])));
    let run_dir = std::fs::read_dir(&runs).unwrap().map(|e| e.unwrap().path()).find(|p| p.is_dir()).unwrap().display().to_string();
    ok(&robofft(&["finetune", "--resume", &run_dir, "--set", "rl.iterations=2"]));
    let metrics = std::fs::read_to_string(format!("{run_dir}/metrics.jsonl")).unwrap();
    let rows: Vec<serde_json::Value> = metrics.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let row =
        |it: u64| rows.iter().find(|r| r["iteration"] == it && r["train/critic/warmup"].is_number()).unwrap_or_else(|| panic!("no iteration {it}: {metrics}"));
    assert!(row(1)["train/critic/warmup"] == 1.0 && row(1).get("train/actor/clip_fraction").is_none(), "{}", row(1));
    assert!(row(2)["train/critic/warmup"] == 0.0 && row(2)["train/actor/clip_fraction"].is_number(), "{}", row(2));
    assert!(row(2)["train/critic/reward_scale_std"].as_f64().is_some_and(|s| s.is_finite() && s > 0.0), "{}", row(2));
    let exported = p("exported");
    ok(&robofft(&["export", "--run", &run_dir, "--out", &exported]));
    assert_eq!(stats(&exported), stats(&bc), "the statistics travel out unchanged");
    let ev = p("eval");
    ok(&robofft(&["eval", "--checkpoint", &exported, "--robomimic", "lift", "--episodes", "2", "--workers", "1", "--out", &ev]));
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(format!("{ev}/eval_info.json")).unwrap()).unwrap();
    assert_eq!(report["overall"]["n_episodes"].as_u64(), Some(2), "{report}");
}

/// DPPO's diffusion MLP as a policy bundle, through the CLI: `pretrain --family diffusion` writes it, `info`
/// describes its DDPM, RoboFFT-D and DPPO each finetune it on real robosuite (DPPO saved, resumed past its
/// checkpoint, exported with its frozen pretrained copy, evaluated on held-out episodes). A flow checkpoint given to
/// a diffusion config, a diffusion checkpoint given to a flow config, N_mc 0 and a bundle whose K exceeds its
/// steps are refused before any simulator starts, naming the key.
#[test]
fn a_diffusion_mlp_bundle_is_pretrained_finetuned_by_robofft_d_and_dppo_resumed_exported_and_evaluated() {
    let dir = tempfile::tempdir().unwrap();
    let p = |n: &str| dir.path().join(n).display().to_string();
    venv_python(&format!("import robomimic_demos as d\nds = d.record_demos('lift', 3, 5)\nd.write_dppo('{}', d.demo_arrays('lift', ds))", p("demos")));
    let (bc, flow) = (p("bc"), p("flow"));
    let out = ok(&robofft(&[
        "pretrain",
        "--robomimic",
        "lift",
        "--family",
        "diffusion",
        "--dataset",
        &p("demos"),
        "--out",
        &bc,
        "--steps",
        "30",
        "--width",
        "32",
        "--seed",
        "3",
    ]));
    assert!(out.contains("diffusion MLP width 32") && out.contains("wrote"), "{out}");
    ok(&robofft(&["pretrain", "--robomimic", "lift", "--dataset", &p("demos"), "--out", &flow, "--steps", "5", "--width", "16"]));
    let info = ok(&robofft(&["info", &bc]));
    assert!(info.contains("diffusion MLP (DPPO's DiffusionMLP") && info.contains("cosine DDPM, 20 steps, the last 10 finetuned;"), "{info}");
    let config = std::fs::read_to_string(format!("{bc}/config.json")).unwrap();
    assert!(config.contains("\"robofft_diffusion_mlp\""), "{config}");
    assert!(info.contains("evaluation deterministic-mode DDPM"), "{info}");
    // DDIM as the evaluation option, a bundle setting: reported by `info`; out of range, refused naming the key.
    let ddim = p("bc-ddim");
    for (steps, want) in [(5, Ok("evaluation DDIM, 5 steps (η = 0)")), (0, Err("diffusion.eval_ddim_steps = 0 is out of range"))] {
        let _ = std::fs::remove_dir_all(&ddim);
        std::fs::create_dir_all(format!("{ddim}/assets/robofft")).unwrap();
        for f in ["model.safetensors", "assets/robofft/norm_stats.json"] {
            std::fs::copy(format!("{bc}/{f}"), format!("{ddim}/{f}")).unwrap();
        }
        let mut c: serde_json::Value = serde_json::from_str(&config).unwrap();
        c["diffusion"]["eval_ddim_steps"] = steps.into();
        std::fs::write(format!("{ddim}/config.json"), c.to_string()).unwrap();
        let o = robofft(&["info", &ddim]);
        match want {
            Ok(line) => assert!(ok(&o).contains(line), "{}", String::from_utf8_lossy(&o.stdout)),
            Err(msg) => assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains(msg), "{}", String::from_utf8_lossy(&o.stderr)),
        }
    }

    // Refused before any simulator starts.
    let t0 = std::time::Instant::now();
    let cfg_of = |m: &str| format!("{}/../configs/robomimic_lift_{m}.toml", env!("CARGO_MANIFEST_DIR"));
    let runs = p("runs");
    let set = |k: &str, v: &str| format!("{k}={v}");
    let args = |config: &str, ckpt: &str, extra: &[String]| -> Vec<String> {
        let mut a = vec!["finetune".to_string(), "--config".into(), config.into()];
        let common = [
            set("policy.checkpoint", &format!("{ckpt:?}")),
            set("run.out_dir", &format!("{runs:?}")),
            set("rl.rollout.num_envs", "2"),
            set("eval.episodes", "1"),
            set("eval.every", "0"),
        ];
        for s in common.iter().chain(extra) {
            a.extend(["--set".to_string(), s.clone()]);
        }
        a
    };
    let run = |a: Vec<String>| robofft(&a.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    let e = failed(&run(args(&cfg_of("dppo"), &flow, &[])));
    assert!(
        e.contains("is a flow policy") && e.contains("rl.algorithm = \"dppo\" trains a diffusion policy") && e.contains("rl.rollout.sampler = \"ddpm\""),
        "{e}"
    );
    let e = failed(&run(args(&cfg_of("robofft"), &bc, &[])));
    assert!(e.contains("is a diffusion policy") && e.contains("rl.rollout.sampler = \"sde\" samples a flow policy"), "{e}");
    let e = failed(&run(args(&cfg_of("reinflow"), &bc, &[])));
    assert!(e.contains("rl.algorithm = \"reinflow\" trains a flow policy"), "{e}");
    let e = failed(&run(args(&cfg_of("robofft_d"), &bc, &[set("rl.surrogate.n_mc", "0")])));
    assert!(e.contains("rl.surrogate.n_mc = 0"), "{e}");
    let bad = p("bad_k");
    std::fs::create_dir_all(format!("{bad}/assets/robofft")).unwrap();
    for f in ["model.safetensors", "assets/robofft/norm_stats.json"] {
        std::fs::copy(format!("{bc}/{f}"), format!("{bad}/{f}")).unwrap();
    }
    std::fs::write(format!("{bad}/config.json"), config.replace("\"ft_denoising_steps\": 10", "\"ft_denoising_steps\": 25")).unwrap();
    let e = failed(&robofft(&["info", &bad]));
    assert!(e.contains("diffusion.ft_denoising_steps = 25 is out of range (1 to diffusion.denoising_steps, 20)"), "{e}");
    assert!(t0.elapsed() < Duration::from_secs(60), "refused at once, not after simulating: {:?}", t0.elapsed());

    // RoboFFT-D for one iteration (no critic warm-up, so that its policy update runs); DPPO for one (its critic's
    // warm-up, shortened to 1), resumed for a second (the policy's first update), exported and evaluated.
    ok(&run(args(&cfg_of("robofft_d"), &bc, &[set("rl.iterations", "1"), set("rl.critic.warmup_iters", "0")])));
    ok(&run(args(&cfg_of("dppo"), &bc, &[set("rl.iterations", "1"), set("rl.critic.warmup_iters", "1")])));
    let run_dir =
        std::fs::read_dir(&runs).unwrap().map(|e| e.unwrap().path()).find(|p| p.is_dir() && p.display().to_string().contains("robomimic_lift_dppo")).unwrap();
    let run_dir = run_dir.display().to_string();
    ok(&robofft(&["finetune", "--resume", &run_dir, "--set", "rl.iterations=2"]));
    let metrics = std::fs::read_to_string(format!("{run_dir}/metrics.jsonl")).unwrap();
    let rows: Vec<serde_json::Value> = metrics.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    assert!(rows.iter().any(|r| r["iteration"] == 2 && r["train/actor/clip_fraction"].is_number()), "{metrics}");
    let exported = p("exported");
    ok(&robofft(&["export", "--run", &run_dir, "--out", &exported]));
    let info = ok(&robofft(&["info", &exported]));
    assert!(info.contains("frozen pretrained copy for the earlier steps"), "{info}");
    let ev = p("eval");
    ok(&robofft(&["eval", "--checkpoint", &exported, "--robomimic", "lift", "--episodes", "2", "--workers", "1", "--out", &ev]));
    let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(format!("{ev}/eval_info.json")).unwrap()).unwrap();
    assert_eq!(report["overall"]["n_episodes"].as_u64(), Some(2), "{report}");
}
