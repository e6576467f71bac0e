//! Closed-loop planning in the synthetic world (docs/planning.md §4): the simulator of
//! `data::synth` (scene, step, render) driven by plan → act, with the evaluation protocol of
//! the public code (C-JEPA's `src/plan/run.py` over stable-worldmodel's
//! `World.evaluate_from_dataset`, docs/cjepa.md §5) as the default.
//!
//! **Protocol `dataset`** (default): episode e of seed S is drawn from a held-out expert demo
//! ([`dataset_episode`]): a demo of task `e mod tasks` simulated as `synth` simulates one, but
//! from ChaCha8 streams that `synth` never uses (it draws every demo from stream 0; these are
//! [`HELD_OUT_STREAM`] + attempt), so no episode's demo can be a training demo; a seeded start
//! step s with at least `goal_offset` steps after it; the simulator set to the demo's scene at
//! s; the goal = the demo's scene and frame at s + `goal_offset`. A draw whose task object
//! already lies within the tolerance of its goal position is drawn again (a fresh demo and
//! start), and the redraws are counted. Success = the task's object within `tolerance` of the
//! goal scene's position at any step of the budget.
//!
//! **Protocol `expert-final`**: the earlier set-up, kept for the Python package's environment
//! ([`episode_setup`]): the scene as `synth` draws a demo's start, the goal the scripted expert
//! reaches in `demo_steps` steps; episodes solved at the start are counted, not redrawn.
//!
//! Rows of the report (the ladder): the expert (the demo's own actions from s, or the scripted
//! expert), seeded random actions, **rung (a)** CEM rolling copies of the simulator itself and
//! scoring the task object's distance to its goal (no network), and **rung (c)** one row per
//! world-model checkpoint: the frames encoded as `extract` encodes a demo (one slot-attention
//! scan from seeded initial slots), the goal encoded once with slot attention initialised from
//! the current slots (C-JEPA's `prev_slot`), CEM on the public slot cost. The first `receding`
//! blocks of each plan are executed in raw units (the manifest's statistics).

use std::path::{Path, PathBuf};

use crate::error::{bail, ensure, Context, Result};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde_json::{json, Value};

pub use super::ladder::{wilson, ClosedLoopOutput, Outcome, CLOSER_BY};
use super::ladder::{write_report, ReportHead, RowOutcomes};
use super::{cem_bounded, shift_warm_start, CemOptions, CostOptions, Goal, PlanCost, PlanHistory};
use crate::data::preprocess::preprocess_rgb;
use crate::data::slots::{Manifest, Stats};
use crate::data::synth::{self, Scene};
use crate::eval::windows::{load_checkpoints, Checkpoint};
use crate::io::{sha256_file, write_bytes_atomic};
use crate::models::ops::Precision;
use crate::models::videosaur::VideoSaur;
use crate::util::seeded_normal;

/// How episodes are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Protocol {
    /// The public evaluate-from-dataset protocol on held-out demos (the default).
    Dataset,
    /// The start of a `synth` demo, the goal the scripted expert's final frame.
    ExpertFinal,
}

impl crate::util::Choice for Protocol {
    const CHOICES: &'static [(&'static str, Self)] = &[
        ("dataset", Self::Dataset),
        ("expert-final", Self::ExpertFinal),
    ];
}

/// The inputs and settings of closed-loop planning in the synthetic world (`ljepa plan
/// closed-loop`; docs/planning.md §4).
#[derive(Debug, Clone)]
pub struct ClosedLoopOptions {
    /// How episodes are drawn: from held-out demos (`dataset`, the public protocol) or from a
    /// demo's final frame (`expert-final`).
    pub protocol: Protocol,
    /// The slot encoder; needed when a predictor is given.
    pub encoder: Option<PathBuf>,
    /// World-model checkpoints (rung c), none for the simulator's rungs and baselines alone.
    pub predictors: Vec<PathBuf>,
    /// The slots folder the predictors were trained on: action and proprio statistics, and the
    /// action block (its frameskip).
    pub slots: PathBuf,
    /// Episodes per seed.
    pub episodes: usize,
    /// The evaluation seeds (public: 0, 1, 2); each draws its own episodes.
    pub seeds: Vec<u64>,
    /// Tasks drawn from (`synth`'s task indices 0..tasks).
    pub tasks: usize,
    /// `dataset`: steps from the start state to the goal state in the demo (public: 25).
    pub goal_offset: usize,
    /// `dataset`: the held-out demos' length range (steps), as `synth --min-steps/--max-steps`.
    pub demo_min_steps: usize,
    /// `dataset`: the held-out demos' longest length (steps), as `synth --max-steps`.
    pub demo_max_steps: usize,
    /// `expert-final`: steps of the expert demo whose final frame is the goal.
    pub demo_steps: usize,
    /// Environment steps per episode (public `eval_budget`: 50).
    pub budget: usize,
    /// Success radius (m) around the goal position of the task's object.
    pub tolerance: f64,
    /// Rendered image side (the synth data's: 128).
    pub image_size: usize,
    /// Blocks executed per plan (public: the horizon).
    pub receding: usize,
    /// The world model's CEM (its `width` is set from the model).
    pub cem: CemOptions,
    /// Rung (a): CEM on the simulator with the true-state cost (None: not run).
    pub true_state: Option<CemOptions>,
    /// Rung (b): CEM on the simulator, its rendered futures encoded and scored with the slot
    /// cost (None: not run; it needs the encoder).
    pub slot_sim: Option<CemOptions>,
    /// Sample and clip within the action space [−1, 1] in normalised units.
    pub action_bounds: bool,
    /// One action per block, repeated for the block's steps (7 values per block).
    pub block_action: bool,
    /// Per-term weights of the slot cost (object slots, the gripper's slot); the gripper's
    /// slot is the goal slot whose decoder mask holds the most of the patch under the goal
    /// scene's gripper. None: every slot weighs 1 (the public cost).
    pub slot_weights: Option<SlotWeights>,
    /// The world model's planning cost (the public one by default).
    pub cost: CostOptions,
    /// Bootstrap resamples of each 95 % interval.
    pub bootstrap: usize,
    /// Candidates per predictor call (speed only).
    pub batch: usize,
    /// Output folder: `closed_loop.json`, `closed_loop.md`, `closed_loop_episode.png` and the
    /// episode log a rerun resumes from.
    pub out: PathBuf,
    /// Show a progress bar.
    pub progress: bool,
    /// The episode (index over all seeds) drawn as closed_loop_episode.png.
    pub strip_episode: usize,
    /// Precision of the matrix products of the encoder and the predictors (the cost, CEM and
    /// the simulator stay f32).
    pub dtype: Precision,
}

/// The slot term's weights: the object slots' and the gripper's slot's.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SlotWeights {
    /// Weight of every object slot's matched term.
    pub object: f64,
    /// Weight of the gripper's slot's matched term.
    pub gripper: f64,
}

