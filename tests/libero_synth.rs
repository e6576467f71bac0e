//! `ljepa synth`: the files follow the released schema (checked with h5py, the reader the
//! real files were written with), are reproducible, and the scene's future depends on actions.

mod common;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use libero_jepa::data::synth::{Scene, FINGER_OPEN};

const SCHEMA_CHECK: &str = r#"
import sys, glob, json, os
import h5py, numpy as np
root, fixed = sys.argv[1], sys.argv[2] == "fixed"
files = sorted(glob.glob(os.path.join(root, "*", "*_demo.hdf5")))
assert len(files) == 2, files
suites = sorted({os.path.basename(os.path.dirname(f)) for f in files})
assert suites == ["libero_10", "libero_90"], suites
def is_str_attr(obj, name):
    tid = obj.attrs.get_id(name).get_type()
    assert isinstance(tid, h5py.h5t.TypeStringID), (name, tid)
    assert obj.attrs.get_id(name).shape == (), (name, "not scalar")
    if fixed:
        assert not tid.is_variable_str(), name
    else:
        assert tid.is_variable_str(), name
        assert tid.get_cset() == h5py.h5t.CSET_UTF8, name
    v = obj.attrs[name]
    return v.decode() if isinstance(v, bytes) else v
def is_i64(obj, name):
    a = obj.attrs.get_id(name)
    assert a.dtype == np.dtype("<i8") and a.shape == (), (name, a.dtype, a.shape)
    return int(obj.attrs[name])
for fn in files:
    task = os.path.basename(fn)[: -len("_demo.hdf5")]
    with h5py.File(fn, "r") as f:
        assert list(f.keys()) == ["data"], list(f.keys())
        assert len(f.attrs) == 0
        assert f.id.get_create_plist().get_version()[0] == 0, "superblock v0"
        d = f["data"]
        assert sorted(d.attrs.keys()) == ["bddl_file_name", "env_args", "env_name", "macros_image_convention",
                                         "num_demos", "problem_info", "tag", "total"], list(d.attrs.keys())
        env_args = json.loads(is_str_attr(d, "env_args"))
        assert env_args["env_kwargs"]["controller_configs"]["type"] == "OSC_POSE"
        assert env_args["bddl_file"].endswith(task + ".bddl")
        if not fixed:
            # python json.dumps default separators, insertion order
            assert is_str_attr(d, "env_args") == json.dumps(env_args)
        pi = json.loads(is_str_attr(d, "problem_info"))
        assert list(pi.keys()) == ["problem_name", "domain_name", "language_instruction"]
        lang = task.split("SCENE", 1)[1].split("_", 1)[1].replace("_", " ")
        assert pi["language_instruction"] == lang, (pi, lang)
        assert is_str_attr(d, "macros_image_convention") == "opengl"
        assert is_str_attr(d, "tag") == "libero-v1"
        assert is_str_attr(d, "env_name").startswith("Libero_")
        assert is_str_attr(d, "bddl_file_name").endswith(task + ".bddl")
        keys = list(d.keys())
        n = is_i64(d, "num_demos")
        assert n == 11 == len(keys)
        # byte order listing: demo_10 comes before demo_2
        assert keys.index("demo_10") < keys.index("demo_2"), keys
        assert sorted(keys, key=lambda k: int(k[5:])) == [f"demo_{i}" for i in range(n)]
        total, lengths = 0, set()
        for k in keys:
            g = d[k]
            assert list(g.keys()) == ["actions", "dones", "obs", "rewards", "robot_states", "states"], list(g.keys())
            assert list(g["obs"].keys()) == ["agentview_rgb", "ee_ori", "ee_pos", "ee_states", "eye_in_hand_rgb",
                                             "gripper_states", "joint_states"], list(g["obs"].keys())
            assert sorted(g.attrs.keys()) == ["init_state", "model_file", "num_samples"]
            T = is_i64(g, "num_samples")
            total += T
            lengths.add(T)
            assert is_str_attr(g, "model_file").startswith('<mujoco model="base">')
            S = g["states"].shape[1]
            init = g.attrs["init_state"]
            assert g.attrs.get_id("init_state").dtype == np.dtype("<f8") and init.shape == (S,)
            np.testing.assert_array_equal(init, g["states"][0])
            want = {"actions": ((T, 7), "<f8"), "dones": ((T,), "|u1"), "rewards": ((T,), "|u1"),
                    "robot_states": ((T, 9), "<f8"), "states": ((T, S), "<f8"),
                    "obs/agentview_rgb": ((T, 128, 128, 3), "|u1"), "obs/eye_in_hand_rgb": ((T, 128, 128, 3), "|u1"),
                    "obs/ee_pos": ((T, 3), "<f8"), "obs/ee_ori": ((T, 3), "<f8"), "obs/ee_states": ((T, 6), "<f8"),
                    "obs/gripper_states": ((T, 2), "<f8"), "obs/joint_states": ((T, 7), "<f8")}
            for name, (shape, dt) in want.items():
                ds = g[name]
                assert ds.shape == shape and ds.dtype == np.dtype(dt), (name, ds.shape, ds.dtype)
                assert ds.chunks is None and ds.compression is None and not ds.id.get_create_plist().get_nfilters(), name
                assert ds.id.get_create_plist().get_layout() == h5py.h5d.CONTIGUOUS, name
            a = g["actions"][()]
            assert np.all(np.abs(a[:, :6]) <= 1.0) and set(np.unique(a[:, 6])) <= {-1.0, 1.0}
            for name in ["dones", "rewards"]:
                v = g[name][()]
                assert v[-1] == 1 and not v[:-1].any(), name
            obs = g["obs"]
            np.testing.assert_array_equal(obs["ee_states"][()], np.hstack([obs["ee_pos"][()], obs["ee_ori"][()]]))
            gs = obs["gripper_states"][()]
            np.testing.assert_array_equal(gs[:, 0], -gs[:, 1])
            assert np.all(gs[:, 0] >= 0) and np.all(gs[:, 0] <= 0.04 + 1e-12)
            rs = g["robot_states"][()]
            np.testing.assert_array_equal(rs[:, :2], gs)
            np.testing.assert_array_equal(rs[:, 2:5], obs["ee_pos"][()])
            np.testing.assert_allclose(np.linalg.norm(rs[:, 5:], axis=1), 1.0, atol=1e-9)
            # ee_ori is quat2axisangle of robot_states' (x, y, z, w) quaternion
            q = rs[:, 5:]
            ang = 2 * np.arccos(np.clip(q[:, 3], -1, 1))
            axis = q[:, :3] / np.sqrt(np.maximum(1 - q[:, 3] ** 2, 1e-24))[:, None]
            np.testing.assert_allclose(obs["ee_ori"][()], axis * ang[:, None], atol=1e-9)
            # stored upside down: the wall (uniform rows) is at the bottom of the stored image
            img = obs["agentview_rgb"][0]
            assert (img[-1] == img[-1, 60]).all() and not (img[0] == img[0, 60]).all()
        assert is_i64(d, "total") == total
        assert len(lengths) > 1, "demo lengths should differ"
        # the state width of the task's scene, as in the released files
        rows = [l.split("\t") for l in open(sys.argv[3]).read().splitlines()[1:]]
        assert S == {r[2]: int(r[4]) for r in rows}[task], (fn, S)
