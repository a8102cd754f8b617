//! Proof that the method learns, on the built-in arena, judged by the deterministic (ODE) policy's success on
//! held-out episodes (figures asserted, never timings; printed for the record):
//! - behaviour cloning from random weights learns, and from its 3 000-step product (`checkpoints/arena_bc_scratch`,
//!   ~30 %) RoboFFT improves;
//! - from the behaviour-cloned checkpoint `checkpoints/arena_bc` (~44 %: BC on demonstrations that dawdle in
//!   80 % of their episodes; the command is in its README), RoboFFT (seed 0; seed 1 by hand) reaches ≥ 90 % within 60
//!   iterations, and π_RL Flow-SDE improves on the same budget;
//! - from `checkpoints/arena_bc_pi05`, the tiny π0.5 behaviour-cloned the same way (~43 %), RoboFFT with the
//!   same preset and budget reaches 90 % too and lifts it as much as it lifts π0 (`PI0_LIFT`, which the π0 tests
//!   pin), within 3 points (1.7 standard errors of the difference of two 300-episode evaluations);
//! - on the state-only arena, the MLP flow policy and DPPO's diffusion MLP, each behaviour-cloned from random
//!   weights, are lifted by RoboFFT (RoboFFT-D for the diffusion policy).
//!
//! One RL run per test, so that libtest's two threads share them evenly on 2 cores (tests start in name order).
// Tests plant and read files freely (links, FIFOs, a user's files): the std calls robofft itself avoids.
#![allow(clippy::disallowed_methods)]

use candle_core::Device;
use robofft_env::arena::{ArenaObservation, Demonstrator};
use robofft_env::arena_run::{arena_for_model, ArenaRun};
use robofft_model::{Pi0, Pi0Config};
use robofft_policy::loaded_policy::LoadedPolicy;
use robofft_rl::builtin::{eval_success, finetune_builtin, pretrain_builtin, run_state_arena, StateArenaJob};
use robofft_rl::pretrain::PretrainConfig;
use robofft_rl::RlConfig;
use std::path::Path;

const EVAL_EPISODES: usize = 300;

/// Runs a test on a rayon pool of one thread of its own. libtest runs two tests at a time, and with
/// `RAYON_NUM_THREADS=1` both would send every parallel pass of candle's CPU ops (its fused norms and softmax,
/// the split-softmax kernel) to the global pool's one worker and wait there, sharing one core between them
/// (measured: 76 % of 2 cores busy); inside its own pool each test runs those passes on its own thread.
fn own_pool<R: Send>(test: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("a rayon pool of one thread").install(test)
}

/// RoboFFT's lift of π0 from `arena_bc` in the `robofft_reaches_90_percent_…_seed_{0,1}` tests (mean of seeds
/// 0 and 1, 60 iterations: 45.0 → 97.0 / 96.7 %, lifts 52.0 / 51.7). Each seed's test checks its lift is
/// within 2 points of it, so the π0.5 test's "at least as large as π0's" compares against the current figure
/// while the tests run side by side.
const PI0_LIFT: f64 = 0.518;

/// Finetunes `pre` with `rl` (seed `seed`) and returns the held-out ODE success.
fn run(pre: &LoadedPolicy, mut rl: RlConfig, seed: u64, dev: &Device) -> f64 {
    rl.seed = seed;
    let t = std::time::Instant::now();
    let trainer = finetune_builtin(pre, rl.clone(), dev, |tr, m| {
        if tr.iteration % 10 == 0 {
            println!("  {:?} seed {seed} it {:>3}: rollout success {:.2}", rl.algorithm, tr.iteration, m["env/success_once"]);
        }
    })
    .unwrap();
    let sr = eval_success(&*trainer.model, &pre.io, EVAL_EPISODES, rl.rollout.denoise_steps, rl.rollout.replan_steps, 50, 0).unwrap();
    println!("{:?} seed {seed}: {:.1}% after {} iterations ({:.0}s)", rl.algorithm, sr * 100.0, rl.iterations, t.elapsed().as_secs_f64());
    sr
}

