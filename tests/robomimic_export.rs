//! `ljepa robomimic` (`data::robomimic`): sidecars of the LIBERO files whose `obs/slots` holds the
//! extracted slots, one row per raw step ("hold": step t holds kept frame K·⌊t/K⌋'s slots,
//! clamped to the last kept frame), every other dataset an external link to the LIBERO file; and
//! its refusals (exit 1 with a message naming the file, never a panic). robomimic itself reads
//! them in python/tests/test_robomimic.py.

mod common;

use std::path::{Path, PathBuf};

use common::{run_ljepa, synth_and_extract_tiny};
use libero_jepa::data::robomimic::hold_frame;
use libero_jepa::io::sha256_file;
use serde_json::Value;

const SYNTH: [&str; 10] = [
    "--tasks",
    "2",
    "--demos",
    "3",
    "--seed",
    "11",
    "--min-steps",
    "29",
    "--max-steps",
    "43",
];

fn synth_args(seed: &str) -> Vec<&str> {
    let mut a = SYNTH.to_vec();
    a[5] = seed;
    a.extend(["--image-size", "32", "--no-truth"]);
    a
}

/// The two tests take turns. Each opens HDF5 files in this process (write_robomimic, open_rw)
/// while the other spawns `ljepa`; HDF5 opens its files without close-on-exec and holds an
/// flock on them, so a child spawned meanwhile inherits the descriptor and keeps the lock for
/// its whole life, and the next open of that file fails with "unable to lock file, errno = 11"
/// (2 of 3 runs side by side on 2026-12-25; reproduced with h5py: open, spawn a child without
/// closing descriptors, close, reopen for writing).
fn serial() -> std::sync::MutexGuard<'static, ()> {
    static TURN: std::sync::Mutex<()> = std::sync::Mutex::new(());
    TURN.lock().unwrap_or_else(|e| e.into_inner())
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn manifest(slots: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(slots.join("manifest.json")).unwrap()).unwrap()
}

fn export(slots: &Path, data: &Path, out: &Path, extra: &[&str]) -> (bool, String, String) {
    let mut args = vec![
        "robomimic",
        "--slots",
        s(slots),
        "--data",
        s(data),
        "--out",
        s(out),
    ];
    args.extend_from_slice(extra);
    run_ljepa(&args)
}

fn refused(r: (bool, String, String), want: &str) {
    let (ok, _, err) = r;
    assert!(!ok, "expected a refusal mentioning {want:?}");
    assert!(err.contains(want), "expected {want:?} in: {err}");
    assert!(!err.contains("panicked"), "a panic: {err}");
}

fn read_f32(g: &hdf5::Group, name: &str) -> (Vec<usize>, Vec<f32>) {
    let d = g.dataset(name).unwrap();
    (d.shape(), d.read_raw::<f32>().unwrap())
}

