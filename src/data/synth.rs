//! Synthetic LIBERO demo files: a procedural tabletop in which a gripper, moved by OSC_POSE-like
//! delta actions, pushes coloured objects. The files follow the released schema exactly
//! (docs/libero.md §2 and §7: every key, dtype and attribute, contiguous datasets, images upside
//! down, `demo_10` listing before `demo_2`), so they serve as the embedded demo data and as the
//! test data of the reader and the extractor. Because the objects only move when the gripper
//! pushes them, the future frames really depend on the actions. What each frame shows (the
//! renderer's own pixel ownership, object and gripper states) goes to a ground-truth side file
//! beside each task file (`truth.rs`), never into it.
//!
//! Over 600 lines on purpose: the scene, its renderer and the writer of the released schema change
//! together (a new object state is a new rendered feature and a new `obs` key), and about half the
//! file is that writer, key by key as docs/libero.md lists them.

use std::path::{Path, PathBuf};

use crate::error::{ensure, Context, Result};
use hdf5::types::{FixedAscii, TypeDescriptor};
use ndarray::{Array1, Array2, Array3, Array4};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::libero::{task_table, TaskInfo};
use super::truth::{truth_path, write_truth_file, ObjectShape, TruthDemo, TruthObject};
use crate::io::h5::{scalar_attr, untimed_group, vlen_str_attr};
use crate::io::write_atomic;

/// Half-extent of the table (m); the gripper and objects stay inside it.
const TABLE: f64 = 0.3;
/// Metres per unit of normalised translation action per step (OSC_POSE scales [-1, 1] to
/// ±0.05 m of commanded motion; the arm reaches a fraction of that in one 20 Hz step).
const POS_SCALE: f64 = 0.02;
const YAW_SCALE: f64 = 0.05;
/// Finger travel per step towards open (0.04) or closed (0).
const FINGER_RATE: f64 = 0.008;
/// Finger opening (m) when wide open, as far as they go.
pub const FINGER_OPEN: f64 = 0.04;
/// Height (m above the table) below which the fingers touch objects.
const CONTACT_Z: f64 = 0.04;
/// World z of the table surface (LIBERO's tables sit around 0.9 m).
const TABLE_Z: f64 = 0.9;
/// Object footprint radii (m) and the gripper's size, scaled for the 196-px slot encoder: at the
/// encoder's 14 × 14 patches one patch is 9.1 px of a 128-px frame, so an object must span a few
/// patches for its mask to be resolvable at all (docs/models.md §2.6).
const OBJECT_SCALE: f64 = 1.7;
const GRIPPER_SCALE: f64 = 1.8;

const PALETTE: [[u8; 3]; 6] = [
    [200, 40, 40],
    [40, 160, 60],
    [40, 80, 200],
    [220, 190, 30],
    [230, 120, 20],
    [140, 50, 170],
];
/// The upright image has a wall at the top and a window in the top-left corner; tests use the
/// window to tell a vertical flip from a 180° rotation.
pub const WINDOW_RGB: [u8; 3] = [150, 200, 240];
/// The wall's colour, filling the upright image's top rows above the table's far edge.
pub const WALL_RGB: [u8; 3] = [190, 185, 175];
/// The fingers and palm, unshaded, in both cameras.
pub const GRIPPER_RGB: [u8; 3] = [60, 60, 70];
// the ground-truth mask ids belong to the side file's format (truth.rs); re-exported for the
// renderer's readers
pub use super::truth::{BACKGROUND_ID, GRIPPER_ID};

/// One pushable object on the table; it moves only when the gripper or another object pushes it.
#[derive(Debug, Clone)]
pub struct Object {
    /// Centre on the table (table frame, m).
    pub pos: [f64; 2],
    /// Footprint radius (m), already scaled by `OBJECT_SCALE`.
    pub radius: f64,
    /// Base colour, from the palette in placement order; the renderer shades it.
    pub color: [u8; 3],
    /// Drawn as a square rather than a disc (`Scene::random` makes every second object one).
    pub square: bool,
}

/// The simulated state: gripper pose, finger opening, objects.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Gripper x, y (table frame, m) and z (fingertip height above the table, m).
    pub gripper: [f64; 3],
    /// Gripper rotation about the vertical (rad), after pointing down (`ee_quat_xyzw`); the
    /// experts steer it back to 0.
    pub yaw: f64,
    /// One finger's joint position, 0 (closed) … 0.04 (open); the other is its negative.
    pub finger: f64,
    /// The objects, in drawing order: `objects[k]` has mask id k + 1.
    pub objects: Vec<Object>,
    /// Simulated time (s): 0.05 per 20 Hz step, stored as the first entry of `flat_state`.
    pub time: f64,
}

impl Scene {
    /// A scene with `n` objects placed without overlap, from `rng`.
    pub fn random(n: usize, rng: &mut ChaCha8Rng) -> Self {
        let mut objects: Vec<Object> = vec![];
        let mut k = 0;
        while objects.len() < n {
            let radius = OBJECT_SCALE * rng.random_range(0.035..0.05);
            let pos = [rng.random_range(-0.18..0.18), rng.random_range(-0.18..0.18)];
            let ok = objects
                .iter()
                .all(|o| dist(o.pos, pos) > o.radius + radius + 0.03);
            k += 1;
            if ok || k > 1000 {
                objects.push(Object {
                    pos,
                    radius,
                    color: PALETTE[objects.len() % PALETTE.len()],
                    square: objects.len() % 2 == 1,
                });
            }
        }
        Self {
            gripper: [
                rng.random_range(-0.1..0.1),
                rng.random_range(-0.25..-0.15),
                0.15,
            ],
            yaw: rng.random_range(-0.3..0.3),
            finger: FINGER_OPEN,
            objects,
            time: 0.0,
        }
    }

    /// One 20 Hz control step under action `a` = [dx, dy, dz, drx, dry, drz, g] (first six in
    /// [-1, 1], g = -1 open / +1 close). Only z rotation is simulated.
    pub fn step(&mut self, a: &[f64; 7]) {
        let g = &mut self.gripper;
        g[0] = (g[0] + POS_SCALE * a[0].clamp(-1.0, 1.0)).clamp(-TABLE + 0.02, TABLE - 0.02);
        g[1] = (g[1] + POS_SCALE * a[1].clamp(-1.0, 1.0)).clamp(-TABLE + 0.02, TABLE - 0.02);
        g[2] = (g[2] + POS_SCALE * a[2].clamp(-1.0, 1.0)).clamp(0.005, 0.25);
        self.yaw += YAW_SCALE * a[5].clamp(-1.0, 1.0);
        let target = if a[6] > 0.0 { 0.0 } else { FINGER_OPEN };
        self.finger += (target - self.finger).clamp(-FINGER_RATE, FINGER_RATE);
        if self.gripper[2] < CONTACT_Z {
            let gp = [self.gripper[0], self.gripper[1]];
            let gr = self.gripper_radius();
            for o in &mut self.objects {
                push_apart(&mut o.pos, gp, o.radius + gr);
            }
        }
        // objects push each other (a few relaxation passes are enough at these speeds)
        for _ in 0..3 {
            for i in 0..self.objects.len() {
                for j in i + 1..self.objects.len() {
                    let (a, b) = self.objects.split_at_mut(j);
                    let (oi, oj) = (&mut a[i], &mut b[0]);
                    let min = oi.radius + oj.radius;
                    let d = dist(oi.pos, oj.pos);
                    if d < min && d > 1e-9 {
                        let n = [(oj.pos[0] - oi.pos[0]) / d, (oj.pos[1] - oi.pos[1]) / d];
                        let h = 0.5 * (min - d);
                        oi.pos = [oi.pos[0] - n[0] * h, oi.pos[1] - n[1] * h];
                        oj.pos = [oj.pos[0] + n[0] * h, oj.pos[1] + n[1] * h];
                    }
                }
            }
        }
        for o in &mut self.objects {
            let lim = TABLE - o.radius;
            o.pos = [o.pos[0].clamp(-lim, lim), o.pos[1].clamp(-lim, lim)];
        }
        self.time += 0.05;
    }

