//! GRPO: the group-relative advantage on hand-computed groups, the success band, groups of resets sharing one
//! initial state, the config's errors, and short real training runs with the RoboFFT surrogate and Flow-SDE.

use super::common::*;
use robofft_env::{EnvObservation, EpisodeRecord, StepOutcome};
use robofft_policy::loaded_policy::LoadedPolicy;
use robofft_rl::builtin::arena_config;
use robofft_rl::config::{Advantage, Algorithm};
use robofft_rl::grpo::{assign, group_advantages, in_band, GrpoConfig};
use robofft_rl::metrics as key;
use robofft_rl::rollout::ChunkSample;
use robofft_rl::trainer::Trainer;
use robofft_rl::RlConfig;
use std::path::Path;

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-5
}

/// (R − mean) / (std + ε) with the unbiased std (RLinf's `torch.std`).
#[test]
fn the_group_advantage_is_the_return_standardised_within_its_group() {
    // 3 successes of 8: mean 0.375, unbiased variance 8/7 · 0.375 · 0.625 = 0.267857, std 0.517549.
    let a = group_advantages(&[1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0], 1e-6);
    for (r, a) in [1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0].iter().zip(&a) {
        let want = if *r == 1.0 { 0.625 / 0.517549 } else { -0.375 / 0.517549 };
        assert!(close(*a, want), "{a} != {want}");
    }
    // Returns that are not 0/1: [3, 1] → mean 2, std √2, A = ±1/√2.
    let a = group_advantages(&[3.0, 1.0], 0.0);
    assert!(close(a[0], std::f64::consts::FRAC_1_SQRT_2) && close(a[1], -std::f64::consts::FRAC_1_SQRT_2), "{a:?}");
    // ε bounds a uniform group's advantages at 0 instead of 0/0.
    assert_eq!(group_advantages(&[1.0; 8], 1e-6), vec![0.0; 8]);
    // ε is added to the std, not to the variance: returns [0, 2] (std √2) with ε = 1 give ±1 / (√2 + 1).
    let a = group_advantages(&[0.0, 2.0], 1.0);
    let want = 1.0 / (2f64.sqrt() + 1.0);
    assert!(close(a[0], -want) && close(a[1], want), "{a:?}");
}

fn chunk(env: usize, ends: Option<bool>) -> ChunkSample {
    ChunkSample {
        env,
        input: Default::default(),
        actions: vec![],
        record: Default::default(),
        prefix: None,
        value: 0.0,
        reward: ends.is_some_and(|s| s) as u8 as f32,
        terminated: ends.is_some_and(|s| s),
        truncated: ends.is_some_and(|s| !s),
        bootstrap_value: 0.0,
        advantage: f32::NAN,
        ret: f32::NAN,
    }
}

/// One round on `successes.len()` environments: env e runs episode id `ids[e]`, succeeds as `successes[e]`
/// (None: lost to an infrastructure failure), in 1 chunk when e is even and 2 when odd (samples interleaved
/// across environments, in time order per environment, as the rollout writes them).
fn round(ids: &[u64], successes: &[Option<bool>]) -> (Vec<ChunkSample>, Vec<EpisodeRecord>) {
    let n = ids.len();
    let mut samples: Vec<ChunkSample> = (0..n).filter(|e| e % 2 == 1).map(|e| chunk(e, None)).collect();
    samples.extend((0..n).map(|e| chunk(e, Some(successes[e].unwrap_or(false)))));
    let records = (0..n)
        .map(|e| {
            let s = successes[e].unwrap_or(false);
            EpisodeRecord { episode: ids[e], success: s, length: 3, ret: s as u8 as f32, infra_failure: successes[e].is_none() }
        })
        .collect();
    (samples, records)
}

