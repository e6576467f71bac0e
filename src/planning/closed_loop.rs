//! Closed-loop planning in the synthetic world (docs/planning.md §4): the simulator of
//! `data::synth` (scene, step, render) driven by render → encode → plan → act.
//!
//! Episode e draws task `e mod tasks` and its initial scene as `synth` draws a demo's
//! (`synth::task_setup`, ChaCha8 stream e of the seed); the scripted expert pushes a copy for
//! `demo_steps` steps, and that demo's final frame is the goal image; the task's object at its
//! final position is the goal state. Success = the task's object within `tolerance` metres of
//! that position at any step of the budget (the public evaluation checks success at every step).
//!
//! The planner observes a frame every block (`action_block` steps, the extraction's frameskip),
//! encodes the episode's frames as `extract` encodes a demo (one slot-attention scan from seeded
//! initial slots, so slot attention is initialised from the previous frame's slots), and plans
//! with CEM from the current frame (T_h = 1, the public `history_size`). The goal is encoded once,
//! at the first plan, with slot attention initialised from the current slots (C-JEPA's
//! `prev_slot`, docs/cjepa.md §5.3). With `subgoals` the goal of each plan is instead the demo's
//! frame one horizon ahead of the current step (the final frame once that lies past the demo's
//! end), encoded at that plan the same way: a goal the plan's horizon can reach, where the final
//! frame may lie beyond a detour that a short horizon does not see. The first `receding` blocks
//! of each plan are executed in raw units (the manifest's statistics), then the plan is
//! warm-started for the next one.
//! Baselines: the scripted expert (closed loop on the true state) and seeded random actions.

use std::path::{Path, PathBuf};

use anyhow::{ensure, Context, Result};
use candle_core::{Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::{json, Value};

use super::{
    denormalise, plan, shift_warm_start, CemOptions, CostOptions, Goal, PlanCost, PlanHistory,
};
use crate::data::preprocess::preprocess_rgb;
use crate::data::slots::Manifest;
use crate::data::synth::{self, Scene};
use crate::eval::windows::{load_checkpoints, Checkpoint};
use crate::formats::REPORT_PLAN_CLOSED_LOOP;
use crate::models::ops::Precision;
use crate::models::videosaur::VideoSaur;
use crate::report::stats::{bootstrap_mean, Estimate};
use crate::util::{seeded_normal, sha256_file, write_bytes_atomic};

#[derive(Debug, Clone)]
pub struct ClosedLoopOptions {
    pub encoder: PathBuf,
    pub predictors: Vec<PathBuf>,
    /// The slots folder the predictors were trained on: action and proprio statistics.
    pub slots: PathBuf,
    pub episodes: usize,
    /// Tasks drawn from (`synth`'s task indices 0..tasks).
    pub tasks: usize,
    /// Steps of the expert demo whose final frame is the goal.
    pub demo_steps: usize,
    /// Environment steps per episode.
    pub budget: usize,
    /// Success radius (m) around the goal position of the task's object.
    pub tolerance: f64,
    /// Rendered image side (the synth data's: 128).
    pub image_size: usize,
    /// Blocks executed per plan (public: the horizon).
    pub receding: usize,
    pub cem: CemOptions,
    pub cost: CostOptions,
    pub seed: u64,
    pub bootstrap: usize,
    pub batch: usize,
    pub out: PathBuf,
    pub progress: bool,
    /// The episode drawn as closed_loop_episode.png.
    pub strip_episode: usize,
    /// Precision of the matrix products of the encoder and the predictors (the cost, CEM and
    /// the simulator stay f32).
    pub dtype: Precision,
    /// Plan toward the demo's frame one horizon ahead of the current step instead of its final
    /// frame (success is still judged at the final position).
    pub subgoals: bool,
}

pub fn check_options(o: &ClosedLoopOptions) -> Result<()> {
    ensure!(!o.predictors.is_empty(), "give at least one --predictor");
    ensure!(o.episodes >= 1, "--episodes must be at least 1");
    ensure!(o.tasks >= 1, "--tasks must be at least 1");
    ensure!(o.demo_steps >= 1, "--demo-steps must be at least 1");
    ensure!(o.budget >= 1, "--budget must be at least 1");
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
        o.strip_episode < o.episodes,
        "--strip-episode {} is not below --episodes {}",
        o.strip_episode,
        o.episodes
    );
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
    pub goal_proprio: [f64; 8],
    /// The demo's scene after each of its steps (0 = the start), kept for `subgoals` only.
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

fn setup(o: &ClosedLoopOptions, e: usize) -> EpisodeSetup {
    episode_setup(o.seed, e, o.tasks, o.demo_steps, o.image_size, o.subgoals)
}

/// How much nearer its goal the task's object must end than it started for an episode to count
/// as brought closer (m), or farther to count as pushed away: above the few millimetres a
/// gripper brushing past leaves.
pub const CLOSER_BY: f64 = 0.005;

/// How far the task's object in `s` lies from its goal position (m); success is below the
/// tolerance.
pub fn distance(s: &Scene, st: &EpisodeSetup) -> f64 {
    let p = s.objects[st.target].pos;
    (p[0] - st.goal_pos[0]).hypot(p[1] - st.goal_pos[1])
}

/// An episode's outcome.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Outcome {
    pub success: bool,
    /// The first step at which the object was within tolerance.
    pub success_step: Option<usize>,
    pub final_distance: f64,
    pub initial_distance: f64,
}