    /// Footprint radius of the fingers: wider when open.
    pub fn gripper_radius(&self) -> f64 {
        GRIPPER_SCALE * (0.015 + 0.5 * self.finger)
    }

    /// End-effector position in the world frame.
    pub fn ee_pos(&self) -> [f64; 3] {
        [self.gripper[0], self.gripper[1], TABLE_Z + self.gripper[2]]
    }

    /// robosuite quaternion (x, y, z, w): pointing down (π about x), then yaw about z.
    pub fn ee_quat_xyzw(&self) -> [f64; 4] {
        let (c, s) = ((self.yaw / 2.0).cos(), (self.yaw / 2.0).sin());
        [c, s, 0.0, 0.0]
    }

    /// robosuite's `quat2axisangle`: axis × 2·acos(w).
    pub fn ee_axis_angle(&self) -> [f64; 3] {
        let q = self.ee_quat_xyzw();
        let w = q[3].clamp(-1.0, 1.0);
        let den = (1.0 - w * w).sqrt();
        if den < 1e-12 {
            return [0.0; 3];
        }
        let angle = 2.0 * w.acos();
        [q[0] * angle / den, q[1] * angle / den, q[2] * angle / den]
    }

    /// A plausible Panda joint configuration for the current pose (a smooth made-up map; the
    /// toolkit never reads joints, the schema only needs them present and consistent).
    pub fn joints(&self) -> [f64; 7] {
        let [x, y, z] = self.gripper;
        let r = (x * x + (y + 0.5) * (y + 0.5)).sqrt();
        [
            x.atan2(y + 0.5),
            0.2 + 1.2 * (r - 0.5) - 0.8 * z,
            0.0,
            -2.2 + 1.5 * (r - 0.3) + 0.5 * z,
            0.0,
            2.0 + 0.6 * z,
            self.yaw + std::f64::consts::FRAC_PI_4,
        ]
    }

    /// Flattened state of width `s`: [time, qpos(joints, fingers, object poses), qvel], padded
    /// with zeros (static fixtures) to the scene's width.
    pub fn flat_state(&self, s: usize) -> Vec<f64> {
        let mut v = vec![self.time];
        v.extend(self.joints());
        v.extend([self.finger, -self.finger]);
        for o in &self.objects {
            v.extend([o.pos[0], o.pos[1], TABLE_Z + o.radius, 1.0, 0.0, 0.0, 0.0]);
        }
        v.resize(s, 0.0);
        v
    }

    /// The agent-view camera image, upright, [size, size, 3] u8.
    pub fn render_agentview(&self, size: usize) -> Vec<u8> {
        self.render_agentview_labelled(size).0
    }

    /// The agent-view image and, for every pixel, the id of what the renderer drew there last
    /// ([size, size] u8, upright like the image): [`BACKGROUND_ID`] for table, wall, window, floor
    /// and shadows, `k + 1` for `objects[k]`, [`GRIPPER_ID`] for the fingers and palm. The ids
    /// are assigned where the colours are, in the same painter's order, so occlusion (a later
    /// object over an earlier one, the fingers over everything) is the image's own.
    pub fn render_agentview_labelled(&self, size: usize) -> (Vec<u8>, Vec<u8>) {
        assert!(
            self.objects.len() < GRIPPER_ID as usize,
            "object ids must stay below the gripper's id"
        );
        let k = size as f64 / 128.0;
        let mut img = vec![0u8; size * size * 3];
        let mut owners = vec![BACKGROUND_ID; size * size];
        let top = 20.0 * k; // rows above are wall
        let depth = 104.0 * k;
        // pseudo-perspective: the far edge (y = +TABLE) is narrower than the near edge
        let to_world = |u: f64, v: f64| -> (f64, f64, f64) {
            let fy = ((v - top) / depth).clamp(0.0, 1.0); // 0 far … 1 near
            let y = TABLE - fy * 2.0 * TABLE;
            let scale = (0.8 + 0.2 * fy) * size as f64 / (2.0 * TABLE) * 0.95;
            let x = (u - size as f64 / 2.0) / scale;
            (x, y, scale)
        };
        let to_image = |x: f64, y: f64, z: f64| -> (f64, f64, f64) {
            let fy = (TABLE - y) / (2.0 * TABLE);
            let scale = (0.8 + 0.2 * fy) * size as f64 / (2.0 * TABLE) * 0.95;
            let (u, v) = agentview_pixel(x, y, z, size);
            (u, v, scale)
        };
        let (gu, gv, gs) = to_image(self.gripper[0], self.gripper[1], self.gripper[2]);
        let gs = GRIPPER_SCALE * gs;
        let gap = (0.012 + self.finger) * gs;
        let finger_w = 0.012 * gs;
        let finger_h = 0.03 * gs;
        let (ca, sa) = (self.yaw.cos(), self.yaw.sin());
        for v in 0..size {
            for u in 0..size {
                let (uf, vf) = (u as f64 + 0.5, v as f64 + 0.5);
                let mut c: [f64; 3];
                let mut owner = BACKGROUND_ID;
                if vf < top {
                    c = WALL_RGB.map(|x| x as f64);
                    if uf < 20.0 * k && vf > 2.0 * k && vf < 14.0 * k && uf > 3.0 * k {
                        c = WINDOW_RGB.map(|x| x as f64);
                    }
                } else {
                    let (x, y, _) = to_world(uf, vf);
                    if x.abs() > TABLE {
                        c = [90.0, 80.0, 70.0];
                    } else {
                        // wood: base colour with grain stripes along x
                        let grain = 0.5 + 0.5 * (y * 90.0 + (x * 7.0).sin()).sin();
                        c = [
                            170.0 + 20.0 * grain,
                            130.0 + 15.0 * grain,
                            90.0 + 10.0 * grain,
                        ];
                        // gripper shadow, larger and fainter when high
                        let sr = self.gripper_radius() + 0.3 * self.gripper[2];
                        let sd = dist([x, y], [self.gripper[0], self.gripper[1]]);
                        if sd < sr {
                            let f = 1.0 - 0.35 * (1.0 - self.gripper[2] / 0.3);
                            c = c.map(|x| x * f);
                        }
                        for (id, o) in (1..).zip(&self.objects) {
                            let dx = x - o.pos[0];
                            let dy = y - o.pos[1];
                            let inside = if o.square {
                                dx.abs() < o.radius * 0.9 && dy.abs() < o.radius * 0.9
                            } else {
                                dx * dx + dy * dy < o.radius * o.radius
                            };
                            if inside {
                                // light from the top left: brighter on that side
                                let shade =
                                    0.85 + 0.3 * ((-dx - dy) / (2.0 * o.radius)).clamp(-0.5, 0.5);
                                c = o.color.map(|x| (x as f64 * shade).min(255.0));
                                owner = id;
                            }
                        }
                    }
                }
                // gripper fingers, drawn in image space above the table (rotated by yaw)
                let (du, dv) = (uf - gu, vf - gv);
                let (ru, rv) = (ca * du + sa * dv, -sa * du + ca * dv);
                let in_finger =
                    (ru.abs() - gap).abs() < finger_w && rv > -finger_h && rv < 0.3 * finger_h;
                let in_palm =
                    ru.abs() < gap + finger_w && rv > -finger_h - 0.02 * gs && rv < -finger_h;
                if in_finger || in_palm {
                    c = GRIPPER_RGB.map(|x| x as f64);
                    owner = GRIPPER_ID;
                }
                let px = (v * size + u) * 3;
                for ch in 0..3 {
                    img[px + ch] = c[ch].round().clamp(0.0, 255.0) as u8;
                }
                owners[v * size + u] = owner;
            }
        }
        (img, owners)
    }

