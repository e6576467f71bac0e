//! `synth --family late-divergence` (docs/protocol.md §2.2): the family's tasks share each demo's
//! layout and the expert's prefix bit for bit and diverge after the divergence step; and the
//! default `synth` output is what it was before the family existed.

use std::path::Path;

use libero_jepa::data::synth::{write_dataset, SynthOptions};
use sha2::{Digest, Sha256};

/// Every dataset of every demo of a task file, hashed in a fixed order (demo number, then
/// dataset name): the file's content, independent of how the system's libhdf5 lays bytes out.
fn content_hash(path: &Path) -> String {
    let f = hdf5::File::open(path).unwrap();
    let data = f.group("data").unwrap();
    let mut demos: Vec<(usize, String)> = data
        .member_names()
        .unwrap()
        .into_iter()
        .map(|k| (k.trim_start_matches("demo_").parse().unwrap(), k))
        .collect();
    demos.sort();
    let mut h = Sha256::new();
    for (_, key) in demos {
        h.update(key.as_bytes());
        let g = data.group(&key).unwrap();
        for name in ["actions", "robot_states", "states"] {
            for x in g.dataset(name).unwrap().read_raw::<f64>().unwrap() {
                h.update(x.to_le_bytes());
            }
        }
        for name in ["dones", "rewards"] {
            h.update(g.dataset(name).unwrap().read_raw::<u8>().unwrap());
        }
        for name in [
            "ee_ori",
            "ee_pos",
            "ee_states",
            "gripper_states",
            "joint_states",
        ] {
            for x in g
                .dataset(&format!("obs/{name}"))
                .unwrap()
                .read_raw::<f64>()
                .unwrap()
            {
                h.update(x.to_le_bytes());
            }
        }
        for name in ["agentview_rgb", "eye_in_hand_rgb"] {
            h.update(
                g.dataset(&format!("obs/{name}"))
                    .unwrap()
                    .read_raw::<u8>()
                    .unwrap(),
            );
        }
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The content of `synth --tasks 2 --demos 2 --min-steps 6 --max-steps 12 --seed 7` (and the
/// side files' presence), as HEAD 447e121 wrote it before the family existed: the default path
/// must stay bit-identical (the hashes were computed by this test's `content_hash` at that
/// commit, on the files its `write_dataset` wrote).
#[test]
fn default_synth_output_is_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let opts = SynthOptions {
        tasks: 2,
        demos: 2,
        seed: 7,
        min_steps: 6,
        max_steps: 12,
        ..SynthOptions::default()
    };
    let files = write_dataset(dir.path(), &opts).unwrap();
    let got: Vec<(String, String)> = files
        .iter()
        .map(|p| {
            (
                p.strip_prefix(dir.path()).unwrap().display().to_string(),
                content_hash(p),
            )
        })
        .collect();
    let want = [
        (
            "libero_10/LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket_demo.hdf5",
            "b70030f46535dccdc8c1ebb1b05ae09828ac4e4b48813a10a472813f92acdbbe",
        ),
        (
            "libero_90/LIVING_ROOM_SCENE1_pick_up_the_cream_cheese_box_and_put_it_in_the_basket_demo.hdf5",
            "1bb62f9e98d8960ed01792efd2109d40e41241bc9929c87a83b9557ceef71347",
        ),
    ];
    let got: Vec<(&str, &str)> = got.iter().map(|(f, h)| (f.as_str(), h.as_str())).collect();
    assert_eq!(got, want);
}

use libero_jepa::data::libero::TaskFile;
use libero_jepa::data::synth::{
    divergence_step, family_task_stream_seed, family_tasks, simulate_family_demo, SynthFamily,
    LATE_DIVERGENCE_PUSH,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const FAMILY: SynthFamily = SynthFamily::LateDivergence;

struct Read {
    actions: Vec<f64>,
    frames: Vec<u8>,
    divergence: usize,
}

fn read_demo(path: &Path, index: usize) -> Read {
    let f = hdf5::File::open(path).unwrap();
    let g = f.group(&format!("data/demo_{index}")).unwrap();
    Read {
        actions: g.dataset("actions").unwrap().read_raw::<f64>().unwrap(),
        frames: g
            .dataset("obs/agentview_rgb")
            .unwrap()
            .read_raw::<u8>()
            .unwrap(),
        divergence: g
            .attr("ljepa_divergence_step")
            .unwrap()
            .read_scalar::<i64>()
            .unwrap() as usize,
    }
}

/// The four files of one demo number agree on the frames and actions before the divergence step
/// and differ after it, pairwise; each names its own instruction, and the file says it is a
/// family member.
#[test]
fn family_tasks_share_the_prefix_and_diverge_after_it() {
    let dir = tempfile::tempdir().unwrap();
    let opts = SynthOptions {
        tasks: 4,
        demos: 3,
        seed: 5,
        min_steps: 40,
        max_steps: 60,
        image_size: Some(64),
        family: Some(FAMILY),
        ..SynthOptions::default()
    };
    let files = write_dataset(dir.path(), &opts).unwrap();
    assert_eq!(files.len(), 4);
    let languages: Vec<String> = files
        .iter()
        .map(|p| TaskFile::open(p).unwrap().language)
        .collect();
    assert_eq!(
        languages,
        [
            "push the red disc to the left",
            "push the red disc to the right",
            "push the blue disc to the left",
            "push the blue disc to the right"
        ]
    );
    for p in &files {
        let t = TaskFile::open(p).unwrap();
        assert_eq!(t.language_stored.as_deref(), Some(t.language.as_str()));
        let f = hdf5::File::open(p).unwrap();
        let fam: hdf5::types::VarLenUnicode = f
            .group("data")
            .unwrap()
            .attr("ljepa_synth_family")
            .unwrap()
            .read_scalar()
            .unwrap();
        assert_eq!(fam.as_str(), "late-divergence");
    }
    let frame = 64 * 64 * 3;
    for index in 0..3 {
        let demos: Vec<Read> = files.iter().map(|p| read_demo(p, index)).collect();
        let t = demos[0].actions.len() / 7;
        let d = demos[0].divergence;
        assert_eq!(d, divergence_step(t));
        assert!(
            d * 100 >= 50 * t && d * 100 <= 60 * t,
            "divergence {d} of {t}"
        );
        for (k, r) in demos.iter().enumerate() {
            assert_eq!(r.actions.len(), t * 7, "task {k} demo {index}: length");
            assert_eq!(r.divergence, d);
            // frames 0..d are recorded after actions 0..d: all the family's
            assert!(
                r.actions[..d * 7] == demos[0].actions[..d * 7],
                "task {k} demo {index}: an action before the divergence step differs"
            );
            assert!(
                r.frames[..d * frame] == demos[0].frames[..d * frame],
                "task {k} demo {index}: a frame before the divergence step differs"
            );
        }
        for a in 0..4 {
            for b in a + 1..4 {
                let (x, y) = (&demos[a], &demos[b]);
                assert!(
                    x.actions[d * 7..(d + 1) * 7] != y.actions[d * 7..(d + 1) * 7],
                    "tasks {a} and {b}, demo {index}: the divergence step's actions agree"
                );
                assert!(
                    x.frames[(t - 1) * frame..] != y.frames[(t - 1) * frame..],
                    "tasks {a} and {b}, demo {index}: the last frames agree"
                );
            }
        }
    }
}

/// The scripted expert still does its task: the pushed object ends near its goal in most demos
/// of every family task (at `just demo`'s demo lengths, 64–88 steps), and the other disc, in its
/// own lane, stays where it was, so which disc a task pushes is never blurred by the other one
/// moving too.
#[test]
fn the_family_expert_reaches_the_goal() {
    let tasks = family_tasks(FAMILY);
    let mut rates: Vec<(String, usize, usize)> = vec![];
    for task in &tasks {
        let mut rng = ChaCha8Rng::seed_from_u64(family_task_stream_seed(0, FAMILY, task));
        let n = 30;
        let mut ok = 0;
        let mut moved = 0;
        let mut still = 0;
        let other = 1 - task.target;
        for index in 0..n {
            let fd = simulate_family_demo(FAMILY, task, 0, index, (64, 88), 16, false, &mut rng);
            let tr = &fd.demo.truth;
            let last = tr.object_pos.shape()[0] - 1;
            let at = |t: usize| {
                [
                    tr.object_pos[[t, task.target, 0]],
                    tr.object_pos[[t, task.target, 1]],
                ]
            };
            let end = at(last);
            let drift = (tr.object_pos[[last, other, 0]] - tr.object_pos[[0, other, 0]])
                .hypot(tr.object_pos[[last, other, 1]] - tr.object_pos[[0, other, 1]]);
            if drift < 0.01 {
                still += 1;
            }
            let start = at(fd.divergence - 1);
            let miss = (end[0] - fd.goal[0]).hypot(end[1] - fd.goal[1]);
            if miss < 0.03 {
                ok += 1;
            } else if std::env::var_os("FAMILY_DEBUG").is_some() {
                eprintln!("  demo {index}: miss {miss:.3}, divergence {} of {}, start {start:?} goal {:?} end {end:?}", fd.divergence, last + 1, fd.goal);
            }
            // the push goes the task's way
            if (end[0] - start[0]) * task.push[0].signum() > 0.5 * LATE_DIVERGENCE_PUSH {
                moved += 1;
            }
        }
        eprintln!(
            "{}: {ok}/{n} within 3 cm of the goal, {moved}/{n} pushed its way, the other disc within 1 cm of its start in {still}/{n}",
            task.info.task_name
        );
        assert!(
            still * 10 >= n * 9,
            "{}: the other disc moved in {} of {n} demos",
            task.info.task_name,
            n - still
        );
        assert!(
            ok * 10 >= n * 8,
            "{}: {ok}/{n} demos reach the goal",
            task.info.task_name
        );
        rates.push((task.info.task_name.clone(), ok, n));
    }
    for (name, ok, n) in rates {
        assert!(ok * 10 >= n * 8, "{name}: {ok}/{n} demos reach the goal");
    }
}
