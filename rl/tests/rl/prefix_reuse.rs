//! The update reading the rollout's prefix cache (`rl.update.prefix_cache = "reuse"`) against recomputing it
//! for every micro-batch. Where the prefix is frozen (expert scope) the two are the same computation but for
//! where the prefix rows were batched: the rollout computes a call's rows together, the update a micro-batch's.
//! candle's CPU matrix products are not row-independent across batch sizes (the GEMM path depends on the row
//! count: on this machine tiny π0's prefix keys of a 1–3-observation batch differ in the last bit from the same
//! rows in a batch of 48), so the two agree to f32 rounding of the prefix, not always to the bit.

use super::algorithms::small;
use super::common::*;
use robofft_policy::loaded_policy::LoadedPolicy;
use robofft_rl::algorithm::{objective, MicroBatch, Models};
use robofft_rl::builtin::arena_config;
use robofft_rl::config::{CacheDtype, PrefixCacheMode, TrainScope};
use robofft_rl::flow_policy::Conditioning;
use robofft_rl::trainer::Trainer;

/// One micro-batch's policy loss and the gradient of every trainable tensor, with the prefix from the
/// rollout's kept rows and recomputed, for every algorithm on tiny π0 and π0.5: a rollout of 8 environments
/// (calls of up to 8 observations) and micro-batches of 2 and 5 of its samples. Bound: the loss within 1e-5
/// relative, each gradient within 1e-4 of its largest entry — a one-ulp (6e-8 relative) perturbation of the
/// keys and values, carried through the tiny expert's 2 layers, a softmax and the loss; measured here at most
/// 1.8e-6 on the loss and 1.35e-5 on the gradients (printed).
#[test]
fn reusing_the_rollout_prefix_equals_recomputing_it_to_f32_rounding() -> R<()> {
    let (mut worst_loss, mut worst_grad) = (0f64, 0f32);
    for model_cfg in [Pi0Config::tiny(), Pi0Config::tiny_pi05()] {
        for preset in ["robofft", "pi_rl_flow_sde", "pi_rl_flow_noise", "fpo", "drwr"] {
            let mut rl = small(preset);
            rl.rollout.num_envs = 8;
            rl.update.prefix_cache = PrefixCacheMode::Reuse;
            let start = LoadedPolicy::random(model_cfg.clone(), 3, None, &dev())?;
            let mut env = Arena::new(arena_config(&model_cfg), rl.rollout.num_envs);
            let mut trainer = Trainer::new(rl.checked()?, &model_cfg, start.params.clone(), &dev())?;
            let rollout = trainer.collect(&start.io, &mut env)?;
            assert!(rollout.samples.iter().all(|s| s.prefix.is_some()), "{preset}: reuse keeps every sample's prefix");
            let what = format!("{preset} on {}", model_cfg.variant_name());
            let m = trainer.model.as_ref();
            let models = Models {
                theta: m,
                old: m,
                reference: trainer.reference.as_ref(),
                noise_head: trainer.noise_head.as_ref(),
                anchor: None,
                theta_is_old: true,
                prefix_trains: false,
            };
            for idx in [vec![0usize, 5], vec![1, 2, 3, 9, 4]] {
                let batch: Vec<_> = idx.iter().map(|&k| &rollout.samples[k]).collect();
                let mb = MicroBatch::from_samples(&batch, &idx, m.action_horizon(), m.action_dim(), rollout.env_dims, &dev())?;
                let kept: Vec<&Conditioning> = batch.iter().map(|s| s.prefix.as_ref().expect("kept")).collect();
                let caches = [m.stack_conditioning(&kept)?, models.theta_cache(&mb.obs)?];
                let mut out = Vec::new();
                for cache in &caches {
                    let obj = objective(trainer.cfg.algorithm);
                    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
                    let mut state = obj.begin_update(&trainer.cfg, rollout.samples.len(), &mut rng)?;
                    let pl = obj.policy_loss(&trainer.cfg, &models, cache, &mb, &mut state, &mut rng)?;
                    let grads = pl.loss.backward()?;
                    let g: Vec<Option<Tensor>> = trainer.actor_vars.iter().map(|(_, v)| grads.get(v.as_tensor()).cloned()).collect();
                    out.push((scalar(&pl.loss), g));
                }
                let ((l0, g0), (l1, g1)) = (&out[0], &out[1]);
                worst_loss = worst_loss.max((l0 - l1).abs() / l1.abs().max(1.0));
                assert!(l0.is_finite() && (l0 - l1).abs() <= 1e-5 * l1.abs().max(1.0), "{what} {idx:?}: loss reused {l0} vs recomputed {l1}");
                for ((name, _), (a, b)) in trainer.actor_vars.iter().zip(g0.iter().zip(g1)) {
                    let (Some(a), Some(b)) = (a, b) else {
                        assert_eq!(a.is_some(), b.is_some(), "{what}: {name} has a gradient one way only");
                        continue;
                    };
                    let scale = b.abs()?.max_all()?.to_scalar::<f32>()?;
                    let diff = (a - b)?.abs()?.max_all()?.to_scalar::<f32>()?;
                    assert!(diff <= 1e-4 * scale.max(1e-6), "{what} {idx:?}: ∂{name} differs by {diff} (largest entry {scale})");
                    worst_grad = worst_grad.max(diff / scale.max(1e-6));
                }
            }
        }
    }
    println!("reused against recomputed: loss within {worst_loss:e} relative, gradients within {worst_grad:e} of their largest entry");
    Ok(())
}