    /// The wrist camera: a zoomed top view centred on the gripper, fingers at the bottom.
    pub fn render_eye_in_hand(&self, size: usize) -> Vec<u8> {
        let mut img = vec![0u8; size * size * 3];
        let span = 0.12 + 0.4 * self.gripper[2];
        for v in 0..size {
            for u in 0..size {
                let x = self.gripper[0] + ((u as f64 + 0.5) / size as f64 - 0.5) * span;
                let y = self.gripper[1] - ((v as f64 + 0.5) / size as f64 - 0.5) * span;
                let mut c = if x.abs() > TABLE || y.abs() > TABLE {
                    [90u8, 80, 70]
                } else {
                    [180, 138, 95]
                };
                for o in &self.objects {
                    if dist([x, y], o.pos) < o.radius {
                        c = o.color;
                    }
                }
                let fu = (u as f64 / size as f64 - 0.5).abs();
                if v as f64 > 0.8 * size as f64 && (fu - 0.1 - self.finger * 3.0).abs() < 0.04 {
                    c = GRIPPER_RGB;
                }
                img[(v * size + u) * 3..(v * size + u) * 3 + 3].copy_from_slice(&c);
            }
        }
        img
    }
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Moves `p` out of the disc of radius `min` around `c`.
fn push_apart(p: &mut [f64; 2], c: [f64; 2], min: f64) {
    let d = dist(*p, c);
    if d < min {
        let n = if d > 1e-9 {
            [(p[0] - c[0]) / d, (p[1] - c[1]) / d]
        } else {
            [0.0, 1.0]
        };
        *p = [c[0] + n[0] * min, c[1] + n[1] * min];
    }
}

/// The scripted, noisy pushing policy: go behind the target object, descend, close the gripper
/// and push the object to the goal, then lift and open. Closed-loop on the object's position.
pub struct PushPolicy {
    /// The pushed object (index into the scene's objects).
    pub target: usize,
    /// Where the target object is pushed to (table frame, m).
    pub goal: [f64; 2],
    phase: u8,
    noise: Normal<f64>,
    /// Proportional gain of the translation actions (0.5: every LIBERO-named task's expert).
    gain: f64,
}

impl PushPolicy {
    /// The expert pushing `objects[target]` to `goal`, with the default gain 0.5 and action noise
    /// of standard deviation 0.12.
    pub fn new(target: usize, goal: [f64; 2]) -> Self {
        Self {
            target,
            goal,
            phase: 0,
            noise: Normal::new(0.0, 0.12).expect("valid normal"),
            gain: 0.5,
        }
    }

    /// The same expert with translation gain `gain` (1: it closes a gap of up to one step's
    /// travel in one step; the late-divergence family's, which has under half a demo to push).
    pub fn with_gain(mut self, gain: f64) -> Self {
        self.gain = gain;
        self
    }

    /// The next action for scene `s`, noise drawn from `rng`; advances the phase (approach,
    /// descend, push, lift) as the scene reaches each stage, and falls back to the approach
    /// when the object slides off the fingers.
    pub fn act(&mut self, s: &Scene, rng: &mut ChaCha8Rng) -> [f64; 7] {
        let o = &s.objects[self.target];
        let to_goal = [self.goal[0] - o.pos[0], self.goal[1] - o.pos[1]];
        let dg = (to_goal[0].hypot(to_goal[1])).max(1e-9);
        let dir = [to_goal[0] / dg, to_goal[1] / dg];
        let behind = o.radius + s.gripper_radius() + 0.01;
        let pre = [o.pos[0] - dir[0] * behind, o.pos[1] - dir[1] * behind];
        let g = s.gripper;
        let (target, grip) = match self.phase {
            0 => {
                if dist([g[0], g[1]], pre) < 0.015 {
                    self.phase = 1;
                }
                ([pre[0], pre[1], 0.10], -1.0)
            }
            1 => {
                if g[2] < 0.02 {
                    self.phase = 2;
                }
                ([pre[0], pre[1], 0.012], -1.0)
            }
            2 => {
                if dg < 0.02 {
                    self.phase = 3;
                }
                // aim a little past the object's near side, so the fingers keep contact
                let ahead = [
                    o.pos[0] - dir[0] * (behind - 0.02),
                    o.pos[1] - dir[1] * (behind - 0.02),
                ];
                // re-approach from behind when the object has slid off to the side
                if dist([g[0], g[1]], pre) > 0.06 {
                    self.phase = 0;
                }
                ([ahead[0], ahead[1], 0.012], 1.0)
            }
            _ => ([g[0], g[1], 0.15], -1.0),
        };
        let mut a = [0.0; 7];
        for i in 0..3 {
            a[i] = ((target[i] - g[i]) / POS_SCALE * self.gain + self.noise.sample(rng))
                .clamp(-1.0, 1.0);
        }
        a[3] = (0.3 * self.noise.sample(rng)).clamp(-1.0, 1.0);
        a[4] = (0.3 * self.noise.sample(rng)).clamp(-1.0, 1.0);
        a[5] = (-s.yaw + 0.5 * self.noise.sample(rng)).clamp(-1.0, 1.0);
        a[6] = grip;
        a
    }
}

/// One recorded demo, in the released time alignment (docs/libero.md §2.4): `states[t]` before
/// `actions[t]`, every `obs[t]` after it (or before it, for OpenVLA-style files).
#[derive(Debug, Clone)]
pub struct SynthDemo {
    /// The demo's number: `demo_<index>` in the task file (gaps in OpenVLA-style files).
    pub index: usize,
    /// One action per step `[T]` of [dx, dy, dz, drx, dry, drz, g] (see `Scene::step`).
    pub actions: Vec<[f64; 7]>,
    /// The flattened simulator state before each action `[T]`, each of the task's state width
    /// (`Scene::flat_state`).
    pub states: Vec<Vec<f64>>,
    /// `robot_states` per frame `[T]`: the two finger joints, end-effector position (m) and
    /// quaternion (x, y, z, w).
    pub robot_states: Vec<[f64; 9]>,
    /// Agent-view frames `[T,H,W,3]` u8, flat, stored row order (upside down, OpenGL's).
    pub agentview: Vec<u8>,
    /// Eye-in-hand frames `[T,H,W,3]` u8, flat, upside down like `agentview`.
    pub eye_in_hand: Vec<u8>,
    /// End-effector position per frame, world frame (m).
    pub ee_pos: Vec<[f64; 3]>,
    /// End-effector orientation per frame, axis-angle (rad), robosuite's `quat2axisangle`.
    pub ee_ori: Vec<[f64; 3]>,
    /// The two finger joints per frame (m): the opening and its negative.
    pub gripper: Vec<[f64; 2]>,
    /// The made-up Panda arm joints per frame (`Scene::joints`), present for the schema only.
    pub joints: Vec<[f64; 7]>,
    /// What each observation shows (masks, object and gripper states), for the side file;
    /// row t describes the scene of `agentview[t]`.
    pub truth: TruthDemo,
}

/// The ground truth of one demo, frame by frame, as [`observe`] records it.
#[derive(Default)]
struct TruthFrames {
    masks: Vec<u8>,
    object_pos: Vec<f64>,
    gripper_pos: Vec<f64>,
    gripper_yaw: Vec<f64>,
    gripper_finger: Vec<f64>,
}

impl TruthFrames {
    fn finish(self, index: usize, objects: &[Object], size: usize) -> TruthDemo {
        let t = self.gripper_yaw.len();
        let k = objects.len();
        TruthDemo {
            index,
            mask: Array3::from_shape_vec((t, size, size), self.masks).expect("T masks"),
            objects: (1..)
                .zip(objects)
                .map(|(id, o)| TruthObject {
                    id,
                    radius: o.radius,
                    color: o.color,
                    shape: if o.square {
                        ObjectShape::Square
                    } else {
                        ObjectShape::Disc
                    },
                })
                .collect(),
            object_pos: Array3::from_shape_vec((t, k, 3), self.object_pos).expect("T×K positions"),
            gripper_pos: Array2::from_shape_vec((t, 3), self.gripper_pos).expect("T positions"),
            gripper_yaw: Array1::from_vec(self.gripper_yaw),
            gripper_finger: Array1::from_vec(self.gripper_finger),
        }
    }
}

impl SynthDemo {
    /// A demo of no steps yet, which the simulation loops fill step by step.
    fn empty(index: usize) -> Self {
        SynthDemo {
            index,
            actions: vec![],
            states: vec![],
            robot_states: vec![],
            agentview: vec![],
            eye_in_hand: vec![],
            ee_pos: vec![],
            ee_ori: vec![],
            gripper: vec![],
            joints: vec![],
            truth: TruthDemo::default(),
        }
    }