/// Behaviour cloning from random weights learns (the first stage of every start below, and what
/// `--set policy.checkpoint=builtin:tiny --set pretrain.steps=3000` runs). A velocity that ignores its inputs
/// scores about 2 (unit-variance noise minus normalised actions, per action dim); 300 steps (100 of them the
/// lr warm-up) bring the loss from 2.45 to 1.26 here, the 3 000 steps of `checkpoints/arena_bc_scratch` to 0.64.
#[test]
fn bc_from_random_weights_lowers_the_flow_matching_loss() {
    own_pool(|| {
        let pcfg = PretrainConfig { steps: 300, ..PretrainConfig::default() };
        let (_, curve) = pretrain_builtin(&Pi0Config::tiny(), &Demonstrator::default(), 300, &pcfg, &Device::Cpu).unwrap();
        let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len() as f32;
        let (first, last) = (mean(&curve[..10]), mean(&curve[curve.len() - 50..]));
        println!("BC from random weights: loss {first:.3} (first 10 steps) → {last:.3} (last 50 of 300)");
        assert!(curve.iter().all(|l| l.is_finite()) && last < 0.6 * first && last < 1.5, "BC did not learn: {first} → {last}");
    })
}

/// RL on the whole pipeline's product: the tiny π0 behaviour-cloned from random weights for 3 000 steps
/// (`checkpoints/arena_bc_scratch`, which learns the vision–language binding only partly; its README has the
/// command, which the previous test's BC starts the same way). Seed robustness and the baseline are the
/// `arena_bc` tests'.
#[test]
fn robofft_improves_a_bc_policy_trained_from_scratch() {
    own_pool(|| {
        let dev = Device::Cpu;
        let pre = LoadedPolicy::from_dir(Path::new(BC_SCRATCH), &dev).unwrap();
        let k = RlConfig::arena_robofft().rollout.denoise_steps;
        let bc_model = Pi0::new(pre.pi0_cfg().unwrap(), &pre.params, &dev).unwrap();
        let bc = eval_success(&bc_model, &pre.io, EVAL_EPISODES, k, 5, 50, 0).unwrap();
        println!("BC start (checkpoints/arena_bc_scratch): {:.1}% ODE success on {EVAL_EPISODES} held-out episodes", bc * 100.0);
        assert!((0.15..=0.65).contains(&bc), "the BC start should succeed sometimes, not always: {bc}");

        let robofft = run(&pre, RlConfig::arena_robofft(), 0, &dev);
        // Paired evaluation (the same held-out episodes before and after): the standard error of a difference
        // is about 3 points here, so this margin is several standard errors.
        assert!(robofft >= bc + 0.07, "RoboFFT did not improve clearly: {bc} → {robofft}");
    })
}

const BC_SCRATCH: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../checkpoints/arena_bc_scratch");
const BC_START: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../checkpoints/arena_bc");

/// `checkpoints/arena_bc` and its held-out ODE success, checked against its README's 20–60 %. The figure is
/// evaluated once for the three tests that start there (the first to ask computes it, the others wait).
fn bc_start(dev: &Device) -> (LoadedPolicy, f64) {
    static BC: std::sync::OnceLock<f64> = std::sync::OnceLock::new();
    let pre = LoadedPolicy::from_dir(Path::new(BC_START), dev).unwrap();
    let bc = *BC.get_or_init(|| {
        let k = RlConfig::arena_robofft().rollout.denoise_steps;
        let bc_model = Pi0::new(pre.pi0_cfg().unwrap(), &pre.params, dev).unwrap();
        let bc = eval_success(&bc_model, &pre.io, EVAL_EPISODES, k, 5, 50, 0).unwrap();
        println!("BC start (checkpoints/arena_bc): {:.1}% ODE success on {EVAL_EPISODES} held-out episodes", bc * 100.0);
        bc
    });
    assert!((0.2..=0.6).contains(&bc), "checkpoints/arena_bc should start at 20–60 % as its README records (44 %): {bc}");
    (pre, bc)
}