/// Refuses settings closed-loop planning cannot run with; messages name the flags.
pub fn check_options(o: &ClosedLoopOptions) -> Result<()> {
    if let Some(w) = o.slot_weights {
        ensure!(
            [w.object, w.gripper]
                .iter()
                .all(|x| x.is_finite() && *x >= 0.0),
            "--object-weight and --gripper-weight must be finite and non-negative"
        );
        ensure!(
            o.cost.distance != super::Distance::L1Pooled,
            "--object-weight / --gripper-weight weigh matched slot pairs; --distance l1-pooled pools the slots (use l1-matched)"
        );
    }
    ensure!(
        !o.predictors.is_empty() || o.true_state.is_some() || o.slot_sim.is_some(),
        "nothing to plan with: give a --predictor, or leave out --no-true-state"
    );
    ensure!(
        o.predictors.is_empty() || o.encoder.is_some(),
        "--predictor needs --encoder (the frames are encoded into slots)"
    );
    ensure!(o.episodes >= 1, "--episodes must be at least 1");
    ensure!(!o.seeds.is_empty(), "--seeds: give at least one seed");
    let mut seen = o.seeds.clone();
    seen.sort_unstable();
    seen.dedup();
    ensure!(
        seen.len() == o.seeds.len(),
        "--seeds {:?} repeats a seed (its episodes would count twice)",
        o.seeds
    );
    ensure!(o.tasks >= 1, "--tasks must be at least 1");
    ensure!(o.budget >= 1, "--eval-budget must be at least 1");
    match o.protocol {
        Protocol::Dataset => {
            ensure!(o.goal_offset >= 1, "--goal-offset must be at least 1");
            ensure!(
                o.demo_min_steps >= 1 && o.demo_max_steps >= o.demo_min_steps,
                "need 1 <= --demo-min-steps <= --demo-max-steps"
            );
            ensure!(
                o.goal_offset <= o.demo_max_steps,
                "--goal-offset {} is longer than every held-out demo (--demo-max-steps {}): no start step has a goal that far ahead",
                o.goal_offset,
                o.demo_max_steps
            );
        }
        Protocol::ExpertFinal => {
            ensure!(o.demo_steps >= 1, "--demo-steps must be at least 1")
        }
    }
    ensure!(
        o.tolerance.is_finite() && o.tolerance > 0.0,
        "--tolerance must be positive"
    );
    ensure!(
        (synth::MIN_IMAGE_SIZE..=synth::MAX_IMAGE_SIZE).contains(&o.image_size),
        "--image-size must be in {}..={}",
        synth::MIN_IMAGE_SIZE,
        synth::MAX_IMAGE_SIZE
    );
    ensure!(
        (1..=o.cem.horizon).contains(&o.receding),
        "--receding must be in 1..={} (the horizon)",
        o.cem.horizon
    );
    ensure!(o.bootstrap >= 1, "--bootstrap must be at least 1");
    ensure!(o.batch >= 1, "--batch must be at least 1");
    ensure!(
        o.strip_episode < o.episodes * o.seeds.len(),
        "--strip-episode {} is not below the {} episodes (--episodes × seeds)",
        o.strip_episode,
        o.episodes * o.seeds.len()
    );
    if let Some(t) = &o.true_state {
        ensure!(
            t.horizon == o.cem.horizon,
            "the true-state CEM plans the same horizon"
        );
    }
    if let Some(t) = &o.slot_sim {
        ensure!(
            o.encoder.is_some(),
            "--slot-sim needs --encoder (the simulator's futures are encoded into slots)"
        );
        ensure!(
            t.horizon == o.cem.horizon,
            "the slot-sim CEM plans the same horizon"
        );
        CemOptions {
            width: 1,
            ..t.clone()
        }
        .check()
        .context(
            "the slot-sim CEM (--slot-sim-samples, --slot-sim-iterations, --slot-sim-elites)",
        )?;
        CemOptions {
            width: 1,
            ..t.clone()
        }
        .check()
        .context("the true-state CEM (--sim-samples, --sim-iterations, --sim-elites)")?;
    }
    CemOptions {
        width: 1,
        ..o.cem.clone()
    }
    .check()
}

/// One episode's start, expert and goal: what `plan closed-loop` draws for episode `e` of a
/// seed ([`episode_setup`]), and what the Python package's gymnasium environment resets to.
#[derive(Debug, Clone)]
pub struct EpisodeSetup {
    /// `synth`'s task index.
    pub task: usize,
    /// The initial scene.
    pub scene: Scene,
    /// The object the task pushes.
    pub target: usize,
    /// Where the expert's demo left it: the goal state.
    pub goal_pos: [f64; 2],
    /// The demo's final frame (upright, `image_size` square).
    pub goal_image: Vec<u8>,
    /// The goal scene's raw proprio as the demo files record it: ee_pos(3) | ee_ori axis-angle(3) |
    /// gripper_states(2).
    pub goal_proprio: [f64; 8],
    /// The demo's scene after each of its steps (0 = the start), when asked for (`keep_demo`).
    pub demo: Vec<Scene>,
}

