//! The LIBERO reader on synthetic files: demo order, lengths, language, flips, both string
//! kinds, the OpenVLA variant, and every rejection (each message must name file and demo).

use std::path::{Path, PathBuf};

use hdf5::types::TypeDescriptor;
use libero_jepa::data::libero::{
    read_string_attr, split_task_name, task_name_from_path, task_table, Flip, TaskFile, Variant,
};
use libero_jepa::data::synth::{write_dataset, SynthOptions, SynthVariant, WINDOW_RGB};
use ndarray::{Array2, Array4};

fn small(tasks: usize, demos: usize) -> SynthOptions {
    SynthOptions {
        tasks,
        demos,
        seed: 3,
        min_steps: 6,
        max_steps: 14,
        ..Default::default()
    }
}

fn synth(dir: &Path, opts: &SynthOptions) -> Vec<PathBuf> {
    write_dataset(dir, opts).expect("synth")
}

#[test]
fn demos_sorted_by_number_with_their_lengths_and_language() {
    let dir = tempfile::tempdir().unwrap();
    let files = synth(dir.path(), &small(2, 12));
    assert_eq!(files.len(), 2);
    let table = task_table();
    for f in &files {
        let t = TaskFile::open(f).unwrap();
        // HDF5 lists demo_10 before demo_2; the reader must not.
        let raw = hdf5::File::open(f)
            .unwrap()
            .group("data")
            .unwrap()
            .member_names()
            .unwrap();
        assert!(raw.iter().position(|n| n == "demo_10") < raw.iter().position(|n| n == "demo_2"));
        let idx: Vec<usize> = t.demos.iter().map(|d| d.index).collect();
        assert_eq!(idx, (0..12).collect::<Vec<_>>());
        let h = hdf5::File::open(f).unwrap();
        let mut lens = vec![];
        for d in &t.demos {
            let n = h
                .dataset(&format!("data/{}/actions", d.key))
                .unwrap()
                .shape()[0];
            assert_eq!(d.len, n, "{}", d.key);
            lens.push(n);
        }
        lens.sort();
        lens.dedup();
        assert!(lens.len() > 1, "demos should have different lengths");
        let row = table
            .iter()
            .find(|r| r.task_name == t.task_name)
            .expect("task from the table");
        assert_eq!(t.language, row.language);
        assert_eq!(t.language_stored.as_deref(), Some(row.language.as_str()));
        assert_eq!(t.suite.as_deref(), Some(row.suite.as_str()));
        assert_eq!(t.variant, Variant::Released);
        assert_eq!(t.image_hw, (128, 128));
        // the 8-dim proprio is ee_pos | ee_ori | gripper_states, row by row
        let d = &t.demos[3];
        let demo = t.read_demo(d, &[0, 2, 4], Flip::Vertical).unwrap();
        let pos: Array2<f64> = h
            .dataset(&format!("data/{}/obs/ee_pos", d.key))
            .unwrap()
            .read_2d()
            .unwrap();
        let ori: Array2<f64> = h
            .dataset(&format!("data/{}/obs/ee_ori", d.key))
            .unwrap()
            .read_2d()
            .unwrap();
        let grip: Array2<f64> = h
            .dataset(&format!("data/{}/obs/gripper_states", d.key))
            .unwrap()
            .read_2d()
            .unwrap();
        for i in 0..d.len {
            let want: Vec<f64> = pos
                .row(i)
                .iter()
                .chain(ori.row(i).iter())
                .chain(grip.row(i).iter())
                .copied()
                .collect();
            assert_eq!(&demo.proprio[i * 8..i * 8 + 8], &want[..]);
        }
        assert_eq!(demo.actions.len(), d.len * 7);
    }
}

#[test]
fn task_names_and_language_parse_like_libero() {
    let p = Path::new("/x/libero_90/KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet_demo.hdf5");
    let name = task_name_from_path(p).unwrap();
    assert_eq!(name, "KITCHEN_SCENE10_close_the_top_drawer_of_the_cabinet");
    assert_eq!(
        split_task_name(&name),
        Some((
            "KITCHEN_SCENE10".to_string(),
            "close the top drawer of the cabinet".to_string()
        ))
    );
    assert_eq!(
        split_task_name(
            "LIVING_ROOM_SCENE2_put_both_the_cream_cheese_box_and_the_butter_in_the_basket"
        )
        .unwrap()
        .0,
        "LIVING_ROOM_SCENE2"
    );
    // every task of the table parses to its filename-derived language
    for t in task_table() {
        assert_eq!(
            split_task_name(&t.task_name).unwrap().1,
            t.language,
            "{}",
            t.task_name
        );
    }
    assert_eq!(task_table().len(), 100);
}