/// RoboFFT from `arena_bc` with seed `seed`: ≥ 90 % after 60 iterations, and the lift is still `PI0_LIFT`.
fn robofft_from_arena_bc(seed: u64) {
    let dev = Device::Cpu;
    let (pre, bc) = bc_start(&dev);
    let r = run(&pre, RlConfig { iterations: 60, ..RlConfig::arena_robofft() }, seed, &dev);
    assert!(r >= 0.90, "RoboFFT seed {seed}: {bc} → {r}, below 90 %");
    let lift = r - bc;
    println!("RoboFFT lift of π0, seed {seed}: {:+.1} points (PI0_LIFT = {:+.1})", lift * 100.0, PI0_LIFT * 100.0);
    assert!(
        (lift - PI0_LIFT).abs() <= 0.02,
        "π0's lift {lift:.3} (seed {seed}) moved from PI0_LIFT = {PI0_LIFT}: update the constant the π0.5 test compares with"
    );
}

#[test]
fn robofft_reaches_90_percent_from_a_bc_start_of_about_45_percent_seed_0() {
    own_pool(|| {
        robofft_from_arena_bc(0);
    })
}

/// The second seed: the same claim, left out of CI's run for its time (one more 60-iteration run, ~35 s of the
/// suite's wall time on 2 cores; the 30-minute CI bound); the studies' 3 seeds carry the seed spread.
///   cargo test --release -p robofft-rl --test learning -- --ignored seed_1
#[test]
#[ignore = "the second seed of the arena_bc claim, out of CI for time; run by hand with --ignored"]
fn robofft_reaches_90_percent_from_a_bc_start_of_about_45_percent_seed_1() {
    own_pool(|| {
        robofft_from_arena_bc(1);
    })
}

/// The baseline on the same start and budget (named to run last: it is the shortest run).
#[test]
fn the_flow_sde_baseline_improves_the_same_bc_start() {
    own_pool(|| {
        let dev = Device::Cpu;
        let (pre, bc) = bc_start(&dev);
        let flow_sde = run(&pre, RlConfig { iterations: 60, ..RlConfig::arena_flow_sde() }, 0, &dev);
        assert!(flow_sde >= bc + 0.15, "π_RL Flow-SDE did not improve clearly: {bc} → {flow_sde}");
    })
}

/// π0.5 (adaRMSNorm expert, discrete state in the prompt) from its own BC start, with π0's preset and budget.
/// Its own test, so that it runs beside the π0 one on a second core.
#[test]
fn robofft_lifts_the_tiny_pi05_from_its_bc_start() {
    own_pool(|| {
        let dev = Device::Cpu;
        let k = RlConfig::arena_robofft().rollout.denoise_steps;
        let pre05 = LoadedPolicy::from_dir(Path::new(BC_START_PI05), &dev).unwrap();
        assert!(pre05.pi0_cfg().unwrap().pi05 && pre05.pi0_cfg().unwrap().discrete_state_input);
        let bc05 = eval_success(&Pi0::new(pre05.pi0_cfg().unwrap(), &pre05.params, &dev).unwrap(), &pre05.io, EVAL_EPISODES, k, 5, 50, 0).unwrap();
        println!("π0.5 BC start (checkpoints/arena_bc_pi05): {:.1}%", bc05 * 100.0);
        assert!((0.2..=0.6).contains(&bc05), "checkpoints/arena_bc_pi05 should start at 20–60 % as its README records: {bc05}");
        let robofft05 = run(&pre05, RlConfig { iterations: 60, ..RlConfig::arena_robofft() }, 0, &dev);
        let margin05 = robofft05 - bc05;
        println!("RoboFFT lift of π0.5: {:+.1} points (π0's: {:+.1})", margin05 * 100.0, PI0_LIFT * 100.0);
        // "As much as π0's" up to the evaluation's noise: two 300-episode success rates near 95 % differ by
        // √(2 · 0.95 · 0.05 / 300) = 1.8 points (one standard error), and the runs' f32 sums — so their figures —
        // change with the CPU (+53.0 on the machine the README records, +51.3 on another 2-core machine on 2026-12-24); 3 points is 1.7 standard errors.
        assert!(robofft05 >= 0.90, "RoboFFT seed 0 on π0.5: {bc05} → {robofft05}, below π0's 90 %");
        assert!(
            margin05 >= PI0_LIFT - PI05_LIFT_SLACK,
            "RoboFFT lifted π0.5 by {margin05:.3} ({bc05} → {robofft05}), more than {PI05_LIFT_SLACK} below π0's {PI0_LIFT}"
        );
    })
}

