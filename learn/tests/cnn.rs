//! The image pipeline's learners: SAC with a CNN learns to act on what its frames show, through
//! the Trainer, the frame-once replay memory and a saved policy file; DCAC updates on image
//! windows move its critics' convolutions.

use std::collections::BTreeMap;
use std::sync::Mutex;
use std::sync::atomic::AtomicBool;

use env::{ActionSpace, Env, EnvError, ImageShape, Info, Observation, ObservationSpace, Step};
use learn::{
    Algorithm, LearnerConfig, ReplayMemory, TrainConfig, Trainer, Transition, build_learner,
    evaluate, run_folder::POLICY_FILE,
};
use policy::{CnnShape, InputShape, PolicyFile};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::Device;

/// libtorch's random generator is one per process: the tests take turns.
static TORCH_RNG: Mutex<()> = Mutex::new(());

const SIDE: usize = 32;
const DEPTH: usize = 2;
const LENGTH: usize = 10;

/// Each step shows a new frame, its left or right half bright; the reward is the action times
/// +1 when the right half is bright, −1 when the left is. Nothing but the pixels says which:
/// the one float is always 0. The best return is `LENGTH`, a blind policy's 0.
struct BrightSide {
    rng: ChaCha8Rng,
    stack: Vec<u8>,
    right_is_bright: bool,
    steps: usize,
}

impl BrightSide {
    fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed),
            stack: Vec::new(),
            right_is_bright: false,
            steps: 0,
        }
    }

    /// Draws the next side and its frame, with a little noise so that no two frames match.
    fn new_frame(&mut self) -> Vec<u8> {
        self.right_is_bright = self.rng.random();
        (0..SIDE * SIDE)
            .map(|pixel| {
                let right = pixel % SIDE >= SIDE / 2;
                let noise = self.rng.random_range(0..16);
                if right == self.right_is_bright {
                    220 + noise
                } else {
                    20 + noise
                }
            })
            .collect()
    }

    fn observation(&self) -> Observation {
        Observation {
            floats: vec![0.0],
            images: Some(self.stack.clone()),
        }
    }
}

impl Env for BrightSide {
    fn observation_space(&self) -> ObservationSpace {
        ObservationSpace::floats(&[("constant", 1)]).with_images(ImageShape {
            depth: DEPTH,
            side: SIDE,
        })
    }

    fn action_space(&self) -> ActionSpace {
        ActionSpace { dim: 1 }
    }

    fn reset(&mut self, seed: Option<u64>) -> Result<(Observation, Info), EnvError> {
        if let Some(seed) = seed {
            self.rng = ChaCha8Rng::seed_from_u64(seed);
        }
        self.stack = self.new_frame().repeat(DEPTH);
        self.steps = 0;
        Ok((self.observation(), Info::default()))
    }

    fn step(&mut self, action: &[f32]) -> Result<Step, EnvError> {
        let sign = if self.right_is_bright { 1.0 } else { -1.0 };
        let reward = sign * f64::from(action[0]);
        let frame = self.new_frame();
        self.stack.drain(..SIDE * SIDE);
        self.stack.extend(frame);
        self.steps += 1;
        Ok(Step {
            observation: self.observation(),
            reward,
            terminated: false,
            truncated: self.steps == LENGTH,
            info: Info::default(),
        })
    }
}

fn small_cnn(algorithm: Algorithm) -> LearnerConfig {
    LearnerConfig {
        algorithm,
        // One time scale: the frames' signal is learned within the test's few updates.
        learning_rate: 1e-3,
        actor_learning_rate: Some(1e-3),
        hidden: vec![32],
        cnn: CnnShape {
            channels: vec![8, 16, 16],
            kernels: vec![4, 4, 4],
        },
        batch_size: 64,
        ..LearnerConfig::default()
    }
}

#[test]
fn sac_with_a_cnn_learns_to_act_on_what_the_frames_show() {
    let _turn = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    tch::manual_seed(3);
    let env = BrightSide::new(1);
    let learner = build_learner(
        &env.observation_space(),
        1,
        small_cnn(Algorithm::Sac),
        Device::Cpu,
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let config = TrainConfig {
        steps: 1_500,
        start_steps: 300,
        eval_every: 500,
        eval_episodes: 5,
        final_eval_episodes: 0,
        checkpoint_every: 1_000_000,
        ..TrainConfig::default()
    };
    let mut trainer = Trainer::new(
        env,
        BrightSide::new(2),
        learner,
        config,
        1,
        dir.path(),
        BTreeMap::new(),
    )
    .unwrap();
    trainer.run(&AtomicBool::new(false), |_| {}).unwrap();
    // 1,500 steps in 150 episodes: 1,650 frames, where stacks of x and x′ would take 6,000.
    let frames = trainer.memory().frames_held().unwrap();
    assert_eq!(frames, 1_500 + 150, "one frame a step and one a reset");

    let policy = PolicyFile::read(&dir.path().join(POLICY_FILE))
        .unwrap()
        .policy;
    let mut evaluation = BrightSide::new(99);
    let mean: f64 = (0..10)
        .map(|k| {
            evaluate(&mut evaluation, |o| policy.act(o), Some(1_000 + k))
                .unwrap()
                .report
                .episode_return
        })
        .sum::<f64>()
        / 10.0;
    eprintln!("bright side: mean evaluation return {mean:.2} of {LENGTH}");
    assert!(mean >= 8.0, "mean evaluation return {mean:.2} (blind: 0)");
}

#[test]
fn dcac_updates_on_image_windows_train_the_critics_convolutions() {
    let _turn = TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner());
    tch::manual_seed(4);
    let space = BrightSide::new(0)
        .observation_space()
        .and("actions", 2)
        .and("omega", 2);
    let mut learner = build_learner(&space, 1, small_cnn(Algorithm::Dcac), Device::Cpu).unwrap();
    let mut memory = ReplayMemory::new(200, InputShape::from(&space), 1);
    let mut env = BrightSide::new(5);
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let with_buffer = |o: Observation| Observation {
        floats: [o.floats, vec![0.5, -0.5, 1.0, 0.0]].concat(),
        images: o.images,
    };
    let mut observation = with_buffer(env.reset(Some(0)).unwrap().0);
    for _ in 0..100 {
        let action = [rng.random_range(-1.0..1.0)];
        let step = env.step(&action).unwrap();
        let next = with_buffer(step.observation);
        memory.push(&Transition {
            observation: &observation,
            action: &action,
            reward: step.reward,
            next_observation: &next,
            terminal: false,
            end: step.truncated,
            delays: Some(env::Delays {
                omega: 0,
                alpha: 1,
                kappa: 0,
            }),
        });
        observation = if step.truncated {
            with_buffer(env.reset(None).unwrap().0)
        } else {
            next
        };
    }
    let conv = |state: &[(String, tch::Tensor)]| {
        state
            .iter()
            .find(|(name, _)| name == "critic.critic.q1.encoder.conv0.weight")
            .map(|(_, t)| t.copy())
            .expect("the first critic's first convolution")
    };
    let before = conv(&learner.state());
    let report = learner.update(&memory, &mut rng);
    assert!(report.critic_loss.is_finite() && report.actor_loss.is_finite());
    let after = conv(&learner.state());
    assert!(
        (after - before).abs().max().double_value(&[]) > 0.0,
        "an update moves the convolution"
    );
}
