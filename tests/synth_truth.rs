//! The ground-truth side files of `ljepa synth` (docs/formats.md §8): masks that agree with the
//! stored images pixel for pixel (same orientation, occlusion included), states aligned with
//! `obs`, deterministic files bound to their task file, a reader whose errors name the file, the
//! extractor blind to them, and LIBERO's own loader (robomimic 0.2.0) reading the task files
//! beside them.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use libero_jepa::data::libero::{list_task_files, Flip, TaskFile};
use libero_jepa::data::synth::{Object, Scene, BACKGROUND_ID, GRIPPER_ID, GRIPPER_RGB};
use libero_jepa::data::truth::{read_truth, truth_path, TruthDemo, TruthFile};
use ndarray::{s, Array2, Array3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// `ljepa synth` in a child process (HDF5 opens files without O_CLOEXEC: a file written in this
/// multi-threaded test process could leak its lock into a child another test spawns).
fn synth(out: &Path, extra: &[&str]) {
    let mut args = vec!["synth", "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    let (ok, _, err) = common::run_ljepa(&args);
    assert!(ok, "synth {extra:?} failed: {err}");
}

const SMALL: &[&str] = &[
    "--tasks",
    "3",
    "--demos",
    "2",
    "--min-steps",
    "8",
    "--max-steps",
    "20",
    "--seed",
    "4",
];

/// Every file under `dir` (relative path → bytes).
fn tree(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    fn walk(root: &Path, d: &Path, out: &mut BTreeMap<String, Vec<u8>>) {
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().display().to_string(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    let mut m = BTreeMap::new();
    walk(dir, dir, &mut m);
    m
}

fn side_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = tree(dir)
        .keys()
        .filter(|k| k.ends_with(".truth.h5"))
        .map(|k| dir.join(k))
        .collect();
    v.sort();
    v
}

/// Whether `px` can be what the renderer draws for an object of base colour `base`:
/// round(base · s) per channel for one shade s in [0.7, 1.0] (light from the top left).
fn shaded_from(px: [u8; 3], base: [u8; 3]) -> bool {
    let (mut lo, mut hi) = (0.7 - 1e-9, 1.0 + 1e-9);
    for c in 0..3 {
        let (p, b) = (px[c] as f64, base[c] as f64);
        if b == 0.0 {
            if p != 0.0 {
                return false;
            }
            continue;
        }
        lo = f64::max(lo, (p - 0.5) / b);
        hi = f64::min(hi, (p + 0.5) / b);
    }
    lo <= hi
}

/// Pixels where `mask` and the image `rgb` [T·H·W·3] disagree: an object id on a pixel not of
/// that object's colour, the gripper's id off the gripper's colour, or a background pixel of an
/// object's or the gripper's colour.
fn disagreements(mask: &Array3<u8>, rgb: &[u8], truth: &TruthDemo) -> usize {
    let colors: BTreeMap<u8, [u8; 3]> = truth.objects.iter().map(|o| (o.id, o.color)).collect();
    mask.iter()
        .zip(rgb.chunks(3))
        .filter(|(id, px)| {
            let px = [px[0], px[1], px[2]];
            match **id {
                BACKGROUND_ID => px == GRIPPER_RGB || colors.values().any(|c| shaded_from(px, *c)),
                GRIPPER_ID => px != GRIPPER_RGB,
                k => !shaded_from(px, colors[&k]),
            }
        })
        .count()
}

fn check_folder(dir: &Path, obs_before_action: bool) {
    let files = list_task_files(dir).unwrap();
    assert!(!files.is_empty());
    assert_eq!(side_files(dir).len(), files.len(), "one side file per task");
    for f in &files {
        let task = TaskFile::open(f).unwrap();
        let side = truth_path(f).unwrap();
        let tf = TruthFile::open(&side).unwrap();
        tf.check_task_file(f).unwrap();
        let numbers: Vec<usize> = task.demos.iter().map(|d| d.index).collect();
        assert_eq!(tf.demos, numbers, "{}: demo numbers", side.display());
        let h5 = hdf5::File::open(f).unwrap();
        for d in &task.demos {
            let what = format!("{} demo_{}", side.display(), d.index);
            let truth = read_truth(&side, d.index).unwrap();
            let (h, w) = task.image_hw;
            assert_eq!(truth.mask.dim(), (d.len, h, w), "{what}: mask shape");
            // the stored bytes, not flipped: the mask must line up with them as they are
            let all: Vec<usize> = (0..d.len).collect();
            let stored = task.read_demo(d, &all, Flip::None).unwrap();
            assert_eq!(
                disagreements(&truth.mask, &stored.rgb, &truth),
                0,
                "{what}: mask and stored image disagree"
            );
            // … and upright ones to the upright frames the extractor makes
            let upright = task.read_demo(d, &all, Flip::Vertical).unwrap();
            assert_eq!(
                disagreements(&truth.mask_flipped(Flip::Vertical), &upright.rgb, &truth),
                0,
                "{what}: upright mask and upright image disagree"
            );
            // the check can fail: the mask the other way up does not fit the stored image
            assert!(
                disagreements(&truth.mask_flipped(Flip::Vertical), &stored.rgb, &truth) > 0,
                "{what}: a flipped mask fits the stored image too"
            );
            // stored upside down: the wall, background, is in the last rows (the raised
            // fingers, drawn large for the slot encoder, may reach into them now and then)
            let last = truth.mask.slice(s![.., h - 1, ..]);
            let bg = last.iter().filter(|v| **v == 0).count();
            assert!(
                bg * 10 >= last.len() * 9,
                "{what}: only {bg} of {} pixels of the last stored row are background",
                last.len()
            );
            let mut seen = [0usize; 256];
            truth.mask.iter().for_each(|v| seen[*v as usize] += 1);
            assert!(seen[GRIPPER_ID as usize] > 0, "{what}: gripper never drawn");
            assert!(
                truth.objects.iter().all(|o| seen[o.id as usize] > 0),
                "{what}: an object never drawn"
            );
            let ids: Vec<u8> = truth.objects.iter().map(|o| o.id).collect();
            assert_eq!(ids, (1..=ids.len() as u8).collect::<Vec<_>>());
            // states aligned with obs: the gripper is obs/ee_pos and obs/gripper_states …
            let g = h5.group(&format!("data/{}", d.key)).unwrap();
            let ee: Array2<f64> = g.dataset("obs/ee_pos").unwrap().read().unwrap();
            assert_eq!(truth.gripper_pos, ee, "{what}: gripper_pos");
            let fingers: Array2<f64> = g.dataset("obs/gripper_states").unwrap().read().unwrap();
            assert_eq!(truth.gripper_finger, fingers.column(0), "{what}: finger");
            // … and the objects are where `states` puts them: states[t + 1] for obs[t] in the
            // released alignment (obs after the action), states[t] in the OpenVLA one
            let states: Array2<f64> = g.dataset("states").unwrap().read().unwrap();
            let shift = usize::from(!obs_before_action);
            for t in 0..d.len - shift {
                for k in 0..ids.len() {
                    let st = states.slice(s![t + shift, 10 + 7 * k..13 + 7 * k]);
                    assert_eq!(
                        truth.object_pos.slice(s![t, k, ..]),
                        st,
                        "{what} t={t} k={k}"
                    );
                }
            }
        }
    }
}

#[test]
fn masks_agree_with_the_stored_images_and_states_with_obs() {
    let dir = tempfile::tempdir().unwrap();
    let released = dir.path().join("released");
    synth(&released, SMALL);
    check_folder(&released, false);
    // other image sizes, and the OpenVLA variant (256 px, obs before the action, demo gaps)
    let small = dir.path().join("small");
    synth(&small, &[SMALL, &["--image-size", "40"]].concat());
    check_folder(&small, false);
    let openvla = dir.path().join("openvla");
    synth(
        &openvla,
        &[
            "--tasks",
            "1",
            "--demos",
            "4",
            "--min-steps",
            "5",
            "--max-steps",
            "9",
            "--variant",
            "openvla",
        ],
    );
    check_folder(&openvla, true);
    let f = &list_task_files(&openvla).unwrap()[0];
    assert_eq!(
        TruthFile::open(&truth_path(f).unwrap()).unwrap().demos,
        vec![0, 1, 2, 4],
        "the side file keeps the task file's demo numbers"
    );
}

#[test]
fn the_renderer_owns_every_pixel_it_draws_occlusion_included() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut scene = Scene::random(3, &mut rng);
    // two objects overlapping on the table: the later one is drawn over the earlier one
    scene.objects[1].pos = [scene.objects[0].pos[0] + 0.03, scene.objects[0].pos[1]];
    scene.objects[1].square = false;
    scene.gripper = [0.25, -0.25, 0.2];
    let size = 128;
    let (rgb, owners) = scene.render_agentview_labelled(size);
    assert_eq!(rgb, scene.render_agentview(size));
    let alone = {
        let mut s = scene.clone();
        s.objects.truncate(1);
        s.render_agentview_labelled(size).1
    };
    let hidden: Vec<usize> = (0..size * size)
        .filter(|&i| alone[i] == 1 && owners[i] != 1)
        .collect();
    assert!(hidden.len() > 20, "object 1 should hide part of object 0");
    assert!(hidden.iter().all(|&i| owners[i] == 2));
    let colour =
        |i: usize, o: &Object| shaded_from([rgb[3 * i], rgb[3 * i + 1], rgb[3 * i + 2]], o.color);
    assert!(hidden.iter().all(|&i| colour(i, &scene.objects[1])));
    // the closed fingers just above object 0 hide part of it, and those pixels are the gripper's
    let mut over = scene.clone();
    over.gripper = [scene.objects[0].pos[0], scene.objects[0].pos[1], 0.01];
    over.finger = 0.0;
    let (rgb_over, owners_over) = over.render_agentview_labelled(size);
    let visible = |o: &[u8]| o.iter().filter(|v| **v == 1).count();
    assert!(
        visible(&owners_over) < visible(&owners),
        "no finger over object 0"
    );
    for i in 0..size * size {
        if owners[i] == 1 && owners_over[i] != 1 {
            assert_eq!(owners_over[i], GRIPPER_ID, "pixel {i}");
            assert_eq!(rgb_over[3 * i..3 * i + 3], GRIPPER_RGB, "pixel {i}");
        }
    }
}

#[test]
fn side_files_are_deterministic_bound_to_their_task_file_and_follow_reruns() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a"),
        dir.path().join("b"),
        dir.path().join("c"),
    );
    synth(&a, SMALL);
    synth(&b, SMALL);
    let first = tree(&a);
    assert_eq!(
        first,
        tree(&b),
        "same seed, same bytes (side files included)"
    );
    let sides = side_files(&a);
    assert_eq!(sides.len(), 3);
    // other demos of the same tasks (same seed, so the same task names): other side files
    let mut other = SMALL.to_vec();
    let at = other.iter().position(|a| *a == "--max-steps").unwrap();
    other[at + 1] = "21";
    synth(&c, &other);
    let tc = tree(&c);
    assert_eq!(
        tc.keys().collect::<Vec<_>>(),
        first.keys().collect::<Vec<_>>()
    );
    for s in &sides {
        let rel = s.strip_prefix(&a).unwrap().display().to_string();
        assert_ne!(tc[&rel], first[&rel], "{rel}: the same for other demos");
    }
    // a rerun over the folder rewrites both, to the same bytes, leaving no temporaries
    synth(&a, SMALL);
    assert_eq!(tree(&a), first, "a rerun changed the folder");
    // without side files the task files are the same bytes, and earlier side files go
    synth(&a, &[SMALL, &["--no-truth"]].concat());
    let without = tree(&a);
    assert!(side_files(&a).is_empty(), "stale side files left");
    let tasks_only: BTreeMap<_, _> = first
        .iter()
        .filter(|(k, _)| !k.ends_with(".truth.h5"))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    assert_eq!(
        without, tasks_only,
        "writing the truth changes the task files"
    );
    synth(&a, SMALL);
    assert_eq!(tree(&a), first);

    // each side file names its task file and its hash
    let files = list_task_files(&a).unwrap();
    let tf = TruthFile::open(&truth_path(&files[0]).unwrap()).unwrap();
    tf.check_task_file(&files[0]).unwrap();
    let e = tf.check_task_file(&files[1]).unwrap_err().to_string();
    assert!(e.contains(&tf.task_file) && e.contains("not"), "{e}");
    // a side file beside a task file a later run replaced is caught
    let stale = dir.path().join("stale");
    std::fs::create_dir_all(stale.join("x")).unwrap();
    let name = files[0].file_name().unwrap();
    std::fs::copy(
        c.join(files[0].strip_prefix(&a).unwrap()),
        stale.join("x").join(name),
    )
    .unwrap();
    let e = tf
        .check_task_file(&stale.join("x").join(name))
        .unwrap_err()
        .to_string();
    assert!(e.contains("another version") && e.contains("sha256"), "{e}");
}