#[test]
fn sidecars_hold_every_demos_slots_and_link_the_rest() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let slots = synth_and_extract_tiny(dir.path(), &synth_args("11"));
    let data = dir.path().join("data");
    let out = dir.path().join("rm");
    let (ok, stdout, err) = export(&slots, &data, &out, &[]);
    assert!(ok, "robomimic failed: {err}");
    let m = manifest(&slots);
    let k = m["frameskip"].as_u64().unwrap() as usize;
    let (n, d) = (
        m["num_slots"].as_u64().unwrap() as usize,
        m["slot_dim"].as_u64().unwrap() as usize,
    );
    let msha = sha256_file(&slots.join("manifest.json")).unwrap();
    let tasks = m["tasks"].as_array().unwrap();
    assert_eq!(stdout.lines().count(), tasks.len());
    let mut demos_checked = 0;
    for t in tasks {
        let rel = t["output_file"].as_str().unwrap();
        let src_path = data.join(t["source_file"].as_str().unwrap());
        let side = hdf5::File::open(out.join(rel)).unwrap();
        let sf = hdf5::File::open(slots.join(rel)).unwrap();
        let src = hdf5::File::open(&src_path).unwrap();
        let attr = |name: &str| libero_jepa::data::libero::read_string_attr(&side, name).unwrap();
        assert_eq!(attr("format"), "ljepa-robomimic");
        assert_eq!(attr("alignment"), "hold");
        assert_eq!(attr("slots_manifest_sha256"), msha);
        assert_eq!(attr("source_sha256"), t["source_sha256"].as_str().unwrap());
        assert_eq!(attr("source_sha256"), sha256_file(&src_path).unwrap());
        assert_eq!(
            attr("slots_file_sha256"),
            sha256_file(&slots.join(rel)).unwrap()
        );
        // the link target is relative to the sidecar's folder
        let target = PathBuf::from(attr("source_file"));
        assert!(target.is_relative());
        assert_eq!(
            std::fs::canonicalize(out.join(rel).parent().unwrap().join(&target)).unwrap(),
            std::fs::canonicalize(&src_path).unwrap()
        );
        // the sidecar is small: the images are not in it
        let size = std::fs::metadata(out.join(rel)).unwrap().len();
        assert!(
            size < std::fs::metadata(&src_path).unwrap().len() / 4,
            "{size} bytes"
        );
        let num_demos = |f: &hdf5::File| {
            libero_jepa::data::libero::read_int_attr(&f.group("data").unwrap(), "num_demos")
                .unwrap()
        };
        assert_eq!(num_demos(&side), num_demos(&src));
        for demo in t["demos"].as_array().unwrap() {
            let key = demo["key"].as_str().unwrap();
            let (sg, kg, og) = (
                side.group(&format!("data/{key}")).unwrap(),
                sf.group(&format!("data/{key}")).unwrap(),
                src.group(&format!("data/{key}")).unwrap(),
            );
            let steps = demo["raw_steps"].as_u64().unwrap() as usize;
            assert_eq!(
                libero_jepa::data::libero::read_int_attr(&sg, "num_samples").unwrap() as usize,
                steps
            );
            let (kshape, kept) = read_f32(&kg, "slots");
            assert_eq!(kshape[1..], [n, d]);
            let t_kept = kshape[0];
            assert_eq!(t_kept, demo["frames"].as_u64().unwrap() as usize);
            let (shape, rows) = read_f32(&sg, "obs/slots");
            assert_eq!(shape, [steps, n * d], "{rel} {key}");
            let frames: Vec<i64> = sg.dataset("slots_frame_index").unwrap().read_raw().unwrap();
            let kept_index: Vec<i64> = kg.dataset("frame_index").unwrap().read_raw().unwrap();
            let row = n * d;
            for step in 0..steps {
                let f = hold_frame(step, k, t_kept);
                assert_eq!(frames[step] as usize, f);
                assert!(f <= step && (step - f < k || f == (t_kept - 1) * k));
                assert_eq!(kept_index[f / k] as usize, f);
                assert_eq!(
                    rows[step * row..(step + 1) * row],
                    kept[(f / k) * row..(f / k + 1) * row],
                    "{rel} {key} step {step}"
                );
            }
            // the tail after the last kept frame repeats it
            assert_eq!(
                rows[(steps - 1) * row..],
                kept[(t_kept - 1) * row..t_kept * row]
            );
            // everything else reads through the links as in the source
            for name in ["actions", "obs/gripper_states", "obs/ee_pos"] {
                assert_eq!(
                    sg.dataset(name).unwrap().read_raw::<f64>().unwrap(),
                    og.dataset(name).unwrap().read_raw::<f64>().unwrap(),
                    "{rel} {key} {name}"
                );
            }
            assert_eq!(
                sg.dataset("obs/agentview_rgb")
                    .unwrap()
                    .read_raw::<u8>()
                    .unwrap(),
                og.dataset("obs/agentview_rgb")
                    .unwrap()
                    .read_raw::<u8>()
                    .unwrap()
            );
            demos_checked += 1;
        }
    }
    assert_eq!(demos_checked, 6);
    // another key, and the library function gives the same rows
    let lib_out = dir.path().join("lib");
    let written = libero_jepa::data::robomimic::write_robomimic(
        &libero_jepa::data::robomimic::RobomimicOptions {
            slots: slots.clone(),
            data: data.clone(),
            out: lib_out.clone(),
            key: "object_slots".into(),
            force: false,
        },
    )
    .unwrap();
    assert_eq!(written.len(), 2);
    for t in tasks {
        let rel = t["output_file"].as_str().unwrap();
        let a = hdf5::File::open(out.join(rel)).unwrap();
        let b = hdf5::File::open(lib_out.join(rel)).unwrap();
        for key in a.group("data").unwrap().member_names().unwrap() {
            assert_eq!(
                read_f32(&a.group(&format!("data/{key}")).unwrap(), "obs/slots"),
                read_f32(
                    &b.group(&format!("data/{key}")).unwrap(),
                    "obs/object_slots"
                )
            );
        }
    }
}