#[test]
fn flips_vertical_rotate180_and_none() {
    let dir = tempfile::tempdir().unwrap();
    let f = &synth(dir.path(), &small(1, 2))[0];
    let t = TaskFile::open(f).unwrap();
    let d = &t.demos[1];
    let frames = [0usize, 3, 6];
    let raw: Array4<u8> = hdf5::File::open(f)
        .unwrap()
        .dataset(&format!("data/{}/obs/agentview_rgb", d.key))
        .unwrap()
        .read()
        .unwrap();
    let none = t.read_demo(d, &frames, Flip::None).unwrap();
    let vert = t.read_demo(d, &frames, Flip::Vertical).unwrap();
    let rot = t.read_demo(d, &frames, Flip::Rotate180).unwrap();
    let s = 128;
    let px = |v: &[u8], i: usize, y: usize, x: usize| -> [u8; 3] {
        let o = ((i * s + y) * s + x) * 3;
        [v[o], v[o + 1], v[o + 2]]
    };
    for (i, &fr) in frames.iter().enumerate() {
        for &(y, x) in &[(0, 0), (5, 17), (127, 3), (64, 127), (100, 50)] {
            let r = [raw[[fr, y, x, 0]], raw[[fr, y, x, 1]], raw[[fr, y, x, 2]]];
            assert_eq!(px(&none.rgb, i, y, x), r);
            assert_eq!(px(&vert.rgb, i, s - 1 - y, x), r);
            assert_eq!(px(&rot.rgb, i, s - 1 - y, s - 1 - x), r);
        }
        // upright after the vertical flip: the window sits top-left; rotate180 mirrors it to the right
        assert_eq!(px(&vert.rgb, i, 6, 8), WINDOW_RGB);
        assert_eq!(px(&rot.rgb, i, 6, s - 1 - 8), WINDOW_RGB);
        assert_ne!(px(&none.rgb, i, 6, 8), WINDOW_RGB);
    }
}

#[test]
fn fixed_length_string_attributes_read_like_vlen_ones() {
    let dir = tempfile::tempdir().unwrap();
    let vlen = &synth(&dir.path().join("v"), &small(1, 2))[0];
    let fixed = &synth(
        &dir.path().join("f"),
        &SynthOptions {
            fixed_strings: true,
            ..small(1, 2)
        },
    )[0];
    let fv = hdf5::File::open(vlen).unwrap();
    let ff = hdf5::File::open(fixed).unwrap();
    let dv = fv.group("data").unwrap();
    let df = ff.group("data").unwrap();
    assert_eq!(
        dv.attr("tag")
            .unwrap()
            .dtype()
            .unwrap()
            .to_descriptor()
            .unwrap(),
        TypeDescriptor::VarLenUnicode
    );
    assert!(matches!(
        df.attr("tag")
            .unwrap()
            .dtype()
            .unwrap()
            .to_descriptor()
            .unwrap(),
        TypeDescriptor::FixedAscii(9)
    ));
    for a in [
        "tag",
        "problem_info",
        "env_args",
        "env_name",
        "bddl_file_name",
        "macros_image_convention",
    ] {
        assert_eq!(
            read_string_attr(&dv, a).unwrap(),
            read_string_attr(&df, a).unwrap(),
            "{a}"
        );
    }
    assert_eq!(read_string_attr(&df, "tag").unwrap(), "libero-v1");
    let mv = read_string_attr(&dv.group("demo_0").unwrap(), "model_file").unwrap();
    assert!(mv.starts_with("<mujoco model=\"base\">"));
    assert_eq!(
        read_string_attr(&df.group("demo_0").unwrap(), "model_file").unwrap(),
        mv
    );
    let (tv, tf) = (
        TaskFile::open(vlen).unwrap(),
        TaskFile::open(fixed).unwrap(),
    );
    assert_eq!(tv.language_stored, tf.language_stored);
    assert!(tf.language_stored.is_some());
}