/// Groups of 10 with 0, 1, 9 and 10 successes: mean 0.1 and 0.9 lie on the band's bounds and are kept (RLinf's
/// `>=` / `<=`), all-fail and all-succeed are dropped with every chunk of their episodes; every chunk of a kept
/// episode carries its episode's advantage.
#[test]
fn the_success_band_keeps_groups_within_its_bounds_inclusive_and_drops_the_rest() -> R<()> {
    assert!(in_band(0.1, [0.1, 0.9]) && in_band(0.9, [0.1, 0.9]) && in_band(0.5, [0.1, 0.9]));
    assert!(!in_band(0.0, [0.1, 0.9]) && !in_band(1.0, [0.1, 0.9]) && !in_band(0.0999, [0.1, 0.9]) && !in_band(0.9001, [0.1, 0.9]));
    let cfg = GrpoConfig { group_size: 10, ..GrpoConfig::default() };
    let wins = [0usize, 1, 9, 10];
    let ids: Vec<u64> = (0..40).map(|e| 100 + e as u64 / 10).collect();
    let successes: Vec<Option<bool>> = (0..40).map(|e| Some(e % 10 < wins[e / 10])).collect();
    let (samples, records) = round(&ids, &successes);
    let (kept, m) = assign(samples, &records, 40, &cfg)?;
    assert_eq!((m[key::GRPO_GROUPS], m[key::GRPO_KEPT_GROUPS]), (4.0, 2.0));
    // Envs 10..29: ten of one chunk, ten of two.
    assert_eq!(kept.len(), 30);
    assert_eq!(m[key::GRPO_KEPT_SAMPLES], 30.0);
    // 1 of 10: mean 0.1, unbiased variance 0.9 / 9 = 0.1, std 0.316228.
    let std = 0.1f64.sqrt();
    for s in &kept {
        assert!((10..30).contains(&s.env), "a chunk of a dropped group was kept: env {}", s.env);
        let success = successes[s.env] == Some(true);
        let want = match (s.env / 10, success) {
            (1, true) => 0.9 / std,
            (1, false) => -0.1 / std,
            (2, true) => 0.1 / std,
            (_, _) => -0.9 / std,
        };
        assert!(close(s.advantage as f64, want), "env {}: A = {} != {want}", s.env, s.advantage);
        assert_eq!(s.ret, success as u8 as f32);
    }
    assert!(close(m[key::GRPO_RETURN_STD], std));

    // A narrower band drops the 1-of-10 and 9-of-10 groups too.
    let (samples, records) = round(&ids, &successes);
    let (kept, m) = assign(samples, &records, 40, &GrpoConfig { success_band: [0.2, 0.8], ..cfg.clone() })?;
    assert!(kept.is_empty() && m[key::GRPO_KEPT_GROUPS] == 0.0 && !m.contains_key(key::GRPO_RETURN_STD));
    Ok(())
}

/// An episode lost to an infrastructure failure leaves its group (no return), which is judged on the rest;
/// a group with fewer than two counted episodes is dropped; ids that do not form groups of G are an error.
#[test]
fn infrastructure_failures_leave_their_group_and_ids_must_form_groups() -> R<()> {
    let cfg = GrpoConfig { group_size: 4, ..GrpoConfig::default() };
    let ids = [7, 7, 7, 7, 8, 8, 8, 8];
    let successes = [Some(true), Some(false), Some(false), None, Some(true), None, None, None];
    let (samples, records) = round(&ids, &successes);
    let (kept, m) = assign(samples, &records, 8, &cfg)?;
    assert_eq!(m[key::GRPO_KEPT_GROUPS], 1.0);
    // [1, 0, 0]: mean 1/3, unbiased variance 1/3.
    let std = (1.0f64 / 3.0).sqrt();
    let mut envs: Vec<usize> = kept.iter().map(|s| s.env).collect();
    envs.dedup();
    assert_eq!(envs.iter().copied().collect::<std::collections::BTreeSet<_>>(), [0, 1, 2].into());
    for s in &kept {
        let want = if s.env == 0 { (2.0 / 3.0) / std } else { -(1.0 / 3.0) / std };
        assert!(close(s.advantage as f64, want), "env {}: {} != {want}", s.env, s.advantage);
    }
    // Every reset its own id (GAE's numbering) is not a GRPO rollout.
    let (samples, records) = round(&[1, 2, 3, 4], &[Some(true), Some(false), Some(true), Some(false)]);
    let e = assign(samples, &records, 4, &cfg).err().ok_or("distinct ids were accepted as groups")?.to_string();
    assert!(e.contains("episode id 1") && e.contains("rl.grpo.group_size = 4"), "{e}");
    Ok(())
}

/// One logged reset: environment, episode id, and the initial observation's prompt, state and image.
type Reset = (usize, u64, String, Vec<f32>, Vec<u8>);

/// The arena behind a log of its resets.
struct Logged {
    arena: Arena,
    resets: Vec<Reset>,
}