fn episode_rng(seed: u64, e: usize, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(
        seed.wrapping_add(e as u64)
            .wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    r.set_stream(stream);
    r
}

/// Episode `e` of `seed`: task `e mod tasks`, its initial scene as `synth` draws a demo's, and
/// the goal the scripted expert reaches in `demo_steps` steps (`keep_demo`: with every scene
/// of that demo).
pub fn episode_setup(
    seed: u64,
    e: usize,
    tasks: usize,
    demo_steps: usize,
    image_size: usize,
    keep_demo: bool,
) -> EpisodeSetup {
    let task = e % tasks.max(1);
    let mut rng = episode_rng(seed, e, 0);
    let (scene, mut expert) = synth::task_setup(task, &mut rng);
    let mut g = scene.clone();
    let mut demo = vec![];
    for _ in 0..demo_steps {
        if keep_demo {
            demo.push(g.clone());
        }
        let a = expert.act(&g, &mut rng);
        g.step(&a);
    }
    if keep_demo {
        demo.push(g.clone());
    }
    EpisodeSetup {
        task,
        target: expert.target,
        goal_pos: g.objects[expert.target].pos,
        goal_image: g.render_agentview(image_size),
        goal_proprio: synth::proprio(&g),
        scene,
        demo,
    }
}

/// How far the task's object in `s` lies from its goal position (m); success is below the
/// tolerance.
pub fn distance(s: &Scene, st: &EpisodeSetup) -> f64 {
    let p = s.objects[st.target].pos;
    (p[0] - st.goal_pos[0]).hypot(p[1] - st.goal_pos[1])
}

/// The first ChaCha8 stream of the held-out demos. `synth` draws every training demo from
/// stream 0 of its seeds (`ChaCha8Rng::seed_from_u64`, no stream set) and the `expert-final`
/// episodes use streams 0 … 2: a demo drawn from a stream at or above this one is another
/// keystream, so it cannot coincide with any demo `synth` writes, whatever the seeds.
pub const HELD_OUT_STREAM: u64 = 0x6865_6c64_6f75_7400; // "heldout\0"
                                                        // above the expert-final episodes' streams 0 … 2 (and synth's 0), checked when compiling
const _: () = assert!(HELD_OUT_STREAM > 2);

/// Draws given up on for one episode: a task whose object never moves `tolerance` within
/// `goal_offset` steps of any demo is refused rather than looped on.
pub const MAX_REDRAWS: usize = 1000;

fn held_out_rng(seed: u64, e: usize, attempt: usize) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(
        seed.wrapping_add(e as u64)
            .wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    r.set_stream(HELD_OUT_STREAM + attempt as u64);
    r
}

/// One episode of the `dataset` protocol (or of `expert-final`, where only `setup` is set).
#[derive(Debug, Clone)]
pub struct ProtocolEpisode {
    /// The evaluation seed the episode was drawn for.
    pub seed: u64,
    /// The episode's index within its seed.
    pub index: usize,
    /// Start scene, target object, goal state and image (`setup.demo` is empty).
    pub setup: EpisodeSetup,
    /// The held-out demo's length, and the start step in it.
    pub demo_steps: usize,
    /// The start step within the held-out demo (at least `goal_offset` steps before its end).
    pub start_step: usize,
    /// Draws rejected because they started solved (each a fresh demo and start).
    pub redraws: usize,
    /// The demo's own actions from the start step; past the demo's end, no motion with the
    /// gripper held (the expert-replay row).
    pub replay: Vec<[f64; 7]>,
}

impl ProtocolEpisode {
    /// The goal scene's gripper (x, y, fingertip height), from its proprio.
    pub fn goal_gripper(&self) -> [f64; 3] {
        let s = &self.setup.scene;
        let table_z = s.ee_pos()[2] - s.gripper[2];
        let p = self.setup.goal_proprio;
        [p[0], p[1], p[2] - table_z]
    }
}

/// Episode `e` of `seed` under the `dataset` protocol: task `e mod tasks`; attempt k draws a
/// demo from `held_out_rng` (its length uniform in `min_steps..=max_steps`, then the scene
/// and the expert's steps as `synth::simulate_demo` draws them) and a start step s uniform in
/// `0..=len − goal_offset`; the goal is the demo's scene at s + `goal_offset`. An attempt whose
/// object starts within `tolerance` of the goal position is redrawn.
#[allow(clippy::too_many_arguments)]
pub fn dataset_episode(
    seed: u64,
    e: usize,
    tasks: usize,
    goal_offset: usize,
    min_steps: usize,
    max_steps: usize,
    tolerance: f64,
    image_size: usize,
    budget: usize,
) -> Result<ProtocolEpisode> {
    ensure!(
        goal_offset <= max_steps && min_steps <= max_steps,
        "goal offset {goal_offset} is longer than every demo (at most {max_steps} steps)"
    );
    let task = e % tasks.max(1);
    for attempt in 0..MAX_REDRAWS {
        let mut rng = held_out_rng(seed, e, attempt);
        let len = rng.random_range(min_steps.max(goal_offset)..=max_steps);
        let (scene, mut expert) = synth::task_setup(task, &mut rng);
        let mut scenes = vec![scene];
        let mut actions = vec![];
        for _ in 0..len {
            let g = scenes.last().expect("the start");
            let a = expert.act(g, &mut rng);
            let mut n = g.clone();
            n.step(&a);
            scenes.push(n);
            actions.push(a);
        }
        let s = rng.random_range(0..=len - goal_offset);
        let goal = &scenes[s + goal_offset];
        let setup = EpisodeSetup {
            task,
            scene: scenes[s].clone(),
            target: expert.target,
            goal_pos: goal.objects[expert.target].pos,
            goal_image: goal.render_agentview(image_size),
            goal_proprio: synth::proprio(goal),
            demo: vec![],
        };
        if distance(&setup.scene, &setup) < tolerance {
            continue;
        }
        let hold = actions.last().map_or(-1.0, |a| a[6]);
        let replay = (0..budget)
            .map(|k| {
                actions
                    .get(s + k)
                    .copied()
                    .unwrap_or([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, hold])
            })
            .collect();
        return Ok(ProtocolEpisode {
            seed,
            index: e,
            setup,
            demo_steps: len,
            start_step: s,
            redraws: attempt,
            replay,
        });
    }
    bail!(
        "seed {seed} episode {e} (task {task}): {MAX_REDRAWS} draws all started within {tolerance} m of their goal (is --goal-offset too short for the object to move?)"
    )
}

fn draw_episode(o: &ClosedLoopOptions, seed: u64, e: usize) -> Result<ProtocolEpisode> {
    match o.protocol {
        Protocol::Dataset => dataset_episode(
            seed,
            e,
            o.tasks,
            o.goal_offset,
            o.demo_min_steps,
            o.demo_max_steps,
            o.tolerance,
            o.image_size,
            o.budget,
        ),
        Protocol::ExpertFinal => Ok(ProtocolEpisode {
            seed,
            index: e,
            setup: episode_setup(seed, e, o.tasks, o.demo_steps, o.image_size, false),
            demo_steps: o.demo_steps,
            start_step: 0,
            redraws: 0,
            replay: vec![],
        }),
    }
}

/// Steps `act` in the scene for the budget, checking success after every step.
fn run_policy(
    o: &ClosedLoopOptions,
    st: &EpisodeSetup,
    mut act: impl FnMut(usize, &Scene) -> [f64; 7],
) -> Outcome {
    let mut s = st.scene.clone();
    let initial_distance = distance(&s, st);
    let (mut success_step, mut max_abs) = (None, 0.0f64);
    let mut actions = Vec::with_capacity(o.budget);
    for t in 0..o.budget {
        let a = act(t, &s);
        max_abs = a.iter().fold(max_abs, |m, v| m.max(v.abs()));
        s.step(&a);
        actions.push(a);
        if success_step.is_none() && distance(&s, st) < o.tolerance {
            success_step = Some(t + 1);
        }
    }
    Outcome {
        success: success_step.is_some(),
        success_step,
        final_distance: distance(&s, st),
        initial_distance,
        max_abs_action: max_abs,
        gripper_slot: None,
        actions,
    }
}

/// Raw random actions: uniform in [−1, 1], the gripper ±1.
fn random_action(rng: &mut ChaCha8Rng) -> [f64; 7] {
    let mut a = [0.0; 7];
    for v in a.iter_mut().take(6) {
        *v = rng.random_range(-1.0..=1.0);
    }
    a[6] = if rng.random::<bool>() { 1.0 } else { -1.0 };
    a
}

/// The space CEM searches and how a point of it becomes the normalised stacked actions that
/// the cost and the simulator take: `width` values per block, either the stacked block itself
/// (7 × block, the public code) or, with one action per block, 7 values in the normalised units
/// of the block's first step, repeated for its steps in raw units.
pub struct SearchSpace {
    /// Environment steps per block (the slots folder's frameskip).
    pub block: usize,
    /// Blocks per plan (CEM's horizon).
    pub horizon: usize,
    /// One action per block, repeated for its steps (7 values per block) instead of the stacked
    /// block.
    pub block_action: bool,
    /// The manifest's stacked action statistics (7 × block values).
    pub stats: Stats,
    /// `(lo, hi)` per searched value of a block: the action space [−1, 1] normalised.
    pub bounds: Option<(Vec<f32>, Vec<f32>)>,
}

impl SearchSpace {
    /// The search space for `block` steps per block and `horizon` blocks; `bounded` restricts it to
    /// the action space [−1, 1], normalised. The statistics must have 7 × block values.
    pub fn new(
        stats: &Stats,
        block: usize,
        horizon: usize,
        block_action: bool,
        bounded: bool,
    ) -> Result<Self> {
        ensure!(
            stats.mean.len() == 7 * block,
            "the action statistics have {} values, 7 × block {block} expected",
            stats.mean.len()
        );
        let w = if block_action { 7 } else { 7 * block };
        let bounds = bounded.then(|| {
            let f = |x: f32| -> Vec<f32> {
                (0..w).map(|j| (x - stats.mean[j]) / stats.std[j]).collect()
            };
            (f(-1.0), f(1.0))
        });
        Ok(Self {
            block,
            horizon,
            block_action,
            stats: stats.clone(),
            bounds,
        })
    }

    /// Values CEM searches per block.
    pub fn width(&self) -> usize {
        if self.block_action {
            7
        } else {
            7 * self.block
        }
    }

    /// One searched point [horizon × width] as normalised stacked blocks [horizon × 7·block].
    pub fn expand(&self, v: &[f32]) -> Vec<f32> {
        if !self.block_action {
            return v.to_vec();
        }
        let (m, s) = (&self.stats.mean, &self.stats.std);
        let mut out = Vec::with_capacity(self.horizon * 7 * self.block);
        for b in v.chunks(7) {
            for k in 0..self.block {
                for (i, &x) in b.iter().enumerate() {
                    let raw = x * s[i] + m[i];
                    out.push((raw - m[k * 7 + i]) / s[k * 7 + i]);
                }
            }
        }
        out
    }

    /// One searched point as raw per-step actions [horizon × block × 7].
    pub fn raw(&self, v: &[f32]) -> Vec<[f64; 7]> {
        let w = 7 * self.block;
        let n = self.expand(v);
        n.chunks(7)
            .enumerate()
            .map(|(r, row)| {
                std::array::from_fn(|i| {
                    let j = (r * 7 + i) % w;
                    (row[i] * self.stats.std[j] + self.stats.mean[j]) as f64
                })
            })
            .collect()
    }
}

/// The encoder side of the planner: features per observed frame, the scan over them.
struct Observer<'a> {
    enc: &'a VideoSaur,
    size: usize,
    device: Device,
    features: Vec<Tensor>,
}