#[test]
fn openvla_variant_with_gaps_256px_and_no_attributes() {
    let dir = tempfile::tempdir().unwrap();
    let opts = SynthOptions {
        variant: SynthVariant::Openvla,
        ..small(1, 8)
    };
    let f = &synth(dir.path(), &opts)[0];
    let h = hdf5::File::open(f).unwrap();
    assert!(h.group("data").unwrap().attr_names().unwrap().is_empty());
    assert!(h
        .group("data/demo_0")
        .unwrap()
        .attr_names()
        .unwrap()
        .is_empty());
    let t = TaskFile::open(f).unwrap();
    assert_eq!(t.variant, Variant::Derived);
    assert_eq!(t.image_hw, (256, 256));
    assert!(t.language_stored.is_none());
    assert_eq!(t.language, split_task_name(&t.task_name).unwrap().1);
    let idx: Vec<usize> = t.demos.iter().map(|d| d.index).collect();
    assert_eq!(idx, vec![0, 1, 2, 4, 5, 6, 8, 9]);
    let demo = t.read_demo(&t.demos[3], &[0, 4], Flip::Vertical).unwrap();
    assert_eq!(demo.rgb.len(), 2 * 256 * 256 * 3);
    assert_eq!(demo.index, 4);
}

/// A good synthetic file copied to `dir/name`, then changed by `edit`.
fn broken(dir: &Path, name: &str, edit: impl FnOnce(&hdf5::File)) -> PathBuf {
    let src = dir.join("good");
    if !src.exists() {
        synth(&src, &small(1, 3));
    }
    let good = std::fs::read_dir(src.join("libero_10"))
        .unwrap()
        .map(|e| e.unwrap().path())
        // the task file, not its ground-truth side file (.truth.h5)
        .find(|p| p.extension().is_some_and(|x| x == "hdf5"))
        .unwrap();
    let d = dir.join(name);
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join(good.file_name().unwrap());
    std::fs::copy(&good, &p).unwrap();
    let f = hdf5::File::open_rw(&p).unwrap();
    edit(&f);
    f.close().unwrap();
    p
}

fn rejects(p: &Path, demo: Option<&str>, words: &str) {
    let e = format!("{:#}", TaskFile::open(p).expect_err("must be rejected"));
    assert!(
        e.contains(&p.display().to_string()),
        "message does not name the file: {e}"
    );
    if let Some(d) = demo {
        assert!(e.contains(d), "message does not name {d}: {e}");
    }
    assert!(e.contains(words), "message lacks `{words}`: {e}");
}