impl VecEnv for Logged {
    fn num_envs(&self) -> usize {
        self.arena.num_envs()
    }
    fn action_dim(&self) -> usize {
        self.arena.action_dim()
    }
    fn max_steps(&self) -> usize {
        self.arena.max_steps()
    }
    fn reset(&mut self, i: usize, episode: u64) -> anyhow::Result<EnvObservation> {
        let o = self.arena.reset(i, episode)?;
        self.resets.push((i, episode, o.prompt.clone(), o.state.clone(), o.images[0].data.clone()));
        Ok(o)
    }
    fn step(&mut self, active: &[usize], actions: &[Vec<f32>]) -> anyhow::Result<Vec<(EnvObservation, StepOutcome)>> {
        self.arena.step(active, actions)
    }
}

fn grpo(preset: &str, num_envs: usize, episodes_per_env: usize) -> RlConfig {
    let mut rl = RlConfig::preset(preset).unwrap();
    rl.advantage = Advantage::Grpo;
    (rl.rollout.num_envs, rl.rollout.episodes_per_env) = (num_envs, episodes_per_env);
    rl
}

/// With GRPO the trainer resets G consecutive environments of a round with one episode id, so the G start
/// from one initial state (same prompt, image and state); different groups, and the next round, differ.
/// With GAE every reset has its own id.
#[test]
fn the_g_resets_of_a_group_share_one_initial_state_and_groups_differ() -> R<()> {
    let cfg = Pi0Config::tiny();
    let start = LoadedPolicy::random(cfg.clone(), 3, None, &dev())?;
    for advantage in [Advantage::Grpo, Advantage::Gae] {
        let mut rl = grpo("arena_robofft", 16, 2);
        rl.advantage = advantage;
        rl.grpo.group_size = 4;
        rl.rollout.denoise_steps = 2;
        let mut env = Logged { arena: Arena::new(arena_config(&cfg), 16), resets: vec![] };
        let mut trainer = Trainer::new(rl.checked()?, &cfg, start.params.clone(), &dev())?;
        let rollout = trainer.collect(&start.io, &mut env)?;
        assert_eq!(env.resets.len(), 32);
        let ids: std::collections::BTreeSet<u64> = env.resets.iter().map(|r| r.1).collect();
        if advantage == Advantage::Gae {
            assert_eq!(ids.len(), 32, "GAE: every reset its own initial state");
            continue;
        }
        assert_eq!(ids.len(), 8, "2 rounds × 4 groups of 4");
        for (k, (i, id, prompt, state, image)) in env.resets.iter().enumerate() {
            assert_eq!(*i, k % 16, "resets in environment order");
            let first = &env.resets[k - k % 4];
            assert_eq!((*id, prompt, state, image), (first.1, &first.2, &first.3, &first.4), "env {i} of round {} left its group's state", k / 16);
        }
        // Distinct ids are distinct initial states here (4 colours × 4 slots × 3 goals × the agent's start).
        let starts: std::collections::BTreeSet<(String, Vec<u32>)> =
            env.resets.iter().map(|r| (r.2.clone(), r.3.iter().map(|v| v.to_bits()).collect())).collect();
        assert_eq!(starts.len(), 8);
        assert!(rollout.metrics.contains_key(key::GRPO_GROUPS) && !rollout.metrics.contains_key(key::EXPLAINED_VARIANCE));
        assert_eq!(rollout.metrics[key::GRPO_GROUPS], 8.0);
        assert!(rollout.samples.iter().all(|s| s.value == 0.0), "no critic forward in a GRPO rollout");
    }
    Ok(())
}

/// Each bad `[rl.grpo]` value is refused with its key, value and range, and env counts that do not split into
/// groups are refused when GRPO is on (and only then).
#[test]
fn grpo_config_errors_name_the_key_the_value_and_the_range() {
    type Edit = dyn Fn(&mut RlConfig);
    let cases: &[(&Edit, &str)] = &[
        (&|c| c.rollout.num_envs = 30, "rl.rollout.num_envs = 30 is not a multiple of rl.grpo.group_size = 8"),
        (&|c| c.grpo.group_size = 1, "rl.grpo.group_size = 1 is out of range (2 to 65536"),
        (&|c| c.grpo.group_size = 0, "rl.grpo.group_size = 0 is out of range"),
        (&|c| c.grpo.success_band = [0.9, 0.1], "rl.grpo.success_band = [0.9, 0.1] is out of range (0 ≤ lower ≤ upper ≤ 1)"),
        (&|c| c.grpo.success_band = [-0.1, 0.9], "rl.grpo.success_band = [-0.1, 0.9] is out of range"),
        (&|c| c.grpo.success_band = [0.1, f64::NAN], "rl.grpo.success_band = [0.1, NaN] is out of range"),
        (&|c| c.grpo.eps = 0.0, "rl.grpo.eps = 0 is out of range (> 0)"),
        (&|c| c.grpo.eps = f64::NAN, "rl.grpo.eps = NaN is out of range (> 0)"),
    ];
    for (edit, want) in cases {
        let mut c = grpo("arena_robofft", 32, 2);
        c.clone().checked().unwrap();
        edit(&mut c);
        let e = c.checked().expect_err(want).to_string();
        assert!(e.contains(want), "expected `{want}` in: {e}");
    }
    // Under GAE the env count need not be a multiple of G.
    let mut c = grpo("arena_robofft", 30, 2);
    c.advantage = Advantage::Gae;
    c.checked().unwrap();
    // The keys deserialise with RLinf's defaults, and an unknown one is refused by name.
    let d: GrpoConfig = serde_json::from_str("{}").unwrap();
    assert_eq!((d.group_size, d.success_band, d.eps), (8, [0.1, 0.9], 1e-6));
    let e = serde_json::from_str::<GrpoConfig>("{\"groupsize\": 8}").unwrap_err().to_string();
    assert!(e.contains("unknown field `groupsize`"), "{e}");
}

