//! The built-in task: a 2-D arena rendered as a small RGB image, with three coloured targets in three of
//! four corner slots and an instruction naming one of them ("reach the red target"). The agent (a white
//! dot) starts near the centre; state = its position; actions = 2-D displacements (clipped per step),
//! executed in chunks; reward +1 when it first comes within reach of the *named* target.
//! Vision and language both matter: colours and slots are reshuffled every episode.
//!
//! It runs in microseconds per step, so learning can be shown in CI where real LIBERO (≈4 steps/s) cannot.
//!
//! The state-only variant (`ArenaObservation::State`, for state-input policies) plays the same episodes but
//! observes no image: its state lists the agent, each target's position and colour, and which of the three
//! listed targets the instruction names (a one-hot over them).

use crate::{EnvObservation, StepOutcome, VecEnv};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};
use robofft_model::preprocess::RgbImage;

pub const COLOURS: [(&str, [u8; 3]); 4] = [("red", [230, 40, 40]), ("green", [40, 200, 60]), ("blue", [50, 90, 240]), ("yellow", [235, 220, 40])];
pub const SLOTS: [[f32; 2]; 4] = [[-0.6, -0.6], [0.6, -0.6], [-0.6, 0.6], [0.6, 0.6]];

#[derive(Debug, Clone)]
pub struct ArenaConfig {
    pub image_size: usize,
    /// Camera slots of the model; only the first is real (the arena has one camera).
    pub num_cameras: usize,
    pub max_steps: usize,
    /// Largest displacement per step along each axis.
    pub max_step: f32,
    pub reach_radius: f32,
    pub observation: ArenaObservation,
}

/// What an arena observation holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ArenaObservation {
    /// The rendered image, the instruction as a prompt, the agent's position as the state.
    #[default]
    Image,
    /// No image: the state is [`STATE_DIM`] numbers (agent position; per target its position and a one-hot
    /// of its colour; a one-hot over the three targets of the one the instruction names). The prompt is
    /// still given, for records. The instruction names a target, not a colour: with the colour as a one-hot
    /// the MLP flow policy has to learn to match colour to target, which behaviour cloning did in 10 000 steps
    /// (96.5 % from full-speed demonstrations) but RoboFFT then lifted only 65 → 70–75 % in 60–80 iterations
    /// (lr, α, N_mc, KL varied), against 69 → 91.5 % with this encoding (seed 0, `rl/tests/learning.rs`).
    State,
}

/// Width of the state-only variant's state: agent (2) + 3 targets × (position 2 + colour one-hot 4) +
/// the named target as a one-hot over the 3.
pub const STATE_DIM: usize = 2 + 3 * (2 + COLOURS.len()) + 3;

impl Default for ArenaConfig {
    fn default() -> Self {
        Self { image_size: 56, num_cameras: 3, max_steps: 15, max_step: 0.15, reach_radius: 0.2, observation: ArenaObservation::Image }
    }
}

#[derive(Debug, Clone)]
pub struct ArenaEpisode {
    pub targets: Vec<(usize, [f32; 2])>, // (colour index, position)
    pub goal: usize,                     // index into targets
    pub agent: [f32; 2],
    pub steps: usize,
    pub done: bool,
}

impl ArenaEpisode {
    pub fn sample(episode: u64) -> Self {
        let mut rng = rand::rngs::StdRng::seed_from_u64(episode.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xA5A5);
        let mut colours = [0usize, 1, 2, 3];
        colours.shuffle(&mut rng);
        let mut slots = [0usize, 1, 2, 3];
        slots.shuffle(&mut rng);
        let targets = (0..3).map(|i| (colours[i], SLOTS[slots[i]])).collect();
        let goal = rng.random_range(0..3);
        let agent = [rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3)];
        Self { targets, goal, agent, steps: 0, done: false }
    }

    pub fn goal_position(&self) -> [f32; 2] {
        self.targets[self.goal].1
    }

    pub fn prompt(&self) -> String {
        format!("reach the {} target", COLOURS[self.targets[self.goal].0].0)
    }

    /// The state-only variant's state ([`ArenaObservation::State`]).
    pub fn full_state(&self) -> Vec<f32> {
        let one_hot = |c: usize| (0..COLOURS.len()).map(move |i| (i == c) as u8 as f32);
        let mut s = Vec::with_capacity(STATE_DIM);
        s.extend(self.agent);
        for &(colour, pos) in &self.targets {
            s.extend(pos);
            s.extend(one_hot(colour));
        }
        s.extend((0..self.targets.len()).map(|k| (k == self.goal) as u8 as f32));
        s
    }
}

pub struct Arena {
    pub cfg: ArenaConfig,
    pub episodes: Vec<ArenaEpisode>,
}

fn to_px(v: f32, size: usize) -> f32 {
    (v + 1.0) * 0.5 * (size as f32 - 1.0)
}

impl Arena {
    pub fn new(cfg: ArenaConfig, num_envs: usize) -> Self {
        Self { episodes: (0..num_envs).map(|i| ArenaEpisode::sample(i as u64)).collect(), cfg }
    }