#[test]
fn reader_and_extractor_ignore_the_side_files() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    synth(
        &data,
        &[
            "--tasks",
            "2",
            "--demos",
            "3",
            "--min-steps",
            "9",
            "--max-steps",
            "20",
            "--seed",
            "2",
        ],
    );
    let sides = side_files(&data);
    assert_eq!(sides.len(), 2);
    let listed = list_task_files(&data).unwrap();
    assert_eq!(listed.len(), 2);
    assert!(listed
        .iter()
        .all(|p| p.to_string_lossy().ends_with("_demo.hdf5")));
    let enc = common::fixture_dir("tiny", "encoder").join("encoder_hf.safetensors");
    let extract = |out: &Path| {
        let (ok, _, err) = common::run_ljepa(&[
            "extract",
            "--encoder",
            enc.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--no-progress",
        ]);
        assert!(ok, "extract failed: {err}");
        assert!(
            !err.contains("truth"),
            "extract mentioned the side files: {err}"
        );
        tree(out)
    };
    let with = extract(&dir.path().join("with"));
    for s in &sides {
        std::fs::remove_file(s).unwrap();
    }
    let without = extract(&dir.path().join("without"));
    assert_eq!(
        with.keys().collect::<Vec<_>>(),
        without.keys().collect::<Vec<_>>()
    );
    assert_eq!(
        with.keys().filter(|k| k.ends_with(".hdf5")).count(),
        2,
        "one slot file per task file"
    );
    for (k, v) in &with {
        assert!(v == &without[k], "{k} differs with the side files present");
    }
}