#[test]
fn refusals_name_the_file() {
    let _serial = serial();
    let dir = tempfile::tempdir().unwrap();
    let slots = synth_and_extract_tiny(dir.path(), &synth_args("11"));
    let data = dir.path().join("data");
    let out = dir.path().join("rm");
    let m = manifest(&slots);
    let t0 = &m["tasks"][0];
    let rel = t0["output_file"].as_str().unwrap().to_string();

    // an existing output without --force; with it, replaced
    assert!(export(&slots, &data, &out, &[]).0);
    refused(export(&slots, &data, &out, &[]), "exists (pass --force");
    let (ok, _, err) = export(&slots, &data, &out, &["--force"]);
    assert!(ok, "{err}");

    // the same tasks drawn at another image size: same file names, other contents
    let other = dir.path().join("other");
    let mut other_args = vec!["synth", "--out", s(&other)];
    other_args.extend(synth_args("11"));
    let size = other_args
        .iter()
        .position(|a| *a == "--image-size")
        .unwrap();
    other_args[size + 1] = "24";
    let (ok, _, err) = run_ljepa(&other_args);
    assert!(ok, "{err}");
    let fresh = dir.path().join("fresh");
    refused(export(&slots, &other, &fresh, &[]), "SHA-256");
    // one task file alone, of another seed; and a file of no task
    let other_file = other.join(t0["source_file"].as_str().unwrap());
    refused(
        export(&slots, &other_file, &fresh, &[]),
        "another version of this file",
    );
    let stray = dir.path().join("stray.hdf5");
    std::fs::write(&stray, b"not hdf5").unwrap();
    refused(export(&slots, &stray, &fresh, &[]), "not a task file of");
    // a data folder without the task files
    refused(export(&slots, dir.path(), &fresh, &[]), "does not hold it");
    refused(
        export(&slots, &dir.path().join("nope"), &fresh, &[]),
        "no such file or folder",
    );
    // a key the file already has, and a key that is not a name
    refused(
        export(&slots, &data, &fresh, &["--key", "agentview_rgb"]),
        "already has an observation `agentview_rgb`",
    );
    refused(export(&slots, &data, &fresh, &["--key", "a/b"]), "--key");
    // writing over the sources
    refused(
        export(&slots, &data, &data, &["--force"]),
        "would replace its own input",
    );
    refused(
        export(&slots, &data, &slots, &["--force"]),
        "would replace its own input",
    );
    // not a slot folder
    refused(export(&data, &data, &fresh, &[]), "manifest");
    assert!(!fresh.exists(), "a refused run wrote something");

    // a slot file that lost a demo
    let copy = |name: &str| {
        let c = dir.path().join(name);
        let (ok, _, err) = run_cp(&slots, &c);
        assert!(ok, "{err}");
        c
    };
    let lost = copy("lost");
    {
        let f = hdf5::File::open_rw(lost.join(&rel)).unwrap();
        f.group("data").unwrap().unlink("demo_1").unwrap();
    }
    refused(
        export(&lost, &data, &fresh, &[]),
        &format!("{}: holds 2 demos", lost.join(&rel).display()),
    );
    // slots of another frameskip than the manifest's (frame counts do not match)
    let skip = copy("skip");
    let text = std::fs::read_to_string(skip.join("manifest.json")).unwrap();
    std::fs::write(
        skip.join("manifest.json"),
        text.replace("\"frameskip\": 4", "\"frameskip\": 2"),
    )
    .unwrap();
    refused(
        export(&skip, &data, &fresh, &[]),
        "frameskip 4 but the manifest",
    );
    {
        let f = hdf5::File::open_rw(skip.join(&rel)).unwrap();
        f.delete_attr("frameskip").unwrap();
        libero_jepa::io::h5::scalar_attr::<i64>(&f, "frameskip", 2).unwrap();
    }
    refused(export(&skip, &data, &fresh, &[]), "but frameskip 2 keeps");
    assert!(!fresh.exists(), "a refused run wrote something");
}

fn run_cp(from: &Path, to: &Path) -> (bool, String, String) {
    let o = std::process::Command::new("cp")
        .args(["-r", s(from), s(to)])
        .output()
        .unwrap();
    (
        o.status.success(),
        String::new(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}