impl<'a> Observer<'a> {
    /// An observer of an episode's frames and the initial slots of its scan, seeded as
    /// `extract` seeds a demo's (the episode's seed plus its index).
    fn for_episode(
        enc: &'a VideoSaur,
        size: usize,
        ep: &ProtocolEpisode,
        device: &Device,
    ) -> Result<(Self, Tensor)> {
        let noise = seeded_normal(
            ep.seed.wrapping_add(ep.index as u64),
            &[1, enc.cfg.num_slots, enc.cfg.slot_dim],
            device,
        )?;
        let obs = Observer {
            enc,
            size,
            device: device.clone(),
            features: vec![],
        };
        Ok((obs, enc.initial_slots(&noise)?))
    }

    fn features_of(&self, rgb: &[u8]) -> Result<Tensor> {
        let c = &self.enc.cfg;
        let f = preprocess_rgb(
            rgb,
            (1, self.size, self.size),
            c.image_size,
            c.image_mean,
            c.image_std,
            &self.device,
        )?;
        Ok(self
            .enc
            .features(&self.enc.backbone_features(&f)?)?
            .squeeze(0)?)
    }

    fn observe(&mut self, s: &Scene) -> Result<()> {
        let f = self.features_of(&s.render_agentview(self.size))?;
        self.features.push(f);
        Ok(())
    }

    /// The current frame's slots [N,D]: one scan over the episode's frames from `slots0`.
    fn current(&self, slots0: &Tensor) -> Result<Tensor> {
        let f = Tensor::stack(&self.features, 0)?.unsqueeze(0)?;
        let (slots, _, _) = self.enc.scan(slots0, &f)?;
        let t = slots.dim(1)?;
        Ok(slots.get(0)?.get(t - 1)?)
    }
}

/// What the episode strip draws for one plan.
struct StripFrame {
    image: Vec<u8>,
    planned: Vec<(f64, f64)>,
    executed: Vec<(f64, f64)>,
}

/// One planning row's per-episode state: told each observed scene, asked for a plan (the
/// searched CEM mean) from the current one.
trait EpisodePlanner {
    fn observe(&mut self, s: &Scene) -> Result<()>;
    fn plan(
        &mut self,
        s: &Scene,
        x: &SearchSpace,
        cem: &CemOptions,
        warm: Option<&[f32]>,
    ) -> Result<Vec<f32>>;

    /// The goal slot taken for the gripper's, when the cost weighs it apart.
    fn gripper_slot(&self) -> Option<usize> {
        None
    }
}

/// Rung (a): CEM rolls copies of the simulator and scores the task object's distance to its
/// goal after the whole sequence.
struct TrueState<'a> {
    st: &'a EpisodeSetup,
}

impl EpisodePlanner for TrueState<'_> {
    fn observe(&mut self, _: &Scene) -> Result<()> {
        Ok(())
    }

    fn plan(
        &mut self,
        s: &Scene,
        x: &SearchSpace,
        cem: &CemOptions,
        warm: Option<&[f32]>,
    ) -> Result<Vec<f32>> {
        let m = cem.horizon * cem.width;
        let bounds = x.bounds.as_ref().map(|(l, h)| (l.as_slice(), h.as_slice()));
        let r = cem_bounded(cem, warm, bounds, |c| {
            Ok(c.par_chunks(m)
                .map(|v| {
                    let mut g = s.clone();
                    for a in x.raw(v) {
                        g.step(&a);
                    }
                    distance(&g, self.st)
                })
                .collect())
        })?;
        Ok(r.mean)
    }
}

/// Candidates rung (b) encodes per call: fixed, so that no number depends on `--batch` (the
/// encoder's kernels are not batch-invariant to the bit).
pub const SLOT_SIM_CHUNK: usize = 8;

/// Rung (b): CEM rolls copies of the simulator, renders the scene after the whole sequence,
/// encodes it (slot attention initialised from the current slots, as the goal) and scores the
/// public slot term against the goal's slots (Hungarian-matched element-mean squared error;
/// no proprio term, which needs a model's proprio encoder).
struct SlotSim<'a> {
    st: &'a EpisodeSetup,
    obs: Observer<'a>,
    slots0: Tensor,
    goal_slots: Option<Tensor>,
}

impl EpisodePlanner for SlotSim<'_> {
    fn observe(&mut self, s: &Scene) -> Result<()> {
        self.obs.observe(s)
    }

    fn plan(
        &mut self,
        s: &Scene,
        x: &SearchSpace,
        cem: &CemOptions,
        warm: Option<&[f32]>,
    ) -> Result<Vec<f32>> {
        use crate::eval::hungarian::{linear_sum_assignment, slot_cost, SlotCost};
        let enc = self.obs.enc;
        let cur = self.obs.current(&self.slots0)?;
        let encode_from = |init: &Tensor, rgbs: &[Vec<u8>]| -> Result<Tensor> {
            let c = &enc.cfg;
            let k = rgbs.len();
            let flat: Vec<u8> = rgbs.concat();
            let f = preprocess_rgb(
                &flat,
                (k, self.obs.size, self.obs.size),
                c.image_size,
                c.image_mean,
                c.image_std,
                &self.obs.device,
            )?;
            let feats = enc.features(&enc.backbone_features(&f)?)?; // [K,P,D]
            let (n, d) = init.dims2()?;
            let init = init.unsqueeze(0)?.broadcast_as((k, n, d))?.contiguous()?;
            let (slots, _, _) = enc.scan(&init, &feats.unsqueeze(1)?)?;
            Ok(slots.squeeze(1)?) // [K,N,D]
        };
        if self.goal_slots.is_none() {
            self.goal_slots = Some(encode_from(
                &cur,
                std::slice::from_ref(&self.st.goal_image),
            )?);
        }
        let goal = self.goal_slots.clone().expect("set above"); // [1,N,D]
        let m = cem.horizon * cem.width;
        let bounds = x.bounds.as_ref().map(|(l, h)| (l.as_slice(), h.as_slice()));
        let r = cem_bounded(cem, warm, bounds, |c| {
            let frames: Vec<Vec<u8>> = c
                .par_chunks(m)
                .map(|v| {
                    let mut g = s.clone();
                    for a in x.raw(v) {
                        g.step(&a);
                    }
                    g.render_agentview(self.obs.size)
                })
                .collect();
            let mut costs = Vec::with_capacity(frames.len());
            for chunk in frames.chunks(SLOT_SIM_CHUNK) {
                let pred = encode_from(&cur, chunk)?;
                let (k, n, d) = pred.dims3()?;
                let g = goal.broadcast_as((k, n, d))?.contiguous()?;
                let cm = slot_cost(&g, &pred, SlotCost::SquaredL2)?
                    .to_dtype(candle_core::DType::F64)?
                    .to_vec3::<f64>()?;
                for mat in cm {
                    let flat: Vec<f64> = mat.iter().flatten().copied().collect();
                    let pairs = linear_sum_assignment(&flat, n, n)?;
                    let total: f64 = pairs.iter().map(|&(r, col)| flat[r * n + col]).sum();
                    costs.push(total / (n * d) as f64);
                }
            }
            Ok(costs)
        })?;
        Ok(r.mean)
    }
}

/// Rung (c): the world model on the public slot cost.
struct WorldModel<'a> {
    c: &'a Checkpoint,
    m: &'a Manifest,
    st: &'a EpisodeSetup,
    obs: Observer<'a>,
    slots0: Tensor,
    goal_slots: Option<Tensor>,
    cost: CostOptions,
    batch: usize,
    weights: Option<SlotWeights>,
    /// The goal's gripper and the slot found under it.
    goal_gripper: [f64; 3],
    gripper_slot: Option<usize>,
}

impl WorldModel<'_> {
    fn norm_proprio(&self, p: [f64; 8]) -> Result<Tensor> {
        let raw = Tensor::from_vec(
            p.iter().map(|&x| x as f32).collect::<Vec<_>>(),
            8,
            &self.obs.device,
        )?;
        self.m.proprio_stats.normalise(&raw)
    }
}