    /// Steps (actions) in the demo; one frame per step.
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    /// Whether the demo has no steps.
    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

/// Renders one observation (upright images are flipped into OpenGL row order, as stored) and
/// records its ground truth: the agent view's pixel owners, flipped with the image so that
/// mask and stored image share their rows, and the states the image was drawn from.
fn observe(d: &mut SynthDemo, truth: &mut TruthFrames, s: &Scene, size: usize) {
    let (mut a, owners) = s.render_agentview_labelled(size);
    let mut e = s.render_eye_in_hand(size);
    super::libero::apply_flip(&mut a, (1, size, size), super::libero::Flip::Vertical);
    super::libero::apply_flip(&mut e, (1, size, size), super::libero::Flip::Vertical);
    d.agentview.extend(a);
    d.eye_in_hand.extend(e);
    // the same vertical flip, on one byte per pixel
    truth
        .masks
        .extend(owners.chunks(size).rev().flatten().copied());
    for o in &s.objects {
        truth
            .object_pos
            .extend([o.pos[0], o.pos[1], TABLE_Z + o.radius]);
    }
    truth.gripper_pos.extend(s.ee_pos());
    truth.gripper_yaw.push(s.yaw);
    truth.gripper_finger.push(s.finger);
    let p = s.ee_pos();
    let q = s.ee_quat_xyzw();
    d.ee_pos.push(p);
    d.ee_ori.push(s.ee_axis_angle());
    d.gripper.push([s.finger, -s.finger]);
    d.joints.push(s.joints());
    d.robot_states.push([
        s.finger, -s.finger, p[0], p[1], p[2], q[0], q[1], q[2], q[3],
    ]);
}

/// The initial scene of a demo of task `task_idx` and its scripted expert: the task fixes how
/// many objects there are and which one goes where (`policy.target` to `policy.goal`); demos
/// vary the layout. The closed-loop planner (crate::planning::closed_loop) starts from here too.
pub fn task_setup(task_idx: usize, rng: &mut ChaCha8Rng) -> (Scene, PushPolicy) {
    let n_obj = 2 + task_idx % 3;
    let scene = Scene::random(n_obj, rng);
    let goal_angle = task_idx as f64 * 2.4;
    let goal = [0.15 * goal_angle.cos(), 0.15 * goal_angle.sin()];
    (scene, PushPolicy::new(task_idx % n_obj, goal))
}

/// The raw proprio of the scene as the demo files record it (docs/libero.md; the manifest's
/// `proprio_layout`): ee_pos(3) | ee_ori axis-angle(3) | gripper_states(2).
pub fn proprio(s: &Scene) -> [f64; 8] {
    let (p, o) = (s.ee_pos(), s.ee_axis_angle());
    [p[0], p[1], p[2], o[0], o[1], o[2], s.finger, -s.finger]
}

/// Pixel coordinates (u, v) of the table point (x, y, z) in the agent view of side `size`
/// (upright), the renderer's own projection.
pub fn agentview_pixel(x: f64, y: f64, z: f64, size: usize) -> (f64, f64) {
    let k = size as f64 / 128.0;
    let (top, depth) = (20.0 * k, 104.0 * k);
    let fy = (TABLE - y) / (2.0 * TABLE);
    let scale = (0.8 + 0.2 * fy) * size as f64 / (2.0 * TABLE) * 0.95;
    (
        size as f64 / 2.0 + x * scale,
        top + fy * depth - z * scale * 1.2,
    )
}

/// Metres of gripper motion per unit of translation action per step.
pub const ACTION_POS_SCALE: f64 = POS_SCALE;

/// Simulates one demo of `steps` steps for task `task_idx`.
pub fn simulate_demo(
    task_idx: usize,
    index: usize,
    steps: usize,
    state_dim: usize,
    image_size: usize,
    obs_before_action: bool,
    rng: &mut ChaCha8Rng,
) -> SynthDemo {
    let (mut scene, mut policy) = task_setup(task_idx, rng);
    let mut d = SynthDemo::empty(index);
    let mut truth = TruthFrames::default();
    for _ in 0..steps {
        d.states.push(scene.flat_state(state_dim));
        let a = policy.act(&scene, rng);
        record_step(
            &mut d,
            &mut truth,
            &mut scene,
            a,
            image_size,
            obs_before_action,
        );
    }
    // radius, colour and shape never change during a demo; positions are per frame
    d.truth = truth.finish(index, &scene.objects, image_size);
    d
}

/// One step of a demo in the file's time alignment: the action `a` applied to the scene, its
/// frame observed after it (the released schema) or before it (OpenVLA-style files), and the
/// action recorded. The caller records the state before choosing `a`.
fn record_step(
    d: &mut SynthDemo,
    truth: &mut TruthFrames,
    scene: &mut Scene,
    a: [f64; 7],
    image_size: usize,
    obs_before_action: bool,
) {
    if obs_before_action {
        observe(d, truth, scene, image_size);
    }
    scene.step(&a);
    if !obs_before_action {
        observe(d, truth, scene, image_size);
    }
    d.actions.push(a);
}

/// A task family: tasks written together whose demos with the same number share the scene and
/// the expert's first part, so that only what happens late tells the tasks apart
/// (docs/protocol.md §2.2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SynthFamily {
    /// Four tasks on a two-disc table (the red disc in a lane near the camera, the blue disc in
    /// one far from it): until the divergence step the expert goes to a staging pose above the
    /// middle of the two discs and hovers there, driven by a stream shared by the family; after
    /// it, each task pushes the red or the blue disc to the left or to the right.
    LateDivergence,
}

impl crate::util::Choice for SynthFamily {
    const CHOICES: &'static [(&'static str, Self)] = &[("late-divergence", Self::LateDivergence)];
}