/// How far below π0's lift π0.5's may land and still count as "as much" (the test's comment derives it).
const PI05_LIFT_SLACK: f64 = 0.03;

const BC_START_PI05: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../checkpoints/arena_bc_pi05");

/// The second policy family through the same pipeline: the state-input MLP flow policy behaviour-cloned from
/// random weights on the state-only arena's dawdling demonstrations, then RoboFFT through the unchanged
/// trainer, judged on held-out episodes by the evaluation protocol: `robofft quickstart --policy mlp`'s job
/// (`StateArenaJob::default()`, figure in `results/mlp_state_arena`) for seed 0 with 200 evaluation episodes.
#[test]
fn robofft_lifts_the_mlp_flow_policy_on_the_state_only_arena() {
    own_pool(|| {
        let t = std::time::Instant::now();
        let job = StateArenaJob { eval_every: 20, eval_episodes: 200, ..StateArenaJob::default() };
        let cfg = arena_for_model(0, 0);
        assert_eq!(cfg.observation, ArenaObservation::State);
        let mut env = ArenaRun::new(cfg, job.rl.rollout.num_envs);
        let run = run_state_arena(&job, 0, &mut env, &Device::Cpu, &mut |p| {
            println!("MLP state arena: iteration {:>3}, {:>6} env steps: {:.1}% held-out success", p.iteration, p.env_steps, p.success * 100.0)
        })
        .unwrap();
        let (bc, rl) = (run.curve[0].success, run.curve.last().unwrap().success);
        println!("MLP flow policy, state-only arena: BC {:.1}% → RoboFFT {:.1}% ({:.0}s)", bc * 100.0, rl * 100.0, t.elapsed().as_secs_f64());
        // Chance is one target in three (33 %) even at full speed; BC measured 69.0 % here (the demonstrator dawdles
        // in half its episodes), 66.7–75.0 % over seeds 0–2 on 300 episodes (`results/mlp_state_arena`). RoboFFT
        // measured 91.5 % after 60 iterations (lift 22.5; 17.3–25.3 over the seeds): 15 points of lift is ~4
        // standard errors of a paired 200-episode difference, and below every measured lift.
        assert!(bc >= 0.5, "BC of the MLP should succeed well above chance (1/3): {bc}");
        assert!(rl >= bc + 0.15, "RoboFFT did not lift the MLP clearly: {bc} → {rl}");
    })
}

