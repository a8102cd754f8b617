use super::common::*;
use robofft_policy::loaded_policy::LoadedPolicy;

/// The rows a rollout keeps, stacked in any order and grouping (a micro-batch), equal bit for bit what
/// pre-processing those observations together gives (π0 and π0.5's tokenised state alike).
#[test]
fn model_input_rows_stack_to_the_pre_processed_observation() -> R<()> {
    use robofft_rl::inputs::ModelInput;
    for cfg in [Pi0Config::tiny(), Pi0Config::tiny_pi05()] {
        let io = LoadedPolicy::random(cfg.clone(), 1, None, &dev())?.io;
        let mut env = Arena::new(robofft_rl::builtin::arena_config(&cfg), 5);
        let env_obs = env.reset_batch(&(0..5).map(|i| (i, 40 + i as u64)).collect::<Vec<_>>())?;
        let rows = ModelInput::rows(&io.observation(&env_obs.iter().collect::<Vec<_>>(), &dev())?)?;
        let pick = [3usize, 0, 4];
        let want = io.observation(&pick.iter().map(|&i| &env_obs[i]).collect::<Vec<_>>(), &dev())?;
        let got = ModelInput::stack(&pick.iter().map(|&i| &rows[i]).collect::<Vec<_>>(), &dev())?;
        let same = |a: &Tensor, b: &Tensor| -> R<bool> { Ok(a.dims() == b.dims() && a.flatten_all()?.to_vec1::<f32>()? == b.flatten_all()?.to_vec1::<f32>()?) };
        assert!(same(&got.images, &want.images)? && same(&got.state, &want.state)?);
        assert_eq!(got.tokens.to_vec2::<u32>()?, want.tokens.to_vec2::<u32>()?);
        assert_eq!((got.image_masks, got.token_masks), (want.image_masks, want.token_masks));
    }
    Ok(())
}