/// A whole iteration with reuse on: the update reads every sample's kept prefix (`update/prefix_reused` = 1)
/// and, from the same rollout, trains to the same policy loss as recomputing, within the rounding above carried
/// through two epochs of AdamW (whose normalised steps and the clip's edges let it grow): 1e-3 relative.
#[test]
fn an_iteration_with_reuse_trains_as_one_recomputing() -> R<()> {
    let model_cfg = Pi0Config::tiny();
    let mut losses = Vec::new();
    for mode in [PrefixCacheMode::Recompute, PrefixCacheMode::Reuse] {
        let mut rl = small("robofft");
        (rl.rollout.num_envs, rl.ppo.update_epochs, rl.ppo.minibatch_size, rl.ppo.micro_batch_size) = (8, 2, 6, 3);
        rl.update.prefix_cache = mode;
        let start = LoadedPolicy::random(model_cfg.clone(), 3, None, &dev())?;
        let mut env = Arena::new(arena_config(&model_cfg), rl.rollout.num_envs);
        let mut trainer = Trainer::new(rl.checked()?, &model_cfg, start.params.clone(), &dev())?;
        let m = trainer.iterate(&start.io, &mut env)?;
        assert_eq!(m[robofft_rl::metrics::PREFIX_REUSED], f64::from(mode == PrefixCacheMode::Reuse), "{mode:?}");
        losses.push(m[robofft_rl::metrics::POLICY_LOSS]);
    }
    assert!((losses[0] - losses[1]).abs() <= 1e-3 * losses[0].abs().max(1.0), "policy loss recomputed {} vs reused {}", losses[0], losses[1]);
    Ok(())
}

/// `auto` is the default and reuses in expert scope; it recomputes where the prefix trains (full scope), saying
/// why, as `recompute` always does; `reuse`
/// with a training prefix is refused naming the key; bf16 storage halves the bytes per sample; a budget too
/// small for one sample falls back to recomputing for the whole iteration.
#[test]
fn auto_reuses_only_where_exact_and_within_budget() -> R<()> {
    let model_cfg = Pi0Config::tiny();
    let start = LoadedPolicy::random(model_cfg.clone(), 3, None, &dev())?;
    let trainer_with = |f: &dyn Fn(&mut robofft_rl::RlConfig)| -> R<Trainer> {
        let mut rl = small("robofft");
        f(&mut rl);
        Ok(Trainer::new(rl.checked()?, &model_cfg, start.params.clone(), &dev())?)
    };
    assert_eq!(small("robofft").update.prefix_cache, PrefixCacheMode::Auto, "auto is the default");
    let auto = trainer_with(&|_| {})?.prefix_plan();
    assert!(auto.keep.is_some() && auto.why.starts_with("reused"), "auto in expert scope: {}", auto.why);
    let recompute = trainer_with(&|rl| rl.update.prefix_cache = PrefixCacheMode::Recompute)?.prefix_plan();
    assert!(recompute.keep.is_none() && recompute.why.contains("\"recompute\""), "recompute: {}", recompute.why);
    let full = trainer_with(&|rl| (rl.train_scope, rl.update.prefix_cache) = (TrainScope::Full, PrefixCacheMode::Auto))?.prefix_plan();
    assert!(full.keep.is_none() && full.why.contains("trains the prefix"), "auto in full scope: {}", full.why);
    let mut rl = small("robofft");
    (rl.train_scope, rl.update.prefix_cache) = (TrainScope::Full, PrefixCacheMode::Reuse);
    let err = rl.checked().err().map(|e| e.to_string()).unwrap_or_default();
    assert!(err.contains("rl.update.prefix_cache = \"reuse\"") && err.contains("full"), "reuse in full scope: {err}");
    let f32_bytes = auto.row_bytes;
    let bf16 = trainer_with(&|rl| (rl.update.prefix_cache, rl.update.prefix_cache_dtype) = (PrefixCacheMode::Auto, CacheDtype::Bf16))?.prefix_plan();
    assert_eq!(2 * bf16.row_bytes, f32_bytes, "bf16 rows take half the bytes");
    // A budget below one sample's row: the rollout lets the rows go and the update recomputes.
    let mut rl = small("robofft");
    (rl.update.prefix_cache, rl.update.prefix_cache_budget) = (PrefixCacheMode::Auto, 1e-12);
    let mut trainer = Trainer::new(rl.checked()?, &model_cfg, start.params.clone(), &dev())?;
    let mut env = Arena::new(arena_config(&model_cfg), 4);
    let rollout = trainer.collect(&start.io, &mut env)?;
    assert!(rollout.samples.iter().all(|s| s.prefix.is_none()), "over the budget no sample keeps its prefix");
    assert_eq!(rollout.metrics[robofft_rl::metrics::PREFIX_REUSED], 0.0);
    Ok(())
}