impl EpisodePlanner for WorldModel<'_> {
    fn observe(&mut self, s: &Scene) -> Result<()> {
        self.obs.observe(s)
    }

    fn gripper_slot(&self) -> Option<usize> {
        self.gripper_slot
    }

    fn plan(
        &mut self,
        s: &Scene,
        x: &SearchSpace,
        cem: &CemOptions,
        warm: Option<&[f32]>,
    ) -> Result<Vec<f32>> {
        let cfg = &self.c.model.cfg;
        let cur = self.obs.current(&self.slots0)?;
        if self.goal_slots.is_none() {
            // encoded once, its slot attention started from the current slots (prev_slot)
            let f = self.obs.features_of(&self.st.goal_image)?;
            let enc = self.obs.enc;
            let (g, _, _) = enc.scan(&cur.unsqueeze(0)?, &f.unsqueeze(0)?.unsqueeze(0)?)?;
            let g = g.get(0)?.get(0)?;
            if self.weights.is_some() {
                self.gripper_slot = Some(gripper_slot(enc, &g, self.goal_gripper, self.obs.size)?);
            }
            self.goal_slots = Some(g);
        }
        let history = PlanHistory {
            slots: cur.unsqueeze(0)?,
            actions: None,
            proprio: cfg
                .proprio
                .then(|| -> Result<Tensor> {
                    Ok(self.norm_proprio(synth::proprio(s))?.unsqueeze(0)?)
                })
                .transpose()?,
        };
        let goal = Goal {
            slots: self.goal_slots.clone().expect("set above"),
            proprio: cfg
                .proprio
                .then(|| self.norm_proprio(self.st.goal_proprio))
                .transpose()?,
        };
        let mut cost = PlanCost::new(&self.c.model, &history, &goal, cem.horizon, self.cost)?;
        if let (Some(w), Some(gs)) = (self.weights, self.gripper_slot) {
            let n = cfg.num_slots;
            cost = cost.with_slot_weights(
                (0..n)
                    .map(|i| if i == gs { w.gripper } else { w.object })
                    .collect(),
            )?;
        }
        let (m, full) = (cem.horizon * cem.width, cfg.action_width());
        let device = self.obs.device.clone();
        let bounds = x.bounds.as_ref().map(|(l, h)| (l.as_slice(), h.as_slice()));
        let r = cem_bounded(cem, warm, bounds, |c| {
            let k = c.len() / m;
            let v: Vec<f32> = c.chunks(m).flat_map(|p| x.expand(p)).collect();
            let t = Tensor::from_vec(v, (k, cem.horizon, full), &device)?;
            Ok(cost.score(&t, self.batch, false)?.cost)
        })?;
        Ok(r.mean)
    }
}

/// The gripper's slot among `slots` [N,D] of a frame whose gripper is at `gripper` (x, y,
/// fingertip height): the slot whose SlotMixer decoder mask is largest on the patch under the
/// gripper's rendered position (the renderer's own projection, in an image of side `size`).
pub fn gripper_slot(
    enc: &VideoSaur,
    slots: &Tensor,
    gripper: [f64; 3],
    size: usize,
) -> Result<usize> {
    ensure!(
        enc.has_decoder(),
        "the gripper's slot is found from the decoder's masks; this encoder has no decoder"
    );
    let masks = enc.decoder_masks(&slots.unsqueeze(0)?)?.get(0)?; // [N,P]
    let (n, p) = masks.dims2()?;
    let grid = (p as f64).sqrt().round() as usize;
    ensure!(
        grid * grid == p,
        "the decoder's {p} patches are not a square grid"
    );
    let (u, v) = synth::agentview_pixel(gripper[0], gripper[1], gripper[2], size);
    let cell = |x: f64| ((x / size as f64 * grid as f64).floor().max(0.0) as usize).min(grid - 1);
    let patch = cell(v) * grid + cell(u);
    let col = masks
        .narrow(1, patch, 1)?
        .squeeze(1)?
        .to_dtype(candle_core::DType::F32)?
        .to_vec1::<f32>()?;
    Ok((0..n)
        .max_by(|&a, &b| col[a].total_cmp(&col[b]).then(b.cmp(&a)))
        .expect("at least one slot"))
}

/// The plan seed of plan `p` of episode `e` of `seed` (the same for every planning row).
fn plan_seed(seed: u64, e: usize, p: usize) -> u64 {
    seed.wrapping_mul(31).wrapping_add((e * 1000 + p) as u64)
}

/// Runs one episode under a planner: plan, execute `receding` blocks, observe after each,
/// replan (warm-started) until the budget is spent.
fn run_planned(
    o: &ClosedLoopOptions,
    x: &SearchSpace,
    cem: &CemOptions,
    ep: &ProtocolEpisode,
    planner: &mut dyn EpisodePlanner,
    mut strip: Option<&mut Vec<StripFrame>>,
) -> Result<(Outcome, usize)> {
    let st = &ep.setup;
    let mut s = st.scene.clone();
    let initial_distance = distance(&s, st);
    planner.observe(&s)?;
    let (mut t, mut plans, mut success_step, mut max_abs) = (0usize, 0usize, None, 0.0f64);
    let mut actions = Vec::with_capacity(o.budget);
    let mut warm: Option<Vec<f32>> = None;
    while t < o.budget {
        let copts = CemOptions {
            seed: plan_seed(ep.seed, ep.index, plans),
            ..cem.clone()
        };
        let mean = planner.plan(&s, x, &copts, warm.as_deref())?;
        plans += 1;
        let raw = x.raw(&mean);
        let mut frame = strip.as_ref().map(|_| {
            // the planned gripper path: the raw translations integrated as the simulator does
            let (mut gx, mut gy) = (s.gripper[0], s.gripper[1]);
            let mut pts = vec![synth::agentview_pixel(gx, gy, s.gripper[2], o.image_size)];
            for a in &raw {
                gx += synth::ACTION_POS_SCALE * a[0].clamp(-1.0, 1.0);
                gy += synth::ACTION_POS_SCALE * a[1].clamp(-1.0, 1.0);
                pts.push(synth::agentview_pixel(gx, gy, s.gripper[2], o.image_size));
            }
            StripFrame {
                image: s.render_agentview(o.image_size),
                planned: pts,
                executed: vec![],
            }
        });
        'blocks: for b in 0..o.receding {
            for k in 0..x.block {
                if t >= o.budget {
                    break 'blocks;
                }
                let a = raw[b * x.block + k];
                max_abs = a.iter().fold(max_abs, |m, v| m.max(v.abs()));
                s.step(&a);
                actions.push(a);
                t += 1;
                if let Some(f) = frame.as_mut() {
                    f.executed.push(synth::agentview_pixel(
                        s.gripper[0],
                        s.gripper[1],
                        s.gripper[2],
                        o.image_size,
                    ));
                }
                if success_step.is_none() && distance(&s, st) < o.tolerance {
                    success_step = Some(t);
                }
            }
            planner.observe(&s)?;
        }
        if let (Some(f), Some(v)) = (frame, strip.as_mut()) {
            v.push(f);
        }
        warm = Some(shift_warm_start(&mean, cem.width, o.receding));
    }
    Ok((
        Outcome {
            success: success_step.is_some(),
            success_step,
            final_distance: distance(&s, st),
            initial_distance,
            max_abs_action: max_abs,
            gripper_slot: planner.gripper_slot(),
            actions,
        },
        plans,
    ))
}

/// A row of the report: its name, the rung it stands for, and how it acts.
enum Row<'a> {
    Expert,
    Random,
    TrueState,
    SlotSim,
    Model(&'a Checkpoint),
}

impl Row<'_> {
    fn name(&self, protocol: Protocol) -> String {
        match (self, protocol) {
            (Row::Expert, Protocol::Dataset) => "expert replay".into(),
            (Row::Expert, Protocol::ExpertFinal) => "scripted expert".into(),
            (Row::Random, _) => "random actions".into(),
            (Row::TrueState, _) => "true simulator, true-state cost".into(),
            (Row::SlotSim, _) => "true simulator, slot cost".into(),
            (Row::Model(c), _) => c.name.clone(),
        }
    }

    fn rung(&self) -> &'static str {
        match self {
            Row::Expert | Row::Random => "baseline",
            Row::TrueState => "a",
            Row::SlotSim => "b",
            Row::Model(_) => "c",
        }
    }
}

