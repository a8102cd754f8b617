//! The update reading the rollout's prefix cache (`rl.update.prefix_cache = "reuse"`) against recomputing it
//! for every micro-batch: where the prefix is frozen (expert scope) the two are the same computation, so every
//! algorithm's metrics (losses, ratio statistics, KL, clip fractions, the critic's loss) and the trained
//! weights after the update must be equal to the bit — on tiny π0 and π0.5, with micro-batches that mix
//! samples of different rollout calls in a shuffled order, over two epochs.

use super::algorithms::small;
use super::common::*;
use robofft_policy::loaded_policy::LoadedPolicy;
use robofft_rl::builtin::arena_config;
use robofft_rl::config::{CacheDtype, PrefixCacheMode, TrainScope};
use robofft_rl::trainer::Trainer;

/// Metrics that are timings or the reuse flag itself (everything else must match exactly).
fn compared(k: &str) -> bool {
    !k.starts_with("time/") && k != robofft_rl::metrics::PREFIX_REUSED
}

#[test]
fn reusing_the_rollout_prefix_equals_recomputing_it() -> R<()> {
    for model_cfg in [Pi0Config::tiny(), Pi0Config::tiny_pi05()] {
        for preset in ["robofft", "pi_rl_flow_sde", "pi_rl_flow_noise", "fpo", "drwr"] {
            let mut results = Vec::new();
            for mode in [PrefixCacheMode::Recompute, PrefixCacheMode::Reuse] {
                let mut rl = small(preset);
                // Micro-batches of 3 out of 4-env rollout calls: rows of several calls, in shuffled order.
                (rl.ppo.update_epochs, rl.ppo.minibatch_size, rl.ppo.micro_batch_size) = (2, 6, 3);
                rl.update.prefix_cache = mode;
                let start = LoadedPolicy::random(model_cfg.clone(), 3, None, &dev())?;
                let mut env = Arena::new(arena_config(&model_cfg), rl.rollout.num_envs);
                let mut trainer = Trainer::new(rl.checked()?, &model_cfg, start.params.clone(), &dev())?;
                let m = trainer.iterate(&start.io, &mut env)?;
                let reused = m[robofft_rl::metrics::PREFIX_REUSED];
                assert_eq!(reused, f64::from(mode == PrefixCacheMode::Reuse), "{preset}: prefix_reused = {reused} under {mode:?}");
                results.push((m, trainer.params.snapshot()?.into_tensors()));
            }
            let what = format!("{preset} on {}", model_cfg.variant_name());
            let ((m0, p0), (m1, p1)) = (&results[0], &results[1]);
            let keys: Vec<&String> = m0.keys().filter(|k| compared(k)).collect();
            assert!(keys.iter().any(|k| k.contains("loss")), "{what}: no loss among the metrics {keys:?}");
            for k in keys {
                assert_eq!(m0[k].to_bits(), m1.get(k).copied().unwrap_or(f64::NAN).to_bits(), "{what}: {k} = {} recomputed, {:?} reused", m0[k], m1.get(k));
            }
            for (name, t) in p0 {
                let (a, b) = (t.flatten_all()?.to_vec1::<f32>()?, p1[name].flatten_all()?.to_vec1::<f32>()?);
                assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "{what}: {name} differs after the update");
            }
        }
    }
    Ok(())
}

/// `auto` reuses in expert scope and recomputes where the prefix trains (full scope), saying why; `reuse`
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
    let auto = trainer_with(&|_| {})?.prefix_plan();
    assert!(auto.keep.is_some() && auto.why.starts_with("reused"), "auto in expert scope: {}", auto.why);
    let full = trainer_with(&|rl| rl.train_scope = TrainScope::Full)?.prefix_plan();
    assert!(full.keep.is_none() && full.why.contains("trains the prefix"), "auto in full scope: {}", full.why);
    let mut rl = small("robofft");
    (rl.train_scope, rl.update.prefix_cache) = (TrainScope::Full, PrefixCacheMode::Reuse);
    let err = rl.checked().err().map(|e| e.to_string()).unwrap_or_default();
    assert!(err.contains("rl.update.prefix_cache = \"reuse\"") && err.contains("full"), "reuse in full scope: {err}");
    let f32_bytes = auto.row_bytes;
    let bf16 = trainer_with(&|rl| rl.update.prefix_cache_dtype = CacheDtype::Bf16)?.prefix_plan();
    assert_eq!(2 * bf16.row_bytes, f32_bytes, "bf16 rows take half the bytes");
    // A budget below one sample's row: the rollout lets the rows go and the update recomputes.
    let mut rl = small("robofft");
    rl.update.prefix_cache_budget = 1e-12;
    let mut trainer = Trainer::new(rl.checked()?, &model_cfg, start.params.clone(), &dev())?;
    let mut env = Arena::new(arena_config(&model_cfg), 4);
    let rollout = trainer.collect(&start.io, &mut env)?;
    assert!(rollout.samples.iter().all(|s| s.prefix.is_none()), "over the budget no sample keeps its prefix");
    assert_eq!(rollout.metrics[robofft_rl::metrics::PREFIX_REUSED], 0.0);
    Ok(())
}