    pub fn render(&self, ep: &ArenaEpisode) -> RgbImage {
        let s = self.cfg.image_size;
        let mut data = vec![0u8; s * s * 3];
        for px in data.chunks_exact_mut(3) {
            px.copy_from_slice(&[40, 40, 48]);
        }
        let mut disc = |c: [f32; 2], r: f32, col: [u8; 3]| {
            let (cx, cy) = (to_px(c[0], s), to_px(c[1], s));
            for y in 0..s {
                for x in 0..s {
                    let (dx, dy) = (x as f32 - cx, y as f32 - cy);
                    if dx * dx + dy * dy <= r * r {
                        data[(y * s + x) * 3..(y * s + x) * 3 + 3].copy_from_slice(&col);
                    }
                }
            }
        };
        let target_r = s as f32 * 0.09;
        for &(colour, pos) in &ep.targets {
            disc(pos, target_r, COLOURS[colour].1);
        }
        disc(ep.agent, s as f32 * 0.05, [255, 255, 255]);
        RgbImage { height: s, width: s, data }
    }

    pub fn observe(&self, i: usize) -> EnvObservation {
        let ep = &self.episodes[i];
        if self.cfg.observation == ArenaObservation::State {
            return EnvObservation { images: vec![], image_masks: vec![], prompt: ep.prompt(), state: ep.full_state() };
        }
        let s = self.cfg.image_size;
        let blank = RgbImage { height: s, width: s, data: vec![0; s * s * 3] };
        let mut images = vec![self.render(ep)];
        images.extend((1..self.cfg.num_cameras).map(|_| blank.clone()));
        EnvObservation { images, image_masks: (0..self.cfg.num_cameras).map(|c| c == 0).collect(), prompt: ep.prompt(), state: ep.agent.to_vec() }
    }

    /// Applies one displacement to episode `i`.
    pub fn apply(&mut self, i: usize, action: &[f32]) -> StepOutcome {
        let max = self.cfg.max_step;
        let ep = &mut self.episodes[i];
        for (d, a) in ep.agent.iter_mut().zip(action) {
            let a = if a.is_finite() { a.clamp(-max, max) } else { 0.0 };
            *d = (*d + a).clamp(-1.0, 1.0);
        }
        ep.steps += 1;
        let g = ep.goal_position();
        let dist = ((ep.agent[0] - g[0]).powi(2) + (ep.agent[1] - g[1]).powi(2)).sqrt();
        let success = dist <= self.cfg.reach_radius;
        let truncated = !success && ep.steps >= self.cfg.max_steps;
        ep.done = success || truncated;
        StepOutcome { reward: success as u8 as f32, success, terminated: success, truncated, infra_failure: false }
    }
}

impl VecEnv for Arena {
    fn num_envs(&self) -> usize {
        self.episodes.len()
    }
    fn action_dim(&self) -> usize {
        2
    }
    fn max_steps(&self) -> usize {
        self.cfg.max_steps
    }
    fn reset(&mut self, i: usize, episode: u64) -> anyhow::Result<EnvObservation> {
        self.episodes[i] = ArenaEpisode::sample(episode);
        Ok(self.observe(i))
    }
    fn step(&mut self, active: &[usize], actions: &[Vec<f32>]) -> anyhow::Result<Vec<(EnvObservation, StepOutcome)>> {
        anyhow::ensure!(active.len() == actions.len(), "{} envs but {} actions", active.len(), actions.len());
        let mut out = Vec::with_capacity(active.len());
        for (&i, a) in active.iter().zip(actions) {
            anyhow::ensure!(!self.episodes[i].done, "env {i} stepped after its episode ended");
            let o = self.apply(i, a);
            out.push((self.observe(i), o));
        }
        Ok(out)
    }
}

/// A scripted but imperfect demonstrator: it always heads for the named target (so behaviour cloning can
/// learn the grounding), with Gaussian noise, but in a `p_hesitant` fraction of its episodes it moves at
/// `hesitant_speed` instead of the arena's full speed, and those episodes mostly run out of time.
#[derive(Debug, Clone)]
pub struct Demonstrator {
    pub p_hesitant: f64,
    pub hesitant_speed: f32,
    /// When > 0, a hesitant episode instead waits this many steps in place (noise only) and then moves at
    /// full speed: every demonstration still shows the right direction at full speed.
    pub hesitant_wait: usize,
    pub noise: f32,
    pub gain: f32,
}

impl Default for Demonstrator {
    fn default() -> Self {
        Self { p_hesitant: 0.5, hesitant_speed: 0.03, hesitant_wait: 0, noise: 0.03, gain: 0.5 }
    }
}

/// The demonstrator's plan for one episode.
pub struct DemoPlan {
    pub target: [f32; 2],
    /// Largest displacement per step this episode.
    pub speed: f32,
    /// Steps spent waiting before moving.
    pub wait: usize,
}

impl Demonstrator {
    pub fn plan(&self, ep: &ArenaEpisode, max_step: f32, rng: &mut impl Rng) -> DemoPlan {
        let hesitant = rng.random_bool(self.p_hesitant);
        let (speed, wait) = match (hesitant, self.hesitant_wait) {
            (false, _) => (max_step, 0),
            (true, 0) => (self.hesitant_speed, 0),
            (true, w) => (max_step, w),
        };
        DemoPlan { target: ep.goal_position(), speed, wait }
    }

    /// The action at step `t` of the episode.
    pub fn act(&self, agent: [f32; 2], plan: &DemoPlan, t: usize, rng: &mut impl Rng) -> Vec<f32> {
        let n = Normal::new(0.0f32, self.noise).expect("valid noise");
        let speed = if t < plan.wait { 0.0 } else { plan.speed };
        (0..2).map(|d| ((plan.target[d] - agent[d]) * self.gain).clamp(-speed, speed) + n.sample(rng)).collect()
    }
}