/// The divergence step of a family demo, as a fraction of its length: steps `0..d` (their
/// actions, and the frames recorded after them) are the family's, shared by every task.
pub const DIVERGENCE_FRACTION: f64 = 0.55;
/// Objects on a late-divergence table: 0 the red disc, 1 the blue disc (the palette's first and
/// third colours, both discs).
pub const LATE_DIVERGENCE_OBJECTS: usize = 2;
/// The red disc's lane (table y, m): near the camera, the bottom of the agent view.
pub const LATE_DIVERGENCE_RED_LANE: (f64, f64) = (-0.19, -0.13);
/// The blue disc's lane (table y, m): far from the camera. The lanes are 0.18 m apart at least,
/// more than the sum of two footprint radii (at most 2 × 0.085), so a disc pushed along x never
/// touches the other one.
pub const LATE_DIVERGENCE_BLUE_LANE: (f64, f64) = (0.05, 0.11);
/// How far (m, along x) a late-divergence task pushes its object from where it is at the
/// divergence step; "left" is −x, to the left in the agent view.
pub const LATE_DIVERGENCE_PUSH: f64 = 0.09;
/// The family expert's translation gain after the divergence step ([`PushPolicy::with_gain`]).
const FAMILY_PUSH_GAIN: f64 = 1.0;
/// The staging pose's height above the table (m), the push policy's approach height.
const STAGING_Z: f64 = 0.10;

/// One task of a family: its file's task record (name, instruction), and what its expert does
/// after the divergence step.
#[derive(Debug, Clone)]
pub struct FamilyTask {
    /// The task's record in its file: suite, name (hence instruction), index, state width.
    pub info: TaskInfo,
    /// The pushed object (index into the scene's objects).
    pub target: usize,
    /// Displacement of the goal from the object's position at the divergence step (m).
    pub push: [f64; 2],
}

/// The tasks of `family`, in order (task k of the family has `info.idx == k`). The task names
/// follow LIBERO's `<SCENE>_<instruction>` pattern, so readers derive the instruction from the
/// file name as they do for released files.
pub fn family_tasks(family: SynthFamily) -> Vec<FamilyTask> {
    match family {
        SynthFamily::LateDivergence => [
            ("red_disc", 0, "left", -1.0),
            ("red_disc", 0, "right", 1.0),
            ("blue_disc", 1, "left", -1.0),
            ("blue_disc", 1, "right", 1.0),
        ]
        .iter()
        .enumerate()
        .map(|(k, &(object, target, side, sign))| {
            let task_name = format!("TABLETOP_SCENE1_push_the_{object}_to_the_{side}");
            FamilyTask {
                info: TaskInfo {
                    suite: "synth_late_divergence".into(),
                    idx: k,
                    language: format!("push the {} to the {side}", object.replace('_', " ")),
                    task_name,
                    // time, 7 joints, 2 fingers, 2 objects × 7, padded like a small LIBERO scene
                    state_dim: 45,
                },
                target,
                push: [sign * LATE_DIVERGENCE_PUSH, 0.0],
            }
        })
        .collect(),
    }
}

/// The divergence step of a family demo of `steps` steps: `round(DIVERGENCE_FRACTION × steps)`,
/// at least 1 and at most `steps`.
pub fn divergence_step(steps: usize) -> usize {
    ((steps as f64 * DIVERGENCE_FRACTION).round() as usize).clamp(1, steps.max(1))
}

fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// The seed of the stream shared by every task of `family` for demo `index` of `synth --seed
/// seed`: the demo's length, its layout and the expert's steps before the divergence step.
pub fn family_prefix_seed(seed: u64, family: SynthFamily, index: usize) -> u64 {
    let tag = match family {
        SynthFamily::LateDivergence => 0x1a7e_d17e_u64,
    };
    splitmix64(splitmix64(splitmix64(seed) ^ tag) ^ index as u64)
}

/// The seed of a family task's own stream (its expert's steps from the divergence step on, demo
/// after demo, as `task_stream_seed` is for the LIBERO-named tasks). Distinct from every
/// `task_stream_seed` (those are `seed · 1000003 + [0, 1090)`).
pub fn family_task_stream_seed(seed: u64, family: SynthFamily, task: &FamilyTask) -> u64 {
    let base = match family {
        SynthFamily::LateDivergence => 500_000,
    };
    seed.wrapping_mul(1_000_003)
        .wrapping_add(base + task.info.idx as u64)
}

/// One step of the family's shared expert: towards `target` at the push policy's gain and noise,
/// fingers open.
fn staging_action(
    s: &Scene,
    target: [f64; 3],
    noise: &Normal<f64>,
    rng: &mut ChaCha8Rng,
) -> [f64; 7] {
    let g = s.gripper;
    let mut a = [0.0; 7];
    for i in 0..3 {
        a[i] = ((target[i] - g[i]) / POS_SCALE * 0.5 + noise.sample(rng)).clamp(-1.0, 1.0);
    }
    a[3] = (0.3 * noise.sample(rng)).clamp(-1.0, 1.0);
    a[4] = (0.3 * noise.sample(rng)).clamp(-1.0, 1.0);
    a[5] = (-s.yaw + 0.5 * noise.sample(rng)).clamp(-1.0, 1.0);
    a[6] = -1.0;
    a
}

/// A late-divergence table: `Scene::random`'s gripper pose and sizes; object 0 the red disc, in
/// its lane near the camera, object 1 the blue disc, in its lane far from it
/// ([`LATE_DIVERGENCE_RED_LANE`], [`LATE_DIVERGENCE_BLUE_LANE`]), each at |x| < 0.1 m so that the
/// gripper can get behind it on either side and a push either way stays on the table. Which disc
/// a task pushes is then also where on the table the motion happens: on layouts drawn anywhere
/// (three objects, the first version) the other disc moved too in a third of the demos, and a head
/// trained on the demo encoder's slots learned the direction of the push but not which disc
/// (docs/protocol.md §2.2).
fn family_scene(rng: &mut ChaCha8Rng) -> Scene {
    let mut scene = Scene::random(LATE_DIVERGENCE_OBJECTS, rng);
    for (o, (color, lane)) in scene.objects.iter_mut().zip([
        (PALETTE[0], LATE_DIVERGENCE_RED_LANE),
        (PALETTE[2], LATE_DIVERGENCE_BLUE_LANE),
    ]) {
        o.color = color;
        o.square = false;
        o.pos = [
            rng.random_range(-0.1..0.1),
            rng.random_range(lane.0..lane.1),
        ];
    }
    scene
}