/// Runs the closed-loop evaluation: every row (baselines, simulator rungs, world models) on every
/// episode of every seed; resumes from the episode log in `out`.
pub fn run(o: &ClosedLoopOptions, device: &Device) -> Result<ClosedLoopOutput> {
    check_options(o)?;
    let m = Manifest::open(&o.slots)?;
    let block = m
        .raw
        .get("frameskip")
        .and_then(Value::as_u64)
        .map_or(m.action_dim / 7, |v| v as usize);
    ensure!(
        block >= 1 && m.action_dim == 7 * block,
        "{}: the synthetic world takes 7-dim actions; the manifest's stacked actions have {} values (frameskip {block})",
        m.path.display(),
        m.action_dim
    );
    let h = o.cem.horizon;
    ensure!(
        h * block <= o.budget,
        "--horizon {h} blocks × action block {block} = {} steps is longer than --eval-budget {} (the public code asserts horizon × action block <= budget)",
        h * block,
        o.budget
    );
    let x = SearchSpace::new(&m.action_stats, block, h, o.block_action, o.action_bounds)
        .with_context(|| m.path.display().to_string())?;
    let enc = match &o.encoder {
        Some(p) if !o.predictors.is_empty() || o.slot_sim.is_some() => {
            let mut enc = VideoSaur::load(p, device)?;
            enc.set_precision(o.dtype);
            let sha = sha256_file(p)?;
            ensure!(
                enc.cfg.num_slots == m.num_slots && enc.cfg.slot_dim == m.slot_dim,
                "{}: the encoder makes {} slots of {}, {} holds {} of {}",
                p.display(),
                enc.cfg.num_slots,
                enc.cfg.slot_dim,
                m.path.display(),
                m.num_slots,
                m.slot_dim
            );
            if m.raw.get("encoder_sha256").and_then(Value::as_str) != Some(sha.as_str()) {
                tracing::warn!(
                    "{}: not the encoder {} was extracted with; the predictors see slots of another encoder",
                    p.display(),
                    m.path.display()
                );
            }
            Some((enc, sha))
        }
        _ => None,
    };
    let cks = load_checkpoints(&o.predictors, &m, device, o.dtype)?;
    for c in &cks {
        ensure!(
            c.model.cfg.action_dim == 7 && c.model.cfg.action_block == block,
            "{}: the synthetic world takes 7-dim actions in blocks of {block} (the manifest's frameskip), the predictor {} in blocks of {}",
            c.path.display(),
            c.model.cfg.action_dim,
            c.model.cfg.action_block
        );
    }
    let mut episodes = vec![];
    for &seed in &o.seeds {
        for e in 0..o.episodes {
            episodes.push(draw_episode(o, seed, e)?);
        }
    }
    let redraws: usize = episodes.iter().map(|e| e.redraws).sum();
    let cem_model = CemOptions {
        width: x.width(),
        ..o.cem.clone()
    };
    let cem_true = o.true_state.as_ref().map(|t| CemOptions {
        width: x.width(),
        ..t.clone()
    });
    let cem_slot_sim = o.slot_sim.as_ref().map(|t| CemOptions {
        width: x.width(),
        ..t.clone()
    });
    let config = json!({
        "protocol": match o.protocol { Protocol::Dataset => "dataset", Protocol::ExpertFinal => "expert-final" },
        "episodes_per_seed": o.episodes, "seeds": o.seeds, "tasks": o.tasks,
        "goal_offset": (o.protocol == Protocol::Dataset).then_some(o.goal_offset),
        "demo_steps": match o.protocol {
            Protocol::Dataset => json!([o.demo_min_steps, o.demo_max_steps]),
            Protocol::ExpertFinal => json!(o.demo_steps),
        },
        "eval_budget": o.budget, "action_block": block, "history_frames": 1,
        "tolerance_m": o.tolerance, "image_size": o.image_size, "receding_blocks": o.receding,
        "dtype": o.dtype.name(), "matmul_kernel": o.dtype.kernel_name(device),
        "cem": cem_model, "true_state_cem": cem_true, "cost": o.cost,
        "slot_sim_cem": cem_slot_sim,
        "slot_sim_cost": o.slot_sim.is_some().then_some("the rendered scene after the sequence encoded with slot attention from the current slots; Hungarian-matched element-mean squared error to the goal slots, no proprio term"),
        "slot_sim_encode_chunk": o.slot_sim.is_some().then_some(SLOT_SIM_CHUNK),
        "action_bounds": o.action_bounds.then(|| json!({
            "space": "raw [-1, 1] (the world's actuator range, which every training action lies in) in normalised units",
            "lo": x.bounds.as_ref().map(|b| b.0.clone()), "hi": x.bounds.as_ref().map(|b| b.1.clone()),
        })),
        "block_action": o.block_action,
        "slot_weights": o.slot_weights.map(|w| json!({
            "object": w.object, "gripper": w.gripper,
            "gripper_slot": "the goal slot whose decoder mask is largest on the patch under the goal scene's gripper, found at each episode's goal",
        })),
        "bootstrap_resamples": o.bootstrap,
        "episode_record": "per row and episode: success, success_step, initial and final distance, max_abs_action, and actions (the raw action executed at each step of the budget; the start scene stepped through them reproduces the episode)",
        "episode_seed": match o.protocol {
            Protocol::Dataset => format!("held-out demo: ChaCha8 seeded with (seed + episode) * 0x9E3779B97F4A7C15, stream {HELD_OUT_STREAM:#x} + attempt (synth draws every demo from stream 0): the demo's length, scene and expert noise, then the start step; an attempt that starts solved is redrawn; random actions: stream 2"),
            Protocol::ExpertFinal => "ChaCha8 seeded with (seed + episode) * 0x9E3779B97F4A7C15, stream 0: scene and goal demo, 1: expert noise, 2: random actions".to_string(),
        },
        "plan_seed": "seed * 31 + episode * 1000 + plan index",
        "slot_init_seed": "seed + episode",
        "success": match o.protocol {
            Protocol::Dataset => "the task's object within tolerance of its position in the demo's scene at start + goal_offset, at any step",
            Protocol::ExpertFinal => "the task's object within tolerance of its position at the end of the goal demo, at any step",
        },
        "goal": match o.protocol {
            Protocol::Dataset => "the demo's frame and state goal_offset steps after the start, encoded once",
            Protocol::ExpertFinal => "the demo's final frame, encoded once",
        },
    });
    std::fs::create_dir_all(&o.out)
        .with_context(|| format!("{}: cannot create", o.out.display()))?;
    crate::io::remove_dead_temps(&o.out);
    // what a planner's episode depends on: every setting above (not --batch or the threads,
    // which change no number), the encoder, the slots' manifest and each checkpoint
    let enc_sha = enc.as_ref().map(|(_, s)| s.clone());
    let fingerprint = {
        let key = json!({
            "config": config, "encoder_sha256": enc_sha, "manifest_sha256": m.sha256,
            "checkpoints": cks.iter().map(|c| c.sha256.clone()).collect::<Vec<_>>(),
        });
        crate::io::hex(&<sha2::Sha256 as sha2::Digest>::digest(
            key.to_string().as_bytes(),
        ))
    };
    let mut done = EpisodeLog::open(&o.out.join(EPISODE_LOG), &fingerprint)?;
    let mut rows = vec![Row::Expert, Row::Random];
    if o.true_state.is_some() {
        rows.push(Row::TrueState);
    }
    if o.slot_sim.is_some() {
        rows.push(Row::SlotSim);
    }
    rows.extend(cks.iter().map(Row::Model));
    let n = episodes.len();
    let (bar, _shown) = crate::progress::bar(
        (n * rows.len()) as u64,
        "{bar:40} {pos}/{len} episodes {eta} {msg}",
        o.progress,
    );
    // the strip: the first checkpoint's episode, or the true-state rung's without one
    let strip_row = rows
        .iter()
        .position(|r| matches!(r, Row::Model(_)))
        .or_else(|| rows.iter().position(|r| matches!(r, Row::TrueState)));
    let mut outcomes: Vec<(Vec<Outcome>, Vec<usize>)> = vec![];
    let mut strip = vec![];
    for (ri, row) in rows.iter().enumerate() {
        let (mut v, mut plans) = (vec![], vec![]);
        for (i, ep) in episodes.iter().enumerate() {
            let st = &ep.setup;
            bar.set_message(format!("{} episode {i}", row.name(o.protocol)));
            match row {
                Row::Expert => match o.protocol {
                    Protocol::Dataset => v.push(run_policy(o, st, |t, _| ep.replay[t])),
                    Protocol::ExpertFinal => {
                        // the expert restarts from the same scene with its own noise stream
                        let mut rng = episode_rng(ep.seed, ep.index, 0);
                        let (_, mut pol) = synth::task_setup(st.task, &mut rng);
                        let mut noise = episode_rng(ep.seed, ep.index, 1);
                        v.push(run_policy(o, st, |_, s| pol.act(s, &mut noise)));
                    }
                },
                Row::Random => {
                    let mut rr = episode_rng(ep.seed, ep.index, 2);
                    v.push(run_policy(o, st, |_, _| random_action(&mut rr)));
                }
                Row::TrueState | Row::SlotSim | Row::Model(_) => {
                    let want_strip = Some(ri) == strip_row && i == o.strip_episode;
                    // an episode finished before a kill is read back, but for the strip's,
                    // whose frames are not kept (the same episode again gives the same outcome)
                    let (out, k) = match done.get(ri, i).filter(|_| !want_strip) {
                        Some(finished) => finished,
                        None => {
                            let sink = want_strip.then_some(&mut strip);
                            let res = match row {
                                Row::Model(c) => {
                                    let (enc, _) = enc.as_ref().expect("checked: an encoder");
                                    let (obs, slots0) =
                                        Observer::for_episode(enc, o.image_size, ep, device)?;
                                    let mut p = WorldModel {
                                        c,
                                        m: &m,
                                        st,
                                        obs,
                                        slots0,
                                        goal_slots: None,
                                        cost: o.cost,
                                        batch: o.batch,
                                        weights: o.slot_weights,
                                        goal_gripper: ep.goal_gripper(),
                                        gripper_slot: None,
                                    };
                                    run_planned(o, &x, &cem_model, ep, &mut p, sink).with_context(
                                        || format!("{}: episode {i}", c.path.display()),
                                    )?
                                }
                                Row::SlotSim => {
                                    let (enc, _) = enc.as_ref().expect("checked: an encoder");
                                    let (obs, slots0) =
                                        Observer::for_episode(enc, o.image_size, ep, device)?;
                                    let mut p = SlotSim {
                                        st,
                                        obs,
                                        slots0,
                                        goal_slots: None,
                                    };
                                    let c = cem_slot_sim.as_ref().expect("the rung is on");
                                    run_planned(o, &x, c, ep, &mut p, sink)
                                        .with_context(|| format!("slot-sim rung: episode {i}"))?
                                }
                                _ => {
                                    let mut p = TrueState { st };
                                    let c = cem_true.as_ref().expect("the rung is on");
                                    run_planned(o, &x, c, ep, &mut p, sink)
                                        .with_context(|| format!("true-state rung: episode {i}"))?
                                }
                            };
                            done.append(ri, i, &res.0, res.1)?;
                            res
                        }
                    };
                    v.push(out);
                    plans.push(k);
                }
            }
            bar.inc(1);
        }
        outcomes.push((v, plans));
    }
    bar.finish_and_clear();
    let solved_at_start = episodes
        .iter()
        .filter(|e| distance(&e.setup.scene, &e.setup) < o.tolerance)
        .count();
    let rows: Vec<RowOutcomes> = rows
        .iter()
        .zip(outcomes)
        .map(|(r, (episodes, plans))| RowOutcomes {
            name: r.name(o.protocol),
            rung: r.rung().to_string(),
            episodes,
            plans,
        })
        .collect();
    let head = ReportHead {
        config,
        inputs: json!({
            "encoder": enc.as_ref().map(|(e, s)| json!({"file": o.encoder.as_ref().map(|p| p.display().to_string()), "sha256": s, "config": e.cfg})),
            "slots_dir": m.dir.display().to_string(), "manifest_sha256": m.sha256,
            "manifest_encoder_sha256": m.raw.get("encoder_sha256"),
        }),
        checkpoints: json!(cks.iter().map(|c| json!({"name": c.name, "file": c.path.display().to_string(), "sha256": c.sha256, "step": c.step, "config": c.config})).collect::<Vec<_>>()),
        episodes: episodes.iter().map(|e| json!({
            "seed": e.seed, "episode": e.index, "task": e.setup.task, "target": e.setup.target,
            "demo_steps": e.demo_steps, "start_step": e.start_step, "redraws": e.redraws,
            "goal_pos": e.setup.goal_pos,
        })).collect(),
        redraws: redraws as u64,
        solved_at_start: solved_at_start as u64,
    };
    let out = write_report(
        &o.out,
        &head,
        &rows,
        &o.seeds,
        o.episodes,
        o.bootstrap,
        Value::Null,
    )?;
    draw_strip(
        &o.out.join("closed_loop_episode.png"),
        &strip,
        &episodes[o.strip_episode].setup,
        o.image_size,
    )?;
    // the report holds every outcome now; a later run starts afresh (a new binary may plan
    // differently)
    done.remove()?;
    Ok(out)
}