#[test]
fn rejects_broken_files_naming_file_and_demo() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();

    // not HDF5 at all, and a truncated download
    let p = dir.join("KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5");
    std::fs::write(&p, b"not an hdf5 file").unwrap();
    rejects(&p, None, "cannot open as HDF5");
    let t = broken(dir, "truncated", |_| {});
    let len = std::fs::metadata(&t).unwrap().len();
    std::fs::OpenOptions::new()
        .write(true)
        .open(&t)
        .unwrap()
        .set_len(len / 3)
        .unwrap();
    rejects(&t, None, "cannot open as HDF5");

    let no_data = dir.join("nodata/KITCHEN_SCENE1_put_the_black_bowl_on_the_plate_demo.hdf5");
    std::fs::create_dir_all(no_data.parent().unwrap()).unwrap();
    hdf5::File::create(&no_data)
        .unwrap()
        .create_group("mask")
        .unwrap();
    rejects(&no_data, None, "no `data` group");

    let p = broken(dir, "empty", |f| {
        for k in ["demo_0", "demo_1", "demo_2"] {
            f.group("data").unwrap().unlink(k).unwrap();
        }
    });
    rejects(&p, None, "holds no demo_<i> groups");

    let p = broken(dir, "member", |f| {
        f.group("data").unwrap().create_group("demo_x").unwrap();
    });
    rejects(&p, Some("data/demo_x"), "unexpected member");

    let p = broken(dir, "noactions", |f| {
        f.group("data/demo_1").unwrap().unlink("actions").unwrap()
    });
    rejects(&p, Some("data/demo_1"), "missing dataset `actions`");

    let p = broken(dir, "noimages", |f| {
        f.group("data/demo_2/obs")
            .unwrap()
            .unlink("agentview_rgb")
            .unwrap()
    });
    rejects(
        &p,
        Some("data/demo_2"),
        "missing dataset `obs/agentview_rgb`",
    );

    let p = broken(dir, "width", |f| {
        let g = f.group("data/demo_0").unwrap();
        let t = g.dataset("actions").unwrap().shape()[0];
        g.unlink("actions").unwrap();
        g.new_dataset_builder()
            .with_data(&Array2::<f64>::zeros((t, 6)))
            .create("actions")
            .unwrap();
    });
    rejects(&p, Some("data/demo_0"), "expected [T, 7]");

    let p = broken(dir, "frames", |f| {
        let g = f.group("data/demo_1/obs").unwrap();
        let t = g.dataset("agentview_rgb").unwrap().shape()[0];
        g.unlink("agentview_rgb").unwrap();
        g.new_dataset_builder()
            .with_data(&Array4::<u8>::zeros((t - 1, 128, 128, 3)))
            .create("agentview_rgb")
            .unwrap();
    });
    rejects(&p, Some("data/demo_1"), "frames but `actions` has");

    let p = broken(dir, "dtype", |f| {
        let g = f.group("data/demo_1/obs").unwrap();
        let t = g.dataset("agentview_rgb").unwrap().shape()[0];
        g.unlink("agentview_rgb").unwrap();
        g.new_dataset_builder()
            .with_data(&Array4::<f32>::zeros((t, 8, 8, 3)))
            .create("agentview_rgb")
            .unwrap();
    });
    rejects(&p, Some("data/demo_1"), "is not uint8");

    let p = broken(dir, "gripper", |f| {
        let g = f.group("data/demo_2/obs").unwrap();
        let t = g.dataset("gripper_states").unwrap().shape()[0];
        g.unlink("gripper_states").unwrap();
        g.new_dataset_builder()
            .with_data(&Array2::<f64>::zeros((t + 2, 2)))
            .create("gripper_states")
            .unwrap();
    });
    rejects(&p, Some("data/demo_2"), "`obs/gripper_states` has");

    // without ee_pos the reader falls back to ee_states (= ee_pos | ee_ori); without both it must refuse
    let p = broken(dir, "proprio", |f| {
        let obs = f.group("data/demo_0/obs").unwrap();
        obs.unlink("ee_pos").unwrap();
        obs.unlink("ee_states").unwrap();
    });
    rejects(&p, Some("data/demo_0"), "missing dataset `obs/ee_pos`");
    let p = broken(dir, "ee_states_only", |f| {
        f.group("data/demo_0/obs")
            .unwrap()
            .unlink("ee_pos")
            .unwrap()
    });
    let t = TaskFile::open(&p).unwrap();
    let full = TaskFile::open(&dir.join("good/libero_10").join(p.file_name().unwrap())).unwrap();
    let a = t.read_demo(&t.demos[0], &[0], Flip::None).unwrap();
    let b = full.read_demo(&full.demos[0], &[0], Flip::None).unwrap();
    assert_eq!(a.proprio, b.proprio);

    let p = broken(dir, "num_samples", |f| {
        f.group("data/demo_2")
            .unwrap()
            .attr("num_samples")
            .unwrap()
            .write_scalar(&999i64)
            .unwrap();
    });
    rejects(&p, Some("data/demo_2"), "num_samples = 999");

    // readable schema but a NaN action: rejected when the demo is read
    let p = broken(dir, "nan", |f| {
        let ds = f.dataset("data/demo_1/actions").unwrap();
        let mut a: Array2<f64> = ds.read_2d().unwrap();
        a[[2, 3]] = f64::NAN;
        ds.write(&a).unwrap();
    });
    let t = TaskFile::open(&p).unwrap();
    let e = format!(
        "{:#}",
        t.read_demo(&t.demos[1], &[0], Flip::Vertical).unwrap_err()
    );
    assert!(
        e.contains(&p.display().to_string())
            && e.contains("data/demo_1")
            && e.contains("non-finite"),
        "{e}"
    );

    // a name without a scene prefix and no problem_info: no way to tell the language
    let p = broken(dir, "noname", |f| {
        f.group("data")
            .unwrap()
            .delete_attr("problem_info")
            .unwrap()
    });
    let q = p.with_file_name("some_task_demo.hdf5");
    std::fs::rename(&p, &q).unwrap();
    rejects(&q, None, "cannot derive the task language");
}
