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