/// The file in the output folder that keeps each finished planner episode until the report is
/// written, so that a killed run resumes where it stopped (50 episodes × 2 checkpoints take
/// ≈ 45 min on 2 cores).
pub const EPISODE_LOG: &str = "closed_loop_episodes.jsonl";

/// Finished planner episodes, one JSON line each — `{"fingerprint", "checkpoint", "episode",
/// "outcome", "plans"}` — appended whole as each finishes. On opening, lines of another
/// fingerprint (other settings, encoder, slots or checkpoints) are dropped and the file is
/// started again; a torn last line (a kill during the write) is ignored and cut off.
struct EpisodeLog {
    path: PathBuf,
    fingerprint: String,
    finished: std::collections::HashMap<(usize, usize), (Outcome, usize)>,
    file: std::fs::File,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct EpisodeLine {
    fingerprint: String,
    checkpoint: usize,
    episode: usize,
    outcome: Outcome,
    plans: usize,
}

impl EpisodeLog {
    fn open(path: &Path, fingerprint: &str) -> Result<Self> {
        let mut finished = std::collections::HashMap::new();
        let mut kept = String::new();
        if let Ok(text) = std::fs::read_to_string(path) {
            for line in text.split_inclusive('\n').filter(|l| l.ends_with('\n')) {
                let Ok(l) = serde_json::from_str::<EpisodeLine>(line) else {
                    continue;
                };
                if l.fingerprint == fingerprint {
                    finished.insert((l.checkpoint, l.episode), (l.outcome, l.plans));
                    kept.push_str(line);
                }
            }
        }
        if !finished.is_empty() {
            tracing::info!(
                "{}: resuming, {} planner episode(s) already finished",
                path.display(),
                finished.len()
            );
        }
        // rewrite what is kept (whole lines of this fingerprint), then append to it
        write_bytes_atomic(path, kept.as_bytes())?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .with_context(|| format!("{}: cannot open for appending", path.display()))?;
        Ok(Self {
            path: path.to_path_buf(),
            fingerprint: fingerprint.to_string(),
            finished,
            file,
        })
    }

    fn get(&self, checkpoint: usize, episode: usize) -> Option<(Outcome, usize)> {
        self.finished.get(&(checkpoint, episode)).cloned()
    }