const BC_START: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../checkpoints/arena_bc");

/// GRPO end to end with the RoboFFT surrogate and with π_RL Flow-SDE, from the behaviour-cloned arena policy
/// (~45 %, so groups of 8 mix successes and failures): two iterations on 16 environments train the actor on
/// the kept groups, report GRPO's metrics instead of the critic's, and leave the value head and its optimiser
/// untouched.
#[test]
fn grpo_trains_with_the_robofft_surrogate_and_with_flow_sde() -> R<()> {
    let pre = LoadedPolicy::from_dir(Path::new(BC_START), &dev())?;
    for preset in ["arena_robofft", "arena_flow_sde"] {
        let rl = grpo(preset, 16, 1);
        let mut trainer = Trainer::new(rl.clone().checked()?, pre.pi0_cfg().unwrap(), pre.params.clone(), &dev())?;
        assert_eq!(trainer.cfg.algorithm, if preset == "arena_robofft" { Algorithm::Robofft } else { Algorithm::FlowSde });
        let actor_before: Vec<Tensor> = trainer.actor_vars.iter().map(|(_, v)| v.as_tensor().copy()).collect::<candle_core::Result<_>>()?;
        let critic_before: Vec<Tensor> = trainer.value_head.mlp.vars.iter().map(|(_, v)| v.as_tensor().copy()).collect::<candle_core::Result<_>>()?;
        let mut env = Arena::new(arena_config(pre.pi0_cfg().unwrap()), 16);
        let mut kept = 0.0;
        for _ in 0..2 {
            let m = trainer.iterate(&pre.io, &mut env)?;
            println!(
                "GRPO {preset}: success {:.2}, groups kept {}/{}, samples {}/{}",
                m[key::ENV_SUCCESS],
                m[key::GRPO_KEPT_GROUPS],
                m[key::GRPO_GROUPS],
                m[key::GRPO_KEPT_SAMPLES],
                m[key::ENV_CHUNK_SAMPLES]
            );
            assert_eq!(m[key::GRPO_GROUPS], 2.0);
            kept += m[key::GRPO_KEPT_GROUPS];
            for k in [key::VALUE_LOSS, key::VALUE_CLIP_RATIO, key::EXPLAINED_VARIANCE, key::CRITIC_GRAD_NORM] {
                assert!(!m.contains_key(k), "{preset}: a critic metric {k} under GRPO");
            }
            if m[key::GRPO_KEPT_GROUPS] > 0.0 {
                for k in [key::POLICY_LOSS, key::RATIO, key::GRAD_NORM] {
                    assert!(m.get(k).is_some_and(|v| v.is_finite()), "{preset}: {k} missing or not finite: {m:?}");
                }
            }
        }
        assert!(kept > 0.0, "{preset}: no group of the BC policy fell inside the band in two iterations");
        let moved =
            trainer.actor_vars.iter().zip(&actor_before).any(|((_, v), b)| scalar(&(v.as_tensor() - b).unwrap().abs().unwrap().max_all().unwrap()) > 0.0);
        assert!(moved, "{preset}: the actor did not move");
        for ((name, v), b) in trainer.value_head.mlp.vars.iter().zip(&critic_before) {
            assert_eq!(scalar(&(v.as_tensor() - b)?.abs()?.max_all()?), 0.0, "{preset}: the value head's {name} moved under GRPO");
        }
        assert_eq!(trainer.critic_optimizer().step, 0, "{preset}: a critic optimiser step under GRPO");
    }
    Ok(())
}