/// A simulated family demo and where its task's part began.
pub struct FamilyDemo {
    /// The demo itself, with its ground truth.
    pub demo: SynthDemo,
    /// Steps `0..divergence` come from the family's shared stream.
    pub divergence: usize,
    /// The pushed object's goal (table frame, m), fixed at the divergence step.
    pub goal: [f64; 2],
}

/// Simulates demo `index` of family task `task`: length, layout and the steps before the
/// divergence step from the family's stream of (seed, family, index), the rest from `task_rng`
/// (the task's own stream), so two tasks' demos of one index agree bit for bit up to the
/// divergence step.
#[allow(clippy::too_many_arguments)]
pub fn simulate_family_demo(
    family: SynthFamily,
    task: &FamilyTask,
    seed: u64,
    index: usize,
    (min_steps, max_steps): (usize, usize),
    image_size: usize,
    obs_before_action: bool,
    task_rng: &mut ChaCha8Rng,
) -> FamilyDemo {
    let mut shared = ChaCha8Rng::seed_from_u64(family_prefix_seed(seed, family, index));
    let steps = shared.random_range(min_steps..=max_steps);
    let mut scene = family_scene(&mut shared);
    let divergence = divergence_step(steps);
    let (a, b) = (scene.objects[0].pos, scene.objects[1].pos);
    let staging = [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1]), STAGING_Z];
    let noise = Normal::new(0.0, 0.12).expect("valid normal");
    let mut d = SynthDemo::empty(index);
    let mut truth = TruthFrames::default();
    let mut policy: Option<PushPolicy> = None;
    let mut goal = [0.0; 2];
    for t in 0..steps {
        d.states.push(scene.flat_state(task.info.state_dim));
        let a = if t < divergence {
            staging_action(&scene, staging, &noise, &mut shared)
        } else {
            let p = policy.get_or_insert_with(|| {
                let o = &scene.objects[task.target];
                let lim = TABLE - o.radius - 0.02;
                goal = [
                    (o.pos[0] + task.push[0]).clamp(-lim, lim),
                    (o.pos[1] + task.push[1]).clamp(-lim, lim),
                ];
                PushPolicy::new(task.target, goal).with_gain(FAMILY_PUSH_GAIN)
            });
            p.act(&scene, task_rng)
        };
        record_step(
            &mut d,
            &mut truth,
            &mut scene,
            a,
            image_size,
            obs_before_action,
        );
    }
    d.truth = truth.finish(index, &scene.objects, image_size);
    FamilyDemo {
        demo: d,
        divergence,
        goal,
    }
}

/// What `write_task_file` records of a family file: the family and each demo's divergence step.
struct FamilyFile {
    family: SynthFamily,
    divergence: std::collections::BTreeMap<usize, usize>,
}

/// `write_dataset` for `opts.family`: the family's first `opts.tasks` tasks, one file each under
/// `<suite>/<TASK>_demo.hdf5`, with their side files.
fn write_family(
    out: &Path,
    opts: &SynthOptions,
    family: SynthFamily,
    size: usize,
) -> Result<Vec<PathBuf>> {
    use crate::util::Choice;
    let tasks = family_tasks(family);
    ensure!(
        opts.tasks <= tasks.len(),
        "--tasks {}: the {} family has {} tasks",
        opts.tasks,
        family.name(),
        tasks.len()
    );
    let mut files = vec![];
    for task in &tasks[..opts.tasks] {
        let mut rng = ChaCha8Rng::seed_from_u64(family_task_stream_seed(opts.seed, family, task));
        let mut demos = vec![];
        let mut record = FamilyFile {
            family,
            divergence: Default::default(),
        };
        for i in 0..opts.demos {
            let index = match opts.variant {
                SynthVariant::Released => i,
                SynthVariant::Openvla => i + i / 3,
            };
            let fd = simulate_family_demo(
                family,
                task,
                opts.seed,
                index,
                (opts.min_steps, opts.max_steps),
                size,
                opts.variant == SynthVariant::Openvla,
                &mut rng,
            );
            record.divergence.insert(index, fd.divergence);
            demos.push(fd.demo);
        }
        let path = out
            .join(&task.info.suite)
            .join(format!("{}_demo.hdf5", task.info.task_name));
        write_task_file(&path, &task.info, &demos, size, opts, Some(&record))?;
        tracing::info!(file = %path.display(), demos = demos.len(), family = family.name(), "wrote synthetic family task file");
        let side = truth_path(&path)?;
        if opts.truth {
            let truths: Vec<&TruthDemo> = demos.iter().map(|d| &d.truth).collect();
            write_truth_file(&side, &path, &truths)?;
        } else if side.exists() {
            std::fs::remove_file(&side).with_context(|| {
                format!("{}: cannot remove the stale side file", side.display())
            })?;
        }
        files.push(path);
    }
    Ok(files)
}

/// Which flavour of task file `synth` writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SynthVariant {
    /// The released schema (docs/libero.md §2).
    Released,
    /// OpenVLA "no_noops" re-render: no attributes, gaps in demo numbers, 256-px images,
    /// observations recorded before the action.
    Openvla,
}

impl crate::util::Choice for SynthVariant {
    const CHOICES: &'static [(&'static str, Self)] =
        &[("released", Self::Released), ("openvla", Self::Openvla)];
}

/// What `ljepa synth` (`write_dataset`) writes.
#[derive(Debug, Clone)]
pub struct SynthOptions {
    /// Task files to write, one task each (`pick_tasks`, or a family's first tasks).
    pub tasks: usize,
    /// Demos per task file.
    pub demos: usize,
    /// Seed of the whole call; every task file draws from its own stream of it
    /// (`task_stream_seed`).
    pub seed: u64,
    /// Shortest demo (steps); each demo's length is drawn uniformly from `min_steps..=max_steps`.
    pub min_steps: usize,
    /// Longest demo (steps), inclusive.
    pub max_steps: usize,
    /// Image side; `None` = 128 for released files, 256 for OpenVLA ones.
    pub image_size: Option<usize>,
    /// Write string attributes as fixed-length strings instead of vlen UTF-8.
    pub fixed_strings: bool,
    /// The schema flavour: released, or an OpenVLA-style re-render.
    pub variant: SynthVariant,
    /// Write each task file's ground-truth side file beside it (docs/formats.md §8).
    pub truth: bool,
    /// Write a task family's files instead of the LIBERO-named tasks (docs/protocol.md §2.2);
    /// `None`, the default, is the plain `synth` output, unchanged.
    pub family: Option<SynthFamily>,
}

impl Default for SynthOptions {
    fn default() -> Self {
        Self {
            tasks: 4,
            demos: 12,
            seed: 0,
            min_steps: 40,
            max_steps: 80,
            image_size: None,
            fixed_strings: false,
            variant: SynthVariant::Released,
            truth: true,
            family: None,
        }
    }
}

/// Image sides `synth` accepts: below 16 pixels the objects are under a pixel wide; above 1024
/// one demo's frames no longer fit comfortably in memory.
pub const MIN_IMAGE_SIZE: usize = 16;
/// The largest image side `synth` accepts (see [`MIN_IMAGE_SIZE`]).
pub const MAX_IMAGE_SIZE: usize = 1024;

