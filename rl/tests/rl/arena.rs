use super::common::*;

#[test]
fn arena_rewards_success_and_truncates() -> R<()> {
    let cfg = ArenaConfig::default();
    let mut env = Arena::new(cfg.clone(), 2);
    let o = env.reset(0, 5)?;
    assert_eq!(o.images.len(), 3);
    assert_eq!(o.image_masks, vec![true, false, false]);
    let ep = ArenaEpisode::sample(5);
    assert_eq!(o.prompt, ep.prompt());
    assert!(o.prompt.starts_with("reach the ") && o.prompt.ends_with(" target"));
    // The named target's colour is drawn at its position.
    let (colour, pos) = ep.targets[ep.goal];
    let px = |v: f32| ((v + 1.0) * 0.5 * 55.0).round() as usize;
    let i = (px(pos[1]) * 56 + px(pos[0])) * 3;
    assert_eq!(&o.images[0].data[i..i + 3], &robofft_env::arena::COLOURS[colour].1);
    // Heading straight for the goal succeeds, with reward 1 and termination.
    env.reset(1, 6)?;
    let goal = env.episodes[1].goal_position();
    let mut done = None;
    for t in 0..cfg.max_steps {
        let a = env.episodes[1].agent;
        let act = vec![(goal[0] - a[0]).clamp(-0.15, 0.15), (goal[1] - a[1]).clamp(-0.15, 0.15)];
        let (_, out) = env.step(&[1], &[act])?.remove(0);
        if out.done() {
            done = Some((t, out));
            break;
        }
    }
    let (t, out) = done.expect("reaches the goal");
    assert!(out.success && out.terminated && !out.truncated && out.reward == 1.0 && t < 10);
    // Standing still truncates at max_steps without reward.
    let mut last = None;
    for _ in 0..cfg.max_steps {
        last = Some(env.step(&[0], &[vec![0.0, 0.0]])?.remove(0).1);
    }
    let out = last.unwrap();
    assert!(out.truncated && !out.terminated && out.reward == 0.0);
    assert!(env.step(&[0], &[vec![0.0, 0.0]]).is_err(), "stepping a finished episode is an error");
    // The demonstrator is imperfect by design: its hesitant episodes (p = 0.5) mostly time out.
    let demo = Demonstrator::default();
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let mut wins = 0;
    for e in 0..300u64 {
        let mut a = Arena::new(cfg.clone(), 1);
        a.reset(0, 10_000 + e)?;
        let plan = demo.plan(&a.episodes[0], cfg.max_step, &mut rng);
        for t in 0..cfg.max_steps {
            let act = demo.act(a.episodes[0].agent, &plan, t, &mut rng);
            let o = a.apply(0, &act);
            if o.done() {
                wins += o.success as usize;
                break;
            }
        }
    }
    let rate = wins as f64 / 300.0;
    assert!((0.4..0.7).contains(&rate), "demonstrator success {rate}: full-speed episodes succeed, hesitant ones mostly time out");
    Ok(())
}