#[test]
fn reader_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    synth(
        &data,
        &[
            "--tasks",
            "1",
            "--demos",
            "2",
            "--min-steps",
            "8",
            "--max-steps",
            "20",
        ],
    );
    let task = &list_task_files(&data).unwrap()[0];
    let side = truth_path(task).unwrap();
    assert_eq!(
        side.file_name().unwrap().to_string_lossy(),
        task.file_name()
            .unwrap()
            .to_string_lossy()
            .replace("_demo.hdf5", "_demo.truth.h5")
    );
    assert!(truth_path(Path::new("x/notes.txt")).is_err());
    let msg = |p: &Path, demo: usize| format!("{:#}", read_truth(p, demo).unwrap_err());
    let missing = dir.path().join("missing.truth.h5");
    let e = msg(&missing, 0);
    assert!(
        e.contains(&missing.display().to_string()) && e.contains("no such"),
        "{e}"
    );
    let e = msg(task, 0);
    assert!(
        e.contains(&task.display().to_string()) && e.contains("not a ground-truth side file"),
        "{e}"
    );
    let e = msg(&side, 99);
    assert!(
        e.contains(&side.display().to_string()) && e.contains("demo_99"),
        "{e}"
    );
    let cut = dir.path().join("cut.truth.h5");
    let bytes = std::fs::read(&side).unwrap();
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = msg(&cut, 0);
    assert!(e.contains(&cut.display().to_string()), "{e}");
    // a mask id outside the id table, and a missing dataset (edited with h5py)
    let py = common::root().join(".venv/bin/python");
    if !py.exists() {
        println!("skipped the edited-file cases: {} is absent", py.display());
        return;
    }
    let edit = |name: &str, code: &str| -> PathBuf {
        let p = dir.path().join(name);
        std::fs::copy(&side, &p).unwrap();
        let o = std::process::Command::new(&py)
            .args([
                "-c",
                &format!("import h5py, sys\nf = h5py.File(sys.argv[1], 'r+')\n{code}\nf.close()"),
            ])
            .arg(&p)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        p
    };
    let bad_id = edit(
        "bad_id.truth.h5",
        "f['data/demo_1/agentview_mask'][2, 5, 7] = 77",
    );
    let e = msg(&bad_id, 1);
    assert!(
        e.contains(&bad_id.display().to_string())
            && e.contains("demo_1")
            && e.contains("id 77 at frame 2, row 5, column 7"),
        "{e}"
    );
    let no_yaw = edit("no_yaw.truth.h5", "del f['data/demo_0/gripper/yaw']");
    let e = msg(&no_yaw, 0);
    assert!(
        e.contains(&no_yaw.display().to_string()) && e.contains("gripper/yaw"),
        "{e}"
    );
    let newer = edit("newer.truth.h5", "f.attrs['format_version'] = 2");
    let e = msg(&newer, 0);
    assert!(e.contains("format_version 2"), "{e}");
}

#[test]
fn libero_loader_reads_the_task_files_beside_their_side_files() {
    let py = common::root().join(".venv/bin/python");
    if !py.exists() {
        println!(
            "SKIPPED: {} is absent, so LIBERO's loader (robomimic 0.2.0) cannot be run; \
             scripts/setup.sh installs it",
            py.display()
        );
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    synth(
        &data,
        &[
            "--tasks",
            "3",
            "--demos",
            "3",
            "--min-steps",
            "6",
            "--max-steps",
            "16",
            "--seed",
            "0",
        ],
    );
    assert_eq!(side_files(&data).len(), 3);
    let o = std::process::Command::new(&py)
        .arg(common::root().join("tests/reference/check_robomimic_loader.py"))
        .arg(&data)
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "LIBERO's loader failed on synth's files:\n{out}{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(out.contains("read 3 task files"), "{out}");
    println!("{}", out.trim());
}