/// The `n` tasks (at most the table's 100) `synth --seed seed` writes: evenly spaced over the
/// task table, starting `seed` rows in (modulo its length), so they cover both suites and several
/// scenes, and seeds that differ by the table's length pick the same tasks.
pub fn pick_tasks(n: usize, seed: u64) -> Vec<TaskInfo> {
    let table = task_table();
    (0..n.min(table.len()))
        .map(|i| table[(i * table.len() / n.max(1) + seed as usize) % table.len()].clone())
        .collect()
}

/// The seed of the random stream from which `synth --seed seed` draws every demo of `task`'s file,
/// in order: demo i is a function of this stream's prefix (and of the steps range and the task's
/// position in the call), whatever `--demos` is. Two calls whose files share a stream write the
/// same demos, so the split manifest (`data::splits`) refuses roles that share one.
pub fn task_stream_seed(seed: u64, task: &TaskInfo) -> u64 {
    seed.wrapping_mul(1_000_003)
        .wrapping_add(task.idx as u64 + 1000 * (task.suite == "libero_90") as u64)
}

/// Writes the synthetic data set under `out` (`<suite>/<TASK>_demo.hdf5`); returns the files.
pub fn write_dataset(out: &Path, opts: &SynthOptions) -> Result<Vec<PathBuf>> {
    ensure!(
        opts.tasks > 0 && opts.demos > 0,
        "--tasks and --demos must be positive"
    );
    ensure!(
        opts.min_steps >= 1 && opts.max_steps >= opts.min_steps,
        "need 1 <= --min-steps <= --max-steps"
    );
    let known = task_table().len();
    // more would repeat task names, and a repeated name overwrites its file
    ensure!(
        opts.tasks <= known,
        "--tasks {}: the synthetic scene has {known} distinct LIBERO tasks (libero_10 and libero_90), so at most {known} task files",
        opts.tasks
    );
    let size = opts.image_size.unwrap_or(match opts.variant {
        SynthVariant::Released => 128,
        SynthVariant::Openvla => 256,
    });
    ensure!(
        (MIN_IMAGE_SIZE..=MAX_IMAGE_SIZE).contains(&size),
        "--image-size {size}: must be in {MIN_IMAGE_SIZE}..={MAX_IMAGE_SIZE} pixels"
    );
    if let Some(family) = opts.family {
        return write_family(out, opts, family, size);
    }
    let mut files = vec![];
    for (ti, task) in pick_tasks(opts.tasks, opts.seed).iter().enumerate() {
        let mut rng = ChaCha8Rng::seed_from_u64(task_stream_seed(opts.seed, task));
        let mut demos = vec![];
        for i in 0..opts.demos {
            // OpenVLA re-renders drop demos whose replay failed: leave gaps (every 4th, not demo_0)
            let index = match opts.variant {
                SynthVariant::Released => i,
                SynthVariant::Openvla => i + i / 3,
            };
            let steps = rng.random_range(opts.min_steps..=opts.max_steps);
            demos.push(simulate_demo(
                ti + task.idx,
                index,
                steps,
                task.state_dim,
                size,
                opts.variant == SynthVariant::Openvla,
                &mut rng,
            ));
        }
        let path = out
            .join(&task.suite)
            .join(format!("{}_demo.hdf5", task.task_name));
        write_task_file(&path, task, &demos, size, opts, None)?;
        tracing::info!(file = %path.display(), demos = demos.len(), "wrote synthetic task file");
        // The side file after the task file, each atomic on its own: a run killed between the
        // two leaves the new task file beside no side file or an earlier run's, which records the
        // old task file's hash (`TruthFile::check_task_file` says so), never a torn file.
        let side = truth_path(&path)?;
        if opts.truth {
            let truths: Vec<&TruthDemo> = demos.iter().map(|d| &d.truth).collect();
            write_truth_file(&side, &path, &truths)?;
        } else if side.exists() {
            // a side file left by an earlier run describes the task file just replaced
            std::fs::remove_file(&side).with_context(|| {
                format!("{}: cannot remove the stale side file", side.display())
            })?;
            tracing::info!(file = %side.display(), "removed the ground truth of an earlier run");
        }
        files.push(path);
    }
    Ok(files)
}