print("schema ok")
"#;

fn check_schema(fixed: bool) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("synth");
    let mut args = vec![
        "synth",
        "--out",
        out.to_str().unwrap(),
        "--tasks",
        "2",
        "--demos",
        "11",
        "--min-steps",
        "5",
        "--max-steps",
        "12",
        "--seed",
        "0",
    ];
    if fixed {
        args.push("--fixed-strings");
    }
    let (ok, _, err) = common::run_ljepa(&args);
    assert!(ok, "synth failed: {err}");
    let script = dir.path().join("check.py");
    std::fs::write(&script, SCHEMA_CHECK).unwrap();
    let o = std::process::Command::new(common::python())
        .arg(&script)
        .arg(&out)
        .arg(if fixed { "fixed" } else { "vlen" })
        .arg(common::root().join("src/data/libero_tasks.tsv"))
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "h5py schema check failed:\n{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn synth_files_have_the_released_schema_per_h5py() {
    check_schema(false);
}

#[test]
fn synth_fixed_length_strings_per_h5py() {
    check_schema(true);
}

#[test]
fn synth_is_reproducible_and_seed_dependent() {
    let dir = tempfile::tempdir().unwrap();
    let run = |name: &str, seed: &str| {
        let out = dir.path().join(name);
        let (ok, _, err) = common::run_ljepa(&[
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--tasks",
            "1",
            "--demos",
            "2",
            "--min-steps",
            "5",
            "--max-steps",
            "9",
            "--seed",
            seed,
        ]);
        assert!(ok, "{err}");
        let f = std::fs::read_dir(out.join("libero_10"))
            .unwrap()
            .map(|e| e.unwrap().path())
            // the task file, not its ground-truth side file (.truth.h5)
            .find(|p| p.extension().is_some_and(|x| x == "hdf5"))
            .unwrap();
        std::fs::read(f).unwrap()
    };
    let a = run("a", "5");
    assert!(
        a == run("b", "5"),
        "same seed must give byte-identical files"
    );
    assert!(a != run("c", "6"), "another seed must give other demos");
}

#[test]
fn the_future_depends_on_the_action() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let start = Scene::random(3, &mut rng);
    let o = start.objects[0].pos;
    // Put the gripper just behind object 0 at table height, on the table's inner side (the
    // gripper is kept 2 cm inside the table's edge), then push through it toward the edge …
    let side = if o[0] < 0.0 { 1.0 } else { -1.0 };
    let mut pushed = start.clone();
    // 1 cm short of contact with the fingers wide open, whatever the object's and the fingers'
    // drawn sizes
    let mut wide = start.clone();
    wide.finger = FINGER_OPEN;
    let gap = start.objects[0].radius + wide.gripper_radius() + 0.01;
    pushed.gripper = [o[0] + side * gap, o[1], 0.01];
    let mut idle = pushed.clone();
    for _ in 0..6 {
        pushed.step(&[-side, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
        idle.step(&[0.0; 7]);
    }
    let moved = (o[0] - pushed.objects[0].pos[0]) * side;
    assert!(moved > 0.03, "the pushed object moved only {moved} m");
    assert_eq!(idle.objects[0].pos, o, "without contact nothing moves");
    // … the same motion high above the table moves nothing
    let mut high = start.clone();
    high.gripper = [o[0] - 0.09, o[1], 0.2];
    for _ in 0..8 {
        high.step(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    }
    assert_eq!(high.objects[0].pos, o);
    // and the images tell the futures apart
    assert_ne!(pushed.render_agentview(128), idle.render_agentview(128));
    // gripper command: +1 closes the fingers, -1 opens them (robosuite convention)
    let mut g = start.clone();
    for _ in 0..10 {
        g.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    }
    assert!(g.finger < 1e-9);
    for _ in 0..10 {
        g.step(&[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]);
    }
    assert!((g.finger - 0.04).abs() < 1e-9);
}
