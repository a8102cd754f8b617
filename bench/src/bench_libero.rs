//! `robofft bench libero`: env steps/s of real LIBERO for 1 and 2 worker processes (one env each), and what
//! the Rust↔Python bridge adds to a step: the parent's wall time per batched step against the time spent
//! inside robosuite's `env.step` (measured in Python). Both come from the same steps of one run. With
//! `--backend ray` each count also runs as Ray actors (TCP instead of pipes), beside the local row.

use anyhow::Result;
use rand::{Rng, SeedableRng};
use robofft_env::VecEnv;
use robofft_libero_bridge::{LiberoConfig, LiberoEnv, Suite};
use std::time::Instant;

pub struct LiberoBenchArgs {
    pub suite: String,
    pub steps: usize,
    pub workers: Vec<usize>,
    pub fast_render: bool,
    /// (address, host) of a Ray cluster: each count also as that many actors.
    pub ray: Option<(String, String)>,
}

/// One timed row: env steps/s, wall per batched step, robosuite's own step time, and the rest (ms).
struct Row {
    sps: f64,
    wall_ms: f64,
    py_ms: f64,
    bridge_ms: f64,
    share: f64,
}

fn time_steps(a: &LiberoBenchArgs, cfg: LiberoConfig) -> Result<Row> {
    let w = cfg.num_envs;
    let mut env = LiberoEnv::new(cfg)?;
    let resets: Vec<(usize, u64)> = (0..w).map(|i| (i, i as u64)).collect();
    env.reset_batch(&resets)?;
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let ids: Vec<usize> = (0..w).collect();
    let act = |rng: &mut rand::rngs::StdRng| -> Vec<Vec<f32>> {
        (0..w).map(|_| (0..7).map(|d| if d == 6 { -1.0 } else { rng.random_range(-0.3..0.3) }).collect()).collect()
    };
    for _ in 0..3 {
        env.step(&ids, &act(&mut rng))?;
    }
    env.timing = Default::default();
    let t0 = Instant::now();
    for _ in 0..a.steps {
        let out = env.step(&ids, &act(&mut rng))?;
        anyhow::ensure!(out.iter().all(|(_, o)| !o.done()), "an episode ended during the benchmark (raise the step limit)");
    }
    let wall = t0.elapsed().as_secs_f64();
    let t = env.timing;
    let wall_ms = t.wall_seconds / a.steps as f64 * 1e3;
    let py_ms = t.python_seconds / t.steps as f64 * 1e3;
    let convert = t.convert_seconds / a.steps as f64 * 1e3;
    // With one env per worker and the workers in parallel, a batch takes as long as one env's step plus
    // the bridge: the remainder after robosuite's own step time is what crossing into Python costs.
    let bridge_ms = wall_ms - py_ms + convert;
    Ok(Row { sps: t.steps as f64 / wall, wall_ms, py_ms, bridge_ms, share: 100.0 * bridge_ms / (wall_ms + convert) })
}

/// The same task stepped by a plain Python loop in the venv (`libero_bridge/python/bench_loop.py`).
fn python_loop(a: &LiberoBenchArgs, suite: Suite, processes: usize) -> Result<f64> {
    let venv = robofft_libero_bridge::libero_venv(None)?;
    let dir = robofft_policy::scratch::temp_dir("bench")?;
    robofft_model::fsio::write_new(&dir.join("libero_worker.py"), robofft_libero_bridge::libero_env::WORKER_PY.as_bytes())?;
    robofft_model::fsio::write_new(&dir.join("bench_loop.py"), include_str!("../../libero_bridge/python/bench_loop.py").as_bytes())?;
    let out = std::process::Command::new(venv.root.join("bin/python"))
        .arg(dir.join("bench_loop.py"))
        .args([suite.name(), "0", &a.steps.to_string(), if a.fast_render { "1" } else { "0" }, &processes.to_string()])
        .env("MUJOCO_GL", std::env::var("MUJOCO_GL").unwrap_or_else(|_| "egl".into()))
        .env("LP_NUM_THREADS", "1")
        .output()?;
    let _ = std::fs::remove_dir_all(&dir);
    anyhow::ensure!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr).lines().last().unwrap_or(""));
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().rev().find(|l| l.starts_with('{')).ok_or_else(|| anyhow::anyhow!("no result from bench_loop.py"))?;
    let v: serde_json::Value = serde_json::from_str(line)?;
    v["steps_per_s"].as_f64().ok_or_else(|| anyhow::anyhow!("bad result {line}"))
}

pub fn run(a: LiberoBenchArgs) -> Result<()> {
    let suite = Suite::parse(&a.suite)?;
    println!(
        "LIBERO {} task 0, agentview + wrist at 256², {} render, {} timed steps per env after 3 warm-up steps",
        suite.name(),
        if a.fast_render { "fast" } else { "default" },
        a.steps
    );
    println!("{:>8} {:>8} {:>12} {:>14} {:>16} {:>14} {:>10}", "workers", "envs", "steps/s", "wall/step ms", "env.step ms(py)", "other ms", "other %");
    let mut base = None;
    for &w in &a.workers {
        let cfg = LiberoConfig { suite, tasks: vec![0], num_envs: w, num_workers: w, fast_render: a.fast_render, ..Default::default() };
        let r = time_steps(&a, cfg.clone())?;
        println!("{w:>8} {w:>8} {:>12.2} {:>14.1} {:>16.1} {:>14.2} {:>9.1}%", r.sps, r.wall_ms, r.py_ms, r.bridge_ms, r.share);
        if let Some((address, host)) = &a.ray {
            let ray = robofft_libero_bridge::ray::RayConfig {
                address: address.clone(),
                actors: w,
                resources: Default::default(),
                max_restarts: 0,
                host: host.clone(),
                namespace: robofft_libero_bridge::ray::run_namespace(),
            };
            let q = time_steps(&a, LiberoConfig { ray: Some(ray), ..cfg })?;
            println!(
                "{:>8} {w:>8} {:>12.2} {:>14.1} {:>16.1} {:>14.2} {:>9.1}%  Ray actors: wall per step ×{:.3} of the local pipes ({:+.2} ms)",
                "ray",
                q.sps,
                q.wall_ms,
                q.py_ms,
                q.bridge_ms,
                q.share,
                q.wall_ms / r.wall_ms,
                q.wall_ms - r.wall_ms
            );
        }
        match python_loop(&a, suite, w) {
            Ok(py_sps) => println!(
                "{:>8} pure-Python loop of the same env{}: {py_sps:.2} steps/s → bridge/python = {:.2}",
                "",
                if w > 1 { "s (spawned processes)" } else { "" },
                r.sps / py_sps
            ),
            Err(e) => println!("{:>8} pure-Python loop not run: {e:#}", ""),
        }
        base.get_or_insert(r.sps);
        if let Some(b) = base {
            if w != a.workers[0] {
                println!("{:>8} throughput ×{:.2} against {} worker(s)", "", r.sps / b, a.workers[0]);
            }
        }
    }
    println!("other = wall per batched step − robosuite's env.step: with 1 worker that is the whole bridge (pipe, packing,");
    println!("JSON, images into Rust buffers, 180° rotation); with several it also holds the wait for the slowest worker.");
    Ok(())
}