/// The diffusion family through the same pipeline: DPPO's diffusion MLP (ε-prediction, cosine DDPM of 20 steps,
/// the last 10 finetuned through a trainable copy) behaviour-cloned by denoising score matching on the state-only
/// arena's dawdling demonstrations (`checkpoints/arena_bc_diffusion`, made by [`write_arena_bc_diffusion`]), then
/// RoboFFT-D (the forward-process surrogate on its Δλ̃-weighted score matching, DDPM rollouts with DPPO's std
/// floor 0.1) through the unchanged trainer, judged on held-out episodes with DPPO's deterministic-mode DDPM
/// evaluation.
#[test]
fn robofft_d_lifts_the_diffusion_mlp_on_the_state_only_arena() {
    own_pool(|| {
        use robofft_rl::builtin::finetune_policy;
        use robofft_rl::flow_policy::PolicyArchitecture;
        let t = std::time::Instant::now();
        let dev = Device::Cpu;
        let arena = arena_for_model(0, 0);
        assert_eq!(arena.observation, ArenaObservation::State);
        let pre = LoadedPolicy::from_dir(Path::new(BC_DIFFUSION), &dev).unwrap();
        let robofft_policy::loaded_policy::PolicyArch::FlowMlp(bundle) = &pre.arch else { panic!("{BC_DIFFUSION} is not a state-policy bundle") };
        assert!(bundle.diffusion.is_some(), "{BC_DIFFUSION} is not a diffusion bundle");
        let mut rl = RlConfig { iterations: DIFFUSION_ITERATIONS, ..RlConfig::arena_robofft() };
        rl.rollout.sampler = robofft_rl::config::RolloutSampler::Ddpm { min_std: 0.1 };
        (rl.surrogate.kl_beta, rl.surrogate.alpha_ratio, rl.surrogate.n_mc) = (0.0, 1.0, 16);
        rl.surrogate.t_sampling = robofft_rl::config::TimeSampling::Uniform;
        rl.ppo.beta_neg = 0.125;
        rl.optim.actor_lr = 5e-5;
        let mut env = ArenaRun::new(arena, rl.rollout.num_envs);
        let bc = diffusion_arena_success(&*bundle.build(&pre.params, &dev).unwrap(), &pre.io, &mut env);
        println!("diffusion MLP, state-only arena: BC ({BC_DIFFUSION}) {:.1}%", bc * 100.0);
        let trainer = finetune_policy(bundle, &pre.params, &pre.io, rl, &mut env, &dev, &mut |tr, m, _| {
            if tr.iteration % 10 == 0 {
                println!("  RoboFFT-D it {:>3}: rollout success {:.2}, clip {:.3}", tr.iteration, m["env/success_once"], m["train/actor/clip_fraction"]);
            }
            Ok(())
        })
        .unwrap();
        let after = diffusion_arena_success(&*trainer.model, &pre.io, &mut env);
        println!("diffusion MLP, state-only arena: BC {:.1}% → RoboFFT-D {:.1}% ({:.0}s)", bc * 100.0, after * 100.0, t.elapsed().as_secs_f64());
        // Chance is one target in three. Measured here (seed 0, 200 held-out episodes): BC 58.0 % (its README),
        // RoboFFT-D 76.0 % after 100 iterations (rollout success 0.53 → 0.75). 12 points is ~2.7 standard errors of
        // a paired 200-episode difference and below the measured lift of 18.
        assert!((0.45..=0.7).contains(&bc), "{BC_DIFFUSION} should start at 45–70 % as its README records (58 %): {bc}");
        assert!(after >= bc + 0.12, "RoboFFT-D did not lift the diffusion MLP clearly: {bc} → {after}");
    })
}