/// Steps `act` in the scene for the budget, checking success after every step.
fn run_policy(
    o: &ClosedLoopOptions,
    st: &EpisodeSetup,
    mut act: impl FnMut(&Scene) -> [f64; 7],
) -> Outcome {
    let mut s = st.scene.clone();
    let initial_distance = distance(&s, st);
    let mut success_step = None;
    for t in 0..o.budget {
        let a = act(&s);
        s.step(&a);
        if success_step.is_none() && distance(&s, st) < o.tolerance {
            success_step = Some(t + 1);
        }
    }
    Outcome {
        success: success_step.is_some(),
        success_step,
        final_distance: distance(&s, st),
        initial_distance,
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

/// The encoder side of the planner: features per observed frame, the scan over them.
struct Observer<'a> {
    enc: &'a VideoSaur,
    size: usize,
    device: Device,
    features: Vec<Tensor>,
}

impl Observer<'_> {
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

#[allow(clippy::too_many_arguments)]
fn run_planner(
    o: &ClosedLoopOptions,
    c: &Checkpoint,
    enc: &VideoSaur,
    m: &Manifest,
    st: &EpisodeSetup,
    e: usize,
    device: &Device,
    mut strip: Option<&mut Vec<StripFrame>>,
) -> Result<(Outcome, usize)> {
    let cfg = &c.model.cfg;
    let (block, adim) = (cfg.action_block, cfg.action_dim);
    ensure!(
        adim == 7,
        "{}: the synthetic world takes 7-dim actions, the predictor {adim}",
        c.path.display()
    );
    let width = cfg.action_width();
    let h = o.cem.horizon;
    let mut obs = Observer {
        enc,
        size: o.image_size,
        device: device.clone(),
        features: vec![],
    };
    let noise = seeded_normal(
        o.seed.wrapping_add(e as u64),
        &[1, enc.cfg.num_slots, enc.cfg.slot_dim],
        device,
    )?;
    let slots0 = enc.initial_slots(&noise)?;
    let norm_proprio = |p: [f64; 8]| -> Result<Tensor> {
        let raw = Tensor::from_vec(p.iter().map(|&x| x as f32).collect::<Vec<_>>(), 8, device)?;
        m.proprio_stats.normalise(&raw)
    };
    let mut goal_slots: Option<Tensor> = None;
    let mut s = st.scene.clone();
    let initial_distance = distance(&s, st);
    obs.observe(&s)?;
    let (mut t, mut plans, mut success_step) = (0usize, 0usize, None);
    let mut warm: Option<Vec<f32>> = None;
    while t < o.budget {
        let cur = obs.current(&slots0)?;
        // with subgoals, the demo's scene one horizon after step t (its last past the end)
        let subgoal = o
            .subgoals
            .then(|| &st.demo[(t + h * block).min(st.demo.len() - 1)]);
        // the final frame is encoded at the first plan, a subgoal at every plan
        if goal_slots.is_none() || subgoal.is_some() {
            let features = match subgoal {
                Some(g) => obs.features_of(&g.render_agentview(o.image_size))?,
                None => obs.features_of(&st.goal_image)?,
            };
            // the goal's slot attention starts from the current slots (C-JEPA's prev_slot)
            let (g, _, _) = enc.scan(&cur.unsqueeze(0)?, &features.unsqueeze(0)?.unsqueeze(0)?)?;
            goal_slots = Some(g.get(0)?.get(0)?);
        }
        let history = PlanHistory {
            slots: cur.unsqueeze(0)?,
            actions: None,
            proprio: cfg
                .proprio
                .then(|| -> Result<Tensor> { Ok(norm_proprio(synth::proprio(&s))?.unsqueeze(0)?) })
                .transpose()?,
        };
        let goal = Goal {
            slots: goal_slots.clone().expect("set above"),
            proprio: cfg
                .proprio
                .then(|| norm_proprio(subgoal.map_or(st.goal_proprio, synth::proprio)))
                .transpose()?,
        };
        let cost = PlanCost::new(&c.model, &history, &goal, h, o.cost)?;
        let copts = CemOptions {
            width,
            seed: o
                .seed
                .wrapping_mul(31)
                .wrapping_add((e * 1000 + plans) as u64),
            ..o.cem.clone()
        };
        let p = plan(&cost, &copts, warm.as_deref(), o.batch, false)?;
        plans += 1;
        let raw = denormalise(&p.cem.mean, &m.action_stats)?;
        let mut frame = strip.as_ref().map(|_| {
            // the planned gripper path: the raw translations integrated as the simulator does
            let (mut x, mut y) = (s.gripper[0], s.gripper[1]);
            let mut pts = vec![synth::agentview_pixel(x, y, s.gripper[2], o.image_size)];
            for st_ in raw.chunks(adim) {
                x += synth::ACTION_POS_SCALE * (st_[0] as f64).clamp(-1.0, 1.0);
                y += synth::ACTION_POS_SCALE * (st_[1] as f64).clamp(-1.0, 1.0);
                pts.push(synth::agentview_pixel(x, y, s.gripper[2], o.image_size));
            }
            StripFrame {
                image: s.render_agentview(o.image_size),
                planned: pts,
                executed: vec![],
            }
        });
        'blocks: for b in 0..o.receding {
            for k in 0..block {
                if t >= o.budget {
                    break 'blocks;
                }
                let row = &raw[(b * block + k) * adim..(b * block + k + 1) * adim];
                let a: [f64; 7] = std::array::from_fn(|i| row[i] as f64);
                s.step(&a);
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
            obs.observe(&s)?;
        }
        if let (Some(f), Some(v)) = (frame, strip.as_mut()) {
            v.push(f);
        }
        warm = Some(shift_warm_start(&p.cem.mean, width, o.receding));
    }
    Ok((
        Outcome {
            success: success_step.is_some(),
            success_step,
            final_distance: distance(&s, st),
            initial_distance,
        },
        plans,
    ))
}

pub struct ClosedLoopOutput {
    pub json: Value,
    pub markdown: String,
}

pub fn run(o: &ClosedLoopOptions, device: &Device) -> Result<ClosedLoopOutput> {
    check_options(o)?;
    let m = Manifest::open(&o.slots)?;
    let mut enc = VideoSaur::load(&o.encoder, device)?;
    enc.set_precision(o.dtype);
    let enc_sha = sha256_file(&o.encoder)?;
    ensure!(
        enc.cfg.num_slots == m.num_slots && enc.cfg.slot_dim == m.slot_dim,
        "{}: the encoder makes {} slots of {}, {} holds {} of {}",
        o.encoder.display(),
        enc.cfg.num_slots,
        enc.cfg.slot_dim,
        m.path.display(),
        m.num_slots,
        m.slot_dim
    );
    if m.raw.get("encoder_sha256").and_then(Value::as_str) != Some(enc_sha.as_str()) {
        tracing::warn!(
            "{}: not the encoder {} was extracted with; the predictors see slots of another encoder",
            o.encoder.display(),
            m.path.display()
        );
    }
    let cks = load_checkpoints(&o.predictors, &m, device, o.dtype)?;
    let setups: Vec<EpisodeSetup> = (0..o.episodes).map(|e| setup(o, e)).collect();
    let config = json!({
        "episodes": o.episodes, "tasks": o.tasks, "demo_steps": o.demo_steps, "budget": o.budget,
        "tolerance_m": o.tolerance, "image_size": o.image_size, "receding_blocks": o.receding,
        "dtype": o.dtype.name(), "matmul_kernel": o.dtype.kernel_name(device),
        "cem": o.cem, "cost": o.cost, "seed": o.seed, "bootstrap_resamples": o.bootstrap,
        "episode_seed": "ChaCha8 seeded with (seed + episode) * 0x9E3779B97F4A7C15, stream 0: scene and goal demo, 1: expert noise, 2: random actions",
        "plan_seed": "seed * 31 + episode * 1000 + plan index",
        "slot_init_seed": "seed + episode",
        "success": "the task's object within tolerance of its position at the end of the goal demo, at any step",
        "goal": if o.subgoals {
            "subgoals: each plan's goal is the demo's frame one horizon (horizon x action_block steps) after the current step, its final frame past the end"
        } else {
            "the demo's final frame, encoded once"
        },
    });
    std::fs::create_dir_all(&o.out)
        .with_context(|| format!("{}: cannot create", o.out.display()))?;
    crate::util::remove_dead_temps(&o.out);
    // what a planner's episode depends on: every setting above (not --batch or the threads,
    // which change no number), the encoder, the slots' manifest and each checkpoint
    let fingerprint = {
        let key = json!({
            "config": config, "encoder_sha256": enc_sha, "manifest_sha256": m.sha256,
            "checkpoints": cks.iter().map(|c| c.sha256.clone()).collect::<Vec<_>>(),
        });
        crate::util::hex(&<sha2::Sha256 as sha2::Digest>::digest(
            key.to_string().as_bytes(),
        ))
    };
    let mut done = EpisodeLog::open(&o.out.join(EPISODE_LOG), &fingerprint)?;
    let total = (o.episodes * (2 + cks.len())) as u64;
    let (bar, _shown) = crate::progress::bar(
        total,
        "{bar:40} {pos}/{len} episodes {eta} {msg}",
        o.progress,
    );
    let mut outcomes: Vec<(String, Vec<Outcome>, Vec<usize>)> = vec![];
    let mut expert = vec![];
    let mut random = vec![];
    for (e, st) in setups.iter().enumerate() {
        // the expert restarts from the same scene with its own noise stream
        let mut rng = episode_rng(o.seed, e, 0);
        let (_, mut pol) = synth::task_setup(st.task, &mut rng);
        let mut noise = episode_rng(o.seed, e, 1);
        expert.push(run_policy(o, st, |s| pol.act(s, &mut noise)));
        let mut rr = episode_rng(o.seed, e, 2);
        random.push(run_policy(o, st, |_| random_action(&mut rr)));
        bar.inc(2);
    }
    outcomes.push(("scripted expert".into(), expert, vec![]));
    outcomes.push(("random actions".into(), random, vec![]));
    let mut strip = vec![];
    for (ci, c) in cks.iter().enumerate() {
        let (mut v, mut plans) = (vec![], vec![]);
        for (e, st) in setups.iter().enumerate() {
            bar.set_message(format!("{} episode {e}", c.name));
            let want_strip = ci == 0 && e == o.strip_episode;
            // an episode finished before a kill is read back, but for the strip's, whose
            // frames are not kept (the same episode again gives the same outcome)
            let (out, n) = match done.get(ci, e).filter(|_| !want_strip) {
                Some(finished) => finished,
                None => {
                    let (out, n) = run_planner(
                        o,
                        c,
                        &enc,
                        &m,
                        st,
                        e,
                        device,
                        want_strip.then_some(&mut strip),
                    )
                    .with_context(|| format!("{}: episode {e}", c.path.display()))?;
                    done.append(ci, e, &out, n)?;
                    (out, n)
                }
            };
            v.push(out);
            plans.push(n);
            bar.inc(1);
        }
        outcomes.push((c.name.clone(), v, plans));
    }
    bar.finish_and_clear();
    let bseed = |tag: u64| o.seed.wrapping_mul(1_000_003).wrapping_add(tag);
    let est: Vec<(String, Estimate, Estimate, [usize; 2])> = outcomes
        .iter()
        .enumerate()
        .map(|(i, (name, v, _))| {
            let s: Vec<f64> = v.iter().map(|x| x.success as u8 as f64).collect();
            let d: Vec<f64> = v.iter().map(|x| x.final_distance).collect();
            let moved = |sign: f64| {
                v.iter()
                    .filter(|x| sign * (x.initial_distance - x.final_distance) > CLOSER_BY)
                    .count()
            };
            (
                name.clone(),
                bootstrap_mean(&s, o.bootstrap, bseed(2 * i as u64)),
                bootstrap_mean(&d, o.bootstrap, bseed(2 * i as u64 + 1)),
                [moved(1.0), moved(-1.0)],
            )
        })
        .collect();
    // Episodes whose object already lies within the radius count as successes for every policy,
    // acting or not: the success rates are read against this floor.
    let solved_at_start = outcomes.first().map_or(0, |(_, v, _)| {
        v.iter()
            .filter(|x| x.initial_distance < o.tolerance)
            .count()
    });
    let json = json!({
        "report": REPORT_PLAN_CLOSED_LOOP,
        "solved_at_start": solved_at_start,
        "ljepa_version": env!("CARGO_PKG_VERSION"),
        "config": config,
        "inputs": {
            "encoder": {"file": o.encoder.display().to_string(), "sha256": enc_sha, "config": enc.cfg},
            "slots_dir": m.dir.display().to_string(), "manifest_sha256": m.sha256,
            "manifest_encoder_sha256": m.raw.get("encoder_sha256"),
        },
        "checkpoints": cks.iter().map(|c| json!({"name": c.name, "file": c.path.display().to_string(), "sha256": c.sha256, "step": c.step, "config": c.config})).collect::<Vec<_>>(),
        "episodes": setups.iter().map(|s| json!({"task": s.task, "target": s.target, "goal_pos": s.goal_pos})).collect::<Vec<_>>(),
        "results": est.iter().map(|(n, s, d, c)| json!({"policy": n, "success_rate": s, "final_distance_m": d, "closer_episodes": c[0], "farther_episodes": c[1]})).collect::<Vec<_>>(),
        "closer_by_m": CLOSER_BY,
        "outcomes": outcomes.iter().map(|(n, v, p)| json!({"policy": n, "episodes": v, "plans": p})).collect::<Vec<_>>(),
    });
    let mut md = format!(
        "# Closed-loop planning in the synthetic world\n\n{} episodes over {} tasks, budget {} steps, success radius {} m; CEM {} × {}, {} elites, horizon {}, {} block(s) executed per plan; goal: {}. Means with 95 % bootstrap intervals.\n\n| policy | success rate | final distance (m) | brought closer | pushed away |\n|---|---|---|---|---|\n",
        o.episodes, o.tasks, o.budget, o.tolerance, o.cem.samples, o.cem.iterations, o.cem.elites, o.cem.horizon, o.receding,
        if o.subgoals { "the demo's frame one horizon ahead (subgoals)" } else { "the demo's final frame" }
    );
    for (n, s, d, c) in &est {
        md.push_str(&format!(
            "| {n} | {:.3} [{:.3}, {:.3}] | {:.4} [{:.4}, {:.4}] | {} of {} | {} |\n",
            s.mean, s.lo, s.hi, d.mean, d.lo, d.hi, c[0], o.episodes, c[1]
        ));
    }
    md.push_str(&format!(
        "\n{solved_at_start} of {} episodes start with the task's object already within the radius: a success for any policy, acting or not. Brought closer (pushed away): the object ends more than {} mm nearer its goal (farther from it) than it started.\n",
        o.episodes,
        CLOSER_BY * 1e3
    ));
    let mut text = serde_json::to_string_pretty(&json)?;
    text.push('\n');
    write_bytes_atomic(&o.out.join("closed_loop.json"), text.as_bytes())?;
    write_bytes_atomic(&o.out.join("closed_loop.md"), md.as_bytes())?;
    draw_strip(
        &o.out.join("closed_loop_episode.png"),
        &strip,
        &setups[o.strip_episode],
        o.image_size,
    )?;
    // the report holds every outcome now; a later run starts afresh (a new binary may plan
    // differently)
    done.remove()?;
    Ok(ClosedLoopOutput { json, markdown: md })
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
        crate::util::crash_point(&format!("appended:{EPISODE_LOG}"));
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
    let tmp = crate::util::temp_path(path).with_extension("png");
    let res = (|| -> Result<()> {
        let root = BitMapBackend::new(&tmp, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
        let panel = |i: usize, img: &[u8], label: &str| -> Result<(i32, i32)> {
            let (x0, y0) = ((pad + i * (size + pad)) as i32, pad as i32);
            for v in 0..size {
                for u in 0..size {
                    let p = &img[(v * size + u) * 3..(v * size + u) * 3 + 3];
                    root.draw_pixel((x0 + u as i32, y0 + v as i32), &RGBColor(p[0], p[1], p[2]))
                        .map_err(|e| anyhow::anyhow!("{e}"))?;
                }
            }
            root.draw(&Text::new(
                label.to_string(),
                (x0, y0 + size as i32 + 2),
                ("sans-serif", 12).into_font(),
            ))
            .map_err(|e| anyhow::anyhow!("{e}"))?;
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
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            root.draw(&PathElement::new(pts(&f.executed), RED.stroke_width(2)))
                .map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        panel(frames.len(), &st.goal_image, "goal")?;
        root.present().map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok(())
    })();
    res.with_context(|| format!("{}: cannot draw", path.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("{}: cannot rename into place", path.display()))
}