    fn append(
        &mut self,
        checkpoint: usize,
        episode: usize,
        out: &Outcome,
        plans: usize,
    ) -> Result<()> {
        use std::io::Write;
        let line = EpisodeLine {
            fingerprint: self.fingerprint.clone(),
            checkpoint,
            episode,
            outcome: out.clone(),
            plans,
        };
        let mut text = serde_json::to_string(&line)?;
        text.push('\n');
        self.file
            .write_all(text.as_bytes())
            .and_then(|_| self.file.sync_data())
            .with_context(|| format!("{}: cannot append", self.path.display()))?;
        crate::io::crash_point(&format!("appended:{EPISODE_LOG}"));
        Ok(())
    }

    fn remove(self) -> Result<()> {
        std::fs::remove_file(&self.path)
            .with_context(|| format!("{}: cannot remove", self.path.display()))
    }
}

/// closed_loop_episode.png: the frame at each plan of one episode with the planned gripper path
/// (blue) and the executed one (red), then the goal image.
fn draw_strip(path: &Path, frames: &[StripFrame], st: &EpisodeSetup, size: usize) -> Result<()> {
    use plotters::prelude::*;
    crate::report::plot::register_font();
    let pad = 4usize;
    let n = frames.len() + 1;
    let (w, h) = (
        (n * (size + pad) + pad) as u32,
        (size + 2 * pad + 16) as u32,
    );
    let tmp = crate::io::temp_path(path).with_extension("png");
    let res = (|| -> Result<()> {
        let root = BitMapBackend::new(&tmp, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| crate::error::err!("{e}"))?;
        let panel = |i: usize, img: &[u8], label: &str| -> Result<(i32, i32)> {
            let (x0, y0) = ((pad + i * (size + pad)) as i32, pad as i32);
            for v in 0..size {
                for u in 0..size {
                    let p = &img[(v * size + u) * 3..(v * size + u) * 3 + 3];
                    root.draw_pixel((x0 + u as i32, y0 + v as i32), &RGBColor(p[0], p[1], p[2]))
                        .map_err(|e| crate::error::err!("{e}"))?;
                }
            }
            root.draw(&Text::new(
                label.to_string(),
                (x0, y0 + size as i32 + 2),
                ("sans-serif", 12).into_font(),
            ))
            .map_err(|e| crate::error::err!("{e}"))?;
            Ok((x0, y0))
        };
        for (i, f) in frames.iter().enumerate() {
            let (x0, y0) = panel(i, &f.image, &format!("plan {}", i + 1))?;
            let pts = |v: &[(f64, f64)]| -> Vec<(i32, i32)> {
                v.iter()
                    .map(|&(u, vv)| (x0 + u.round() as i32, y0 + vv.round() as i32))
                    .collect()
            };
            root.draw(&PathElement::new(pts(&f.planned), BLUE.stroke_width(1)))
                .map_err(|e| crate::error::err!("{e}"))?;
            root.draw(&PathElement::new(pts(&f.executed), RED.stroke_width(2)))
                .map_err(|e| crate::error::err!("{e}"))?;
        }
        panel(frames.len(), &st.goal_image, "goal")?;
        root.present().map_err(|e| crate::error::err!("{e}"))?;
        Ok(())
    })();
    res.with_context(|| format!("{}: cannot draw", path.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("{}: cannot rename into place", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dataset_episodes_respect_the_offset_start_unsolved_and_are_seeded() {
        let (off, tol) = (25, 0.03);
        let mut redrawn = 0;
        for e in 0..12 {
            let ep = dataset_episode(0, e, 5, off, 64, 88, tol, 32, 50).unwrap();
            assert_eq!(ep.setup.task, e % 5);
            assert!((64..=88).contains(&ep.demo_steps));
            assert!(ep.start_step + off <= ep.demo_steps, "episode {e}");
            assert!(
                distance(&ep.setup.scene, &ep.setup) >= tol,
                "episode {e} starts solved"
            );
            // the goal is the demo's state goal_offset steps on: the demo's own actions from
            // the start reach it exactly
            let mut s = ep.setup.scene.clone();
            for a in &ep.replay[..off] {
                s.step(a);
            }
            assert_eq!(
                s.objects[ep.setup.target].pos, ep.setup.goal_pos,
                "episode {e}"
            );
            assert_eq!(ep.setup.goal_image, s.render_agentview(32));
            assert_eq!(ep.replay.len(), 50);
            redrawn += ep.redraws;
            // seeded: the same draw again, another seed another draw
            let again = dataset_episode(0, e, 5, off, 64, 88, tol, 32, 50).unwrap();
            assert_eq!(
                (again.start_step, again.redraws, again.setup.goal_pos),
                (ep.start_step, ep.redraws, ep.setup.goal_pos)
            );
            let other = dataset_episode(1, e, 5, off, 64, 88, tol, 32, 50).unwrap();
            assert_ne!(other.setup.goal_pos, ep.setup.goal_pos);
        }
        // some draws start solved (the expert's approach moves nothing): redrawn, not counted
        assert!(redrawn > 0);
        assert!(dataset_episode(0, 0, 5, 89, 64, 88, tol, 32, 50).is_err());
    }

    #[test]
    fn held_out_demos_are_not_synths() {
        // synth draws a demo from stream 0 of its seed; the held-out stream of the same seed
        // gives another scene
        let seed = 0u64.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let mut train = ChaCha8Rng::seed_from_u64(seed);
        let mut held = held_out_rng(0, 0, 0);
        assert_eq!(held.get_stream(), HELD_OUT_STREAM);
        assert_ne!(train.random::<u64>(), held.random::<u64>());
    }

    #[test]
    fn one_action_per_block_repeats_the_raw_action_and_bounds_are_the_action_space() {
        // two steps per block with different statistics per step
        let stats = Stats {
            mean: (0..14).map(|j| 0.1 * j as f32).collect(),
            std: (0..14).map(|j| 0.5 + 0.1 * j as f32).collect(),
        };
        let x = SearchSpace::new(&stats, 2, 1, true, true).unwrap();
        assert_eq!(x.width(), 7);
        let v = [1.0f32, -1.0, 0.5, 0.0, 2.0, -0.5, 0.25];
        let raw = x.raw(&v);
        assert_eq!(raw.len(), 2);
        for i in 0..7 {
            // raw = v · std_i + mean_i of the block's first step, on both steps
            let want = (v[i] * stats.std[i] + stats.mean[i]) as f64;
            assert!((raw[0][i] - want).abs() < 1e-6, "{i}");
            assert!((raw[1][i] - want).abs() < 1e-5, "{i}");
        }
        let (lo, hi) = x.bounds.as_ref().unwrap();
        assert!((lo[1] - (-1.0 - 0.1) / 0.6).abs() < 1e-6);
        assert!((hi[1] - (1.0 - 0.1) / 0.6).abs() < 1e-6);
        // every step: the identity
        let y = SearchSpace::new(&stats, 2, 1, false, false).unwrap();
        assert_eq!(y.width(), 14);
        let w: Vec<f32> = (0..14).map(|j| j as f32 * 0.3 - 2.0).collect();
        assert_eq!(y.expand(&w), w);
        assert!(y.bounds.is_none());
        assert!(SearchSpace::new(&stats, 3, 1, false, false).is_err());
    }

    #[test]
    fn wilson_matches_hand_computed_intervals() {
        // 5 of 10: 0.5 ± 1.96·sqrt(0.025 + 0.0096)/1.384 around 0.5
        let (lo, hi) = wilson(5, 10);
        assert!(
            (lo - 0.236_593).abs() < 1e-5 && (hi - 0.763_407).abs() < 1e-5,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson(0, 10);
        assert!(lo == 0.0 && (hi - 0.277_533).abs() < 1e-5, "{hi}");
        let (lo, hi) = wilson(10, 10);
        assert!(
            (lo - 0.722_467).abs() < 1e-5 && (hi - 1.0).abs() < 1e-12,
            "{lo} {hi}"
        );
    }
}