/// Writes `checkpoints/arena_bc_diffusion`, the start of the test above (its README has the figures):
/// `cargo test --release -p robofft-rl --test learning -- --ignored write_arena_bc_diffusion`. DPPO's diffusion
/// MLP at the arena's widths, behaviour-cloned by denoising score matching from random weights (seed 0) on 1 000
/// dawdling demonstrations; deterministic for the seed, ~40 s of one core.
#[test]
#[ignore = "writes checkpoints/arena_bc_diffusion; run by hand to remake it"]
fn write_arena_bc_diffusion() {
    use robofft_model::flow_mlp::{Activation, BundleConfig, FlowMlpConfig, DIFFUSION_BUNDLE_TYPE};
    use robofft_model::norm_stats::{NormMode, NormStats, Stats};
    use robofft_rl::flow_policy::PolicyArchitecture;
    let (dev, t) = (Device::Cpu, std::time::Instant::now());
    let arena = arena_for_model(0, 0);
    assert_eq!(arena.observation, ArenaObservation::State);
    let (h, a) = (5, 2);
    let network = FlowMlpConfig {
        obs_dim: robofft_env::arena::STATE_DIM,
        action_horizon: h,
        action_dim: a,
        time_dim: 16,
        width: 128,
        blocks: 1,
        activation: Activation::Mish,
        cond_mlp: vec![],
    };
    let bundle = BundleConfig {
        kind: DIFFUSION_BUNDLE_TYPE.into(),
        architecture: network.clone(),
        n_action_steps: h,
        normalization: NormMode::MinMax,
        env: None,
        diffusion: Some(robofft_model::ddpm::DiffusionConfig::dppo()),
    };
    let data = robofft_rl::pretrain::collect_demos(&arena, &Demonstrator::default(), 1000, 0, h, 0);
    // DPPO's min-max normalisation to [−1, 1], the range its x̂0 clamp assumes.
    let states: Vec<&[f32]> = data.iter().map(|d| d.obs.state.as_slice()).collect();
    let actions: Vec<&[f32]> = data.iter().flat_map(|d| d.actions.iter().map(|r| r.as_slice())).collect();
    let norm = NormStats { state: Stats::min_max_of(&states, network.obs_dim), actions: Stats::min_max_of(&actions, a) };
    let start = LoadedPolicy::flow_mlp(bundle.clone(), network.random_params(0, &dev).unwrap(), norm, "random weights");
    let pcfg = PretrainConfig { steps: DIFFUSION_BC_STEPS, batch_size: 128, lr: 1e-3, ..PretrainConfig::default() };
    let (params, curve) = robofft_rl::pretrain::pretrain(&bundle, start.params.clone(), &start.io, &data, a, &pcfg, &dev, &|_, _| {}).unwrap();
    let tail = &curve[curve.len() - 50..];
    println!("DSM loss {:.3} → {:.3} (mean of the last 50), {:.0} s", curve[0], tail.iter().sum::<f32>() / 50.0, t.elapsed().as_secs_f64());
    let pre = start.with_params(params, "behaviour cloning on the state-only arena's demonstrations");
    pre.write(Path::new(BC_DIFFUSION), &pre.params, robofft_model::weights::Layout::OpenpiConverted, candle_core::DType::F32, "robofft/arena", h, true)
        .unwrap();
    let mut env = ArenaRun::new(arena, RlConfig::arena_robofft().rollout.num_envs);
    let bc = diffusion_arena_success(&*bundle.build(&pre.params, &dev).unwrap(), &pre.io, &mut env);
    println!("wrote {BC_DIFFUSION}: {:.1}% held-out success ({DIFFUSION_EVAL_EPISODES} episodes)", bc * 100.0);
}

/// Held-out success of a diffusion policy on the state-only arena: the evaluation protocol's episodes (run seed 0),
/// DPPO's deterministic-mode DDPM (the model's evaluation sampler), chunks of 5.
fn diffusion_arena_success(m: &dyn robofft_rl::flow_policy::FlowPolicy, io: &robofft_policy::policy_io::PolicyIo, env: &mut ArenaRun) -> f64 {
    use robofft_env::RunEnv;
    let request = robofft_env::evaluation::EvalRequest {
        episodes: DIFFUSION_EVAL_EPISODES,
        tasks: vec![],
        videos_per_task: 0,
        max_steps: None,
        rollout_denoise_steps: 10,
        replan_steps: 5,
        run_seed: 0,
    };
    let protocol = env.eval_protocol(&request);
    let mut actor = robofft_rl::eval_actor::trainer_actor(m, io, protocol.denoise_steps, protocol.replan_steps);
    env.evaluate(&mut actor, &protocol, &mut |_| {}).unwrap().success()
}

const BC_DIFFUSION: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../checkpoints/arena_bc_diffusion");
/// Behaviour cloning of the arena's diffusion MLP: 8 000 steps of 128 (3 000 of 32, the flow MLP's, leave it at
/// 19 %: score matching over 20 noise levels needs more data passes than flow matching).
const DIFFUSION_BC_STEPS: usize = 8000;
/// RoboFFT-D's iterations; its actor lr is 5e-5 (the arena preset's 3e-4 drives the held-out success down,
/// 58 → 38 % in 60 iterations, and 1.5e-4 leaves it flat, 58 → 57 %, while the noisy rollouts improve).
const DIFFUSION_ITERATIONS: usize = 100;
const DIFFUSION_EVAL_EPISODES: usize = 200;