/// Python `json.dumps` with default separators, keys in insertion order (docs/libero.md §2.1).
#[derive(Debug, Clone)]
enum PyJson {
    S(String),
    I(i64),
    F(f64),
    B(bool),
    Null,
    A(Vec<PyJson>),
    O(Vec<(&'static str, PyJson)>),
}

impl PyJson {
    fn dump(&self) -> String {
        match self {
            PyJson::S(s) => serde_json::to_string(s).expect("string"),
            PyJson::I(i) => i.to_string(),
            PyJson::F(f) => {
                let s = format!("{f}");
                if s.contains('.') || s.contains('e') {
                    s
                } else {
                    format!("{s}.0")
                }
            }
            PyJson::B(b) => if *b { "true" } else { "false" }.to_string(),
            PyJson::Null => "null".to_string(),
            PyJson::A(v) => format!(
                "[{}]",
                v.iter().map(|x| x.dump()).collect::<Vec<_>>().join(", ")
            ),
            PyJson::O(kv) => format!(
                "{{{}}}",
                kv.iter()
                    .map(|(k, v)| format!(
                        "{}: {}",
                        serde_json::to_string(k).expect("key"),
                        v.dump()
                    ))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        }
    }
}

fn env_name(task: &str) -> &'static str {
    if task.starts_with("KITCHEN") {
        "Libero_Kitchen_Tabletop_Manipulation"
    } else if task.starts_with("LIVING_ROOM") {
        "Libero_Living_Room_Tabletop_Manipulation"
    } else {
        "Libero_Study_Tabletop_Manipulation"
    }
}

fn env_args(task: &TaskInfo, size: usize) -> String {
    use PyJson::*;
    let name = env_name(&task.task_name);
    let bddl = format!("chiliocosm/bddl_files/libero_100/{}.bddl", task.task_name);
    let f = |v: &[f64]| A(v.iter().map(|x| F(*x)).collect());
    O(vec![
        ("type", I(1)),
        ("env_name", S(name.to_string())),
        ("problem_name", S(name.to_lowercase())),
        ("bddl_file", S(bddl.clone())),
        (
            "env_kwargs",
            O(vec![
                ("robots", A(vec![S("Panda".into())])),
                (
                    "controller_configs",
                    O(vec![
                        ("type", S("OSC_POSE".into())),
                        ("input_max", I(1)),
                        ("input_min", I(-1)),
                        ("output_max", f(&[0.05, 0.05, 0.05, 0.5, 0.5, 0.5])),
                        ("output_min", f(&[-0.05, -0.05, -0.05, -0.5, -0.5, -0.5])),
                        ("kp", I(150)),
                        ("damping_ratio", I(1)),
                        ("impedance_mode", S("fixed".into())),
                        ("kp_limits", A(vec![I(0), I(300)])),
                        ("damping_ratio_limits", A(vec![I(0), I(10)])),
                        ("position_limits", Null),
                        ("orientation_limits", Null),
                        ("uncouple_pos_ori", B(true)),
                        ("control_delta", B(true)),
                        ("interpolation", Null),
                        ("ramp_ratio", F(0.2)),
                    ]),
                ),
                ("bddl_file_name", S(bddl)),
                ("has_renderer", B(false)),
                ("has_offscreen_renderer", B(true)),
                ("ignore_done", B(true)),
                ("use_camera_obs", B(true)),
                ("camera_depths", B(false)),
                (
                    "camera_names",
                    A(vec![S("robot0_eye_in_hand".into()), S("agentview".into())]),
                ),
                ("reward_shaping", B(true)),
                ("control_freq", I(20)),
                ("camera_heights", I(size as i64)),
                ("camera_widths", I(size as i64)),
                ("camera_segmentations", Null),
            ]),
        ),
    ])
    .dump()
}

fn problem_info(task: &TaskInfo) -> String {
    use PyJson::*;
    O(vec![
        ("problem_name", S(env_name(&task.task_name).to_lowercase())),
        ("domain_name", S("robosuite".into())),
        ("language_instruction", S(task.language.clone())),
    ])
    .dump()
}

fn model_file(task: &TaskInfo, d: &SynthDemo) -> String {
    // A MuJoCo-shaped XML naming the synthetic bodies; opaque to every reader.
    let mut x = String::from("<mujoco model=\"base\">\n  <compiler angle=\"radian\" meshdir=\"meshes/\"/>\n  <worldbody>\n");
    x += &format!(
        "    <!-- ljepa synth: {} demo {} -->\n",
        task.task_name, d.index
    );
    x += "    <body name=\"table\" pos=\"0 0 0.9\"/>\n    <body name=\"robot0_base\" pos=\"0 -0.5 0.9\"/>\n";
    let n_obj = (d.states[0].len().saturating_sub(10)) / 7;
    for i in 0..n_obj.min(4) {
        x += &format!("    <body name=\"object_{i}\"><freejoint/></body>\n");
    }
    x += "  </worldbody>\n</mujoco>\n";
    x
}

fn str_attr(loc: &hdf5::Location, name: &str, value: &str, fixed: bool) -> Result<()> {
    if fixed {
        // Fixed-length, null-padded, exactly as long as the text (what numpy `S` strings give).
        let dtype =
            hdf5::Datatype::from_descriptor(&TypeDescriptor::FixedAscii(value.len().max(1)))?;
        let attr = loc
            .new_attr_builder()
            .empty_as(&dtype)
            .shape(())
            .create(name)?;
        ensure!(
            value.len() <= 4096,
            "attribute {name}: too long for a fixed-length synthetic string"
        );
        let v = FixedAscii::<4096>::from_ascii(value.as_bytes())
            .with_context(|| format!("attribute {name}: not ASCII"))?;
        attr.as_writer().write_scalar(&v)?;
    } else {
        vlen_str_attr(loc, name, value)?;
    }
    Ok(())
}

fn flat<const K: usize>(rows: &[[f64; K]]) -> Result<Array2<f64>> {
    Ok(Array2::from_shape_vec(
        (rows.len(), K),
        rows.iter().flatten().copied().collect(),
    )?)
}

fn write_task_file(
    path: &Path,
    task: &TaskInfo,
    demos: &[SynthDemo],
    size: usize,
    opts: &SynthOptions,
    family: Option<&FamilyFile>,
) -> Result<()> {
    let attrs = opts.variant == SynthVariant::Released;
    let fixed = opts.fixed_strings;
    write_atomic(path, |tmp| {
        let f =
            hdf5::File::create(tmp).with_context(|| format!("{}: cannot create", tmp.display()))?;
        let data = untimed_group(&f, "data")?;
        if let Some(fam) = family {
            // what makes the file a family member, beside the released attributes (an OpenVLA
            // re-render has none of those, but keeps these: they say how the demos were made)
            str_attr(
                &data,
                "ljepa_synth_family",
                crate::util::Choice::name(fam.family),
                fixed,
            )?;
            scalar_attr::<f64>(&data, "ljepa_divergence_fraction", DIVERGENCE_FRACTION)?;
            scalar_attr::<i64>(&data, "ljepa_family_seed", opts.seed as i64)?;
        }
        if attrs {
            str_attr(
                &data,
                "bddl_file_name",
                &format!(
                    "libero/libero/bddl_files/{}/{}.bddl",
                    task.suite, task.task_name
                ),
                fixed,
            )?;
            str_attr(&data, "env_args", &env_args(task, size), fixed)?;
            str_attr(&data, "env_name", env_name(&task.task_name), fixed)?;
            str_attr(&data, "macros_image_convention", "opengl", fixed)?;
            scalar_attr::<i64>(&data, "num_demos", demos.len() as i64)?;
            str_attr(&data, "problem_info", &problem_info(task), fixed)?;
            str_attr(&data, "tag", "libero-v1", fixed)?;
            scalar_attr::<i64>(&data, "total", demos.iter().map(|d| d.len() as i64).sum())?;
        }
        for d in demos {
            let t = d.len();
            let g = untimed_group(&data, &format!("demo_{}", d.index))?;
            let ds = |g: &hdf5::Group| g.new_dataset_builder();
            ds(&g).with_data(&flat(&d.actions)?).create("actions")?;
            let mut last = Array1::<u8>::zeros(t);
            last[t - 1] = 1;
            ds(&g).with_data(&last).create("dones")?;
            let obs = untimed_group(&g, "obs")?;
            let img = |v: &[u8]| Array4::from_shape_vec((t, size, size, 3), v.to_vec());
            ds(&obs)
                .with_data(&img(&d.agentview)?)
                .create("agentview_rgb")?;
            ds(&obs).with_data(&flat(&d.ee_ori)?).create("ee_ori")?;
            ds(&obs).with_data(&flat(&d.ee_pos)?).create("ee_pos")?;
            let ee_states: Vec<[f64; 6]> = d
                .ee_pos
                .iter()
                .zip(&d.ee_ori)
                .map(|(p, o)| [p[0], p[1], p[2], o[0], o[1], o[2]])
                .collect();
            ds(&obs).with_data(&flat(&ee_states)?).create("ee_states")?;
            ds(&obs)
                .with_data(&img(&d.eye_in_hand)?)
                .create("eye_in_hand_rgb")?;
            ds(&obs)
                .with_data(&flat(&d.gripper)?)
                .create("gripper_states")?;
            ds(&obs)
                .with_data(&flat(&d.joints)?)
                .create("joint_states")?;
            ds(&g).with_data(&last).create("rewards")?;
            ds(&g)
                .with_data(&flat(&d.robot_states)?)
                .create("robot_states")?;
            let s = d.states[0].len();
            let states =
                Array2::from_shape_vec((t, s), d.states.iter().flatten().copied().collect())?;
            ds(&g).with_data(&states).create("states")?;
            if attrs {
                g.new_attr_builder()
                    .with_data(&Array1::from_vec(d.states[0].clone()))
                    .create("init_state")?;
                str_attr(&g, "model_file", &model_file(task, d), fixed)?;
                scalar_attr::<i64>(&g, "num_samples", t as i64)?;
            }
            if let Some(fam) = family {
                let step = fam.divergence.get(&d.index).copied().unwrap_or(t);
                scalar_attr::<i64>(&g, "ljepa_divergence_step", step as i64)?;
            }
        }
        f.close()?;
        Ok(())
    })
}
