//! `ljepa figures` (the paper's Figure 2, docs/figures.md) on synthetic LIBERO data encoded with
//! the tiny encoder: the grid's size and content, byte-identical outputs across runs, the same
//! trajectory and cosines as `report`, ground-truth masks equal to `ljepa encode --decoder` on
//! the same frames read independently from the source file, and bad inputs refused.

mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use candle_core::{Device, Tensor};
use common::*;
use libero_jepa::io::read_header;
use libero_jepa::io::save_safetensors;
use libero_jepa::report::figures::layout;
use libero_jepa::util::seeded_normal;
use serde_json::Value;

const HORIZONS: &str = "1,3,5";
const CELL: usize = 48;

/// synth → extract (tiny encoder) once for all tests of this file: 2 tasks × 12 demos, so 4
/// test trajectories.
fn base() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let base = shared_test_dir("slots");
        synth_and_extract_tiny(
            &base,
            &[
                "--tasks",
                "2",
                "--demos",
                "12",
                "--min-steps",
                "60",
                "--max-steps",
                "72",
                "--seed",
                "3",
            ],
        );
        base
    })
}

fn slots() -> String {
    base().join("slots").display().to_string()
}

fn data() -> String {
    base().join("data").display().to_string()
}

fn encoder() -> String {
    fixture_dir("tiny", "encoder")
        .join("encoder_hf.safetensors")
        .display()
        .to_string()
}

/// An L2-normalising predictor (norm restoration applies) and one on raw slots (it does not).
fn predictors() -> (String, String) {
    (
        fixture_dir("tiny", "finetune")
            .join("predictor.safetensors")
            .display()
            .to_string(),
        fixture_dir("tiny", "report")
            .join("predictor_linear.safetensors")
            .display()
            .to_string(),
    )
}

/// Runs the binary; returns (exit code, stderr).
fn ljepa(args: &[&str]) -> (Option<i32>, String) {
    let out = Command::new(ljepa_bin()).args(args).output().unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// `figures` with the common options and `extra` (which may repeat or override none of them).
fn figures(out: &Path, trajectory: &str, extra: &[&str]) -> (Option<i32>, String) {
    let (s, d, e) = (slots(), data(), encoder());
    let mut args = vec![
        "figures",
        "--slots",
        &s,
        "--data",
        &d,
        "--encoder",
        &e,
        "--trajectory",
        trajectory,
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    ljepa(&args)
}

fn two_predictor_figure(out: &Path, trajectory: &str) {
    let (l2, lin) = predictors();
    let cell = CELL.to_string();
    let (code, err) = figures(
        out,
        trajectory,
        &[
            "--predictor",
            &l2,
            "--predictor",
            &lin,
            "--horizons",
            HORIZONS,
            "--cell-size",
            &cell,
        ],
    );
    assert_eq!(code, Some(0), "{err}");
}

fn read_json(path: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// (width, height, RGB bytes) of a PNG.
fn decode_png(path: &Path) -> (usize, usize, Vec<u8>) {
    let dec = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut reader = dec.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!(info.color_type, png::ColorType::Rgb);
    buf.truncate(info.buffer_size());
    (info.width as usize, info.height as usize, buf)
}

/// The PNG's pixels of grid cell (row, column), rows counted from the frame row.
fn cell_pixels(img: &(usize, usize, Vec<u8>), caption_lines: usize, r: usize, c: usize) -> Vec<u8> {
    use layout::*;
    let (w, _, px) = img;
    let x0 = MARGIN + LABEL_WIDTH + c * (CELL + GAP);
    let y0 = MARGIN + caption_lines * LINE_HEIGHT + HEADER_HEIGHT + r * (CELL + GAP);
    (0..CELL)
        .flat_map(|y| {
            let s = ((y0 + y) * w + x0) * 3;
            px[s..s + CELL * 3].to_vec()
        })
        .collect()
}

#[test]
fn figure_is_drawn_and_every_output_is_reproducible() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    two_predictor_figure(&a, "2");
    two_predictor_figure(&b, "2");
    for f in ["figures.json", "figure2.png", "figure2_masks.safetensors"] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f} differs between two runs"
        );
    }
    let json = read_json(&a.join("figures.json"));
    let caption: Vec<&str> = json["caption"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l.as_str().unwrap())
        .collect();
    // rows: frame, ground truth, two checkpoints, persistence; columns: three horizons
    let img = decode_png(&a.join("figure2.png"));
    assert_eq!(
        (img.0, img.1),
        layout::image_size(3, 5, CELL, caption.len()),
        "grid size"
    );
    assert_eq!(
        json["rows"],
        serde_json::json!([
            "frame",
            "ground truth",
            "predictor",
            "predictor_linear",
            "persistence"
        ])
    );
    assert_eq!(json["trajectory"]["index"], 2);
    assert_eq!(json["config"]["cell_size"], CELL);
    let text = caption.join(" ");
    assert!(
        text.contains("trajectory 2 of 4") && text.contains("k = 1, 3, 5"),
        "{text}"
    );
    assert!(
        text.contains("Norm restoration: predictor works on L2-normalised slots"),
        "the caption names the checkpoint whose norms are restored: {text}"
    );
    let cells = json["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 4 * 3);
    for c in cells {
        let restored = c["norm_restored"].as_bool().unwrap();
        assert_eq!(restored, c["row"] == "predictor", "{c}");
        assert_eq!(
            c["matched_cosine_to_gt"].is_null(),
            c["row"] == "ground truth"
        );
    }
    // the picture shows what the masks file says: the frame row is the stored frames, and each
    // mask cell is the frame tinted by the stored labels' colours
    let t = load(&a.join("figure2_masks.safetensors"));
    assert_eq!(&t["masks"].dims()[..2], &[4, 3]);
    let frames = t["frames"].to_dtype(candle_core::DType::U8).unwrap();
    let labels = &t["labels"];
    for c in 0..3 {
        let frame = frames
            .get(c)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<u8>()
            .unwrap();
        assert_eq!(
            cell_pixels(&img, caption.len(), 0, c),
            frame,
            "frame cell {c}"
        );
        for r in 0..4 {
            let px = cell_pixels(&img, caption.len(), r + 1, c);
            let lab = labels
                .get(r)
                .unwrap()
                .get(c)
                .unwrap()
                .flatten_all()
                .unwrap();
            let lab = lab.to_vec1::<u8>().unwrap();
            // an interior pixel (no region boundary to its right or below) blends its slot's colour
            let i = (0..CELL * CELL)
                .find(|&i| {
                    let (y, x) = (i / CELL, i % CELL);
                    x + 1 < CELL && y + 1 < CELL && lab[i + 1] == lab[i] && lab[i + CELL] == lab[i]
                })
                .unwrap();
            let col = libero_jepa::report::figures::PALETTE[lab[i] as usize];
            for ch in 0..3 {
                let want = (0.5 * frame[i * 3 + ch] as f32 + 0.5 * col[ch] as f32).round() as u8;
                assert_eq!(px[i * 3 + ch], want, "row {r} column {c} pixel {i}");
            }
        }
    }
    // another trajectory is another figure
    let other = dir.path().join("other");
    two_predictor_figure(&other, "0");
    assert_ne!(
        std::fs::read(a.join("figures.json")).unwrap(),
        std::fs::read(other.join("figures.json")).unwrap()
    );
}

fn report_json(out: &Path, extra: &[&str]) -> Value {
    let (l2, lin) = predictors();
    let s = slots();
    let mut args = vec![
        "report",
        "--slots",
        &s,
        "--predictor",
        &l2,
        "--predictor",
        &lin,
        "--horizons",
        HORIZONS,
        "--bootstrap",
        "10",
        "--no-progress",
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let (code, err) = ljepa(&args);
    assert_eq!(code, Some(0), "{err}");
    read_json(&out.join("report.json"))
}

/// Trajectory N is report.json's `trajectories[N]`, and every cell's cosine is the report's
/// per-trajectory cos@k of that trajectory, under each condition (the random and shuffled
/// ones depend on the whole trajectory set) and with the history's actions kept.
#[test]
fn trajectory_and_cosines_are_the_reports() {
    let dir = tempfile::tempdir().unwrap();
    let replace = report_json(&dir.path().join("rep"), &[]);
    let keep = report_json(&dir.path().join("rep_keep"), &["--keep-history-actions"]);
    let (l2, lin) = predictors();
    let cell = CELL.to_string();
    for (cond, extra, r) in [
        ("gt", None, &replace),
        ("zero", None, &replace),
        ("random", None, &replace),
        ("shuffled", None, &replace),
        ("zero", Some("--keep-history-actions"), &keep),
        ("shuffled", Some("--keep-history-actions"), &keep),
    ] {
        let fig = dir.path().join(format!("fig-{cond}-{}", extra.is_some()));
        let mut args = vec![
            "--predictor",
            &l2,
            "--predictor",
            &lin,
            "--horizons",
            HORIZONS,
            "--cell-size",
            &cell,
            "--condition",
            cond,
        ];
        args.extend(extra);
        let (code, err) = figures(&fig, "3", &args);
        assert_eq!(code, Some(0), "{err}");
        let f = read_json(&fig.join("figures.json"));
        let tr = &r["trajectories"][3];
        for key in ["file", "task", "demo", "start"] {
            assert_eq!(f["trajectory"][key], tr[key], "{key}");
        }
        let mut checked = 0;
        for c in f["cells"].as_array().unwrap() {
            let k = c["horizon"].to_string();
            let want = match c["row"].as_str().unwrap() {
                "ground truth" => continue,
                "persistence" => &r["per_trajectory"]["persistence"][&k][3],
                name => &r["per_trajectory"]["checkpoints"][name][cond][&k][3],
            };
            assert_eq!(&c["matched_cosine_to_gt"], want, "{cond} {extra:?}: {c}");
            checked += 1;
        }
        assert_eq!(checked, 9);
    }
}

/// The ground-truth row's masks are the SlotMixer masks `ljepa encode --decoder` gives for the
/// same frames: the test reads the demo's frames from the source file itself, flips them,
/// seeds the slot initialisation as extraction did, encodes the scan from the demo's first kept
/// frame, and compares (slot order undone with the recorded permutation). The frame row is
/// that frame resized.
#[test]
fn ground_truth_masks_equal_encode_decoder_masks() {
    let dir = tempfile::tempdir().unwrap();
    let fig = dir.path().join("fig");
    let (l2, _) = predictors();
    // cell = the tiny encoder's input size: the frame row is exactly the encoder's input image
    let (code, err) = figures(
        &fig,
        "1",
        &[
            "--predictor",
            &l2,
            "--horizons",
            HORIZONS,
            "--cell-size",
            "32",
        ],
    );
    assert_eq!(code, Some(0), "{err}");
    let json = read_json(&fig.join("figures.json"));
    let tr = &json["trajectory"];
    let (file, key) = (
        tr["file"].as_str().unwrap(),
        tr["source_demo"].as_str().unwrap(),
    );
    // the slot file: frame indices and the extracted slots
    let sf = hdf5::File::open(base().join("slots").join(file)).unwrap();
    let g = sf.group(&format!("data/demo_{}", tr["demo"])).unwrap();
    let frame_index: Vec<i64> = g.dataset("frame_index").unwrap().read_raw().unwrap();
    let slot_shape = g.dataset("slots").unwrap().shape();
    let stored: Vec<f32> = g.dataset("slots").unwrap().read_raw().unwrap();
    let stored = Tensor::from_vec(stored, slot_shape.clone(), &Device::Cpu).unwrap();
    let (n, d) = (slot_shape[1], slot_shape[2]);
    let cols = json["columns"].as_array().unwrap();
    let last = cols
        .iter()
        .map(|c| c["frame"].as_u64().unwrap() as usize)
        .max()
        .unwrap();
    // the source frames, read and flipped (rows reversed: the vertical flip) here
    let src = hdf5::File::open(base().join("data").join(file)).unwrap();
    let ds = src
        .dataset(&format!("data/{key}/obs/agentview_rgb"))
        .unwrap();
    let shape = ds.shape();
    let (h, w) = (shape[1], shape[2]);
    let raw: Vec<u8> = ds.read_raw().unwrap();
    let mut rgb = Vec::with_capacity((last + 1) * h * w * 3);
    for &f in &frame_index[..=last] {
        let frame = &raw[f as usize * h * w * 3..(f as usize + 1) * h * w * 3];
        for y in (0..h).rev() {
            rgb.extend_from_slice(&frame[y * w * 3..(y + 1) * w * 3]);
        }
    }
    for c in cols {
        assert_eq!(
            c["raw_frame"].as_i64().unwrap(),
            frame_index[c["frame"].as_u64().unwrap() as usize]
        );
    }
    let noise = seeded_normal(tr["noise_seed"].as_u64().unwrap(), &[1, n, d], &Device::Cpu)
        .unwrap()
        .squeeze(0)
        .unwrap();
    let clip = dir.path().join("clip.safetensors");
    let rgb_t = Tensor::from_vec(rgb.clone(), (last + 1, h, w, 3), &Device::Cpu).unwrap();
    save_safetensors(
        &clip,
        &[("rgb".into(), rgb_t), ("noise".into(), noise)],
        None,
    )
    .unwrap();
    let enc_out = dir.path().join("encoded.safetensors");
    let e = encoder();
    let (code, err) = ljepa(&[
        "encode",
        "--encoder",
        &e,
        "--input",
        clip.to_str().unwrap(),
        "--out",
        enc_out.to_str().unwrap(),
        "--decoder",
    ]);
    assert_eq!(code, Some(0), "{err}");
    let enc = load(&enc_out);
    // the clip is the one extraction encoded: the same slots
    let e_slots = max_abs_diff(&enc["slots"], &stored.narrow(0, 0, last + 1).unwrap());
    assert!(
        e_slots < 1e-5,
        "encode's slots differ from the slot file's by {e_slots}"
    );
    let figs = load(&fig.join("figure2_masks.safetensors"));
    let cells = json["cells"].as_array().unwrap();
    let mut worst = 0f32;
    for (ci, c) in cols.iter().enumerate() {
        let f = c["frame"].as_u64().unwrap() as usize;
        let cell = cells
            .iter()
            .find(|x| x["row"] == "ground truth" && x["horizon"] == c["horizon"])
            .unwrap();
        let perm: Vec<usize> = cell["permutation"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let mine = figs["masks"].get(0).unwrap().get(ci).unwrap(); // [N,P], reference order
        let theirs = enc["decoder_masks"].get(f).unwrap(); // [N,P], extraction order
        for (i, &j) in perm.iter().enumerate() {
            let diff = max_abs_diff(&mine.get(i).unwrap(), &theirs.get(j).unwrap());
            worst = worst.max(diff);
        }
        // the frame row: the flipped source frame through the extraction's resize
        let frame = &rgb[f * h * w * 3..(f + 1) * h * w * 3];
        let chw = libero_jepa::data::preprocess::preprocess_rgb_frame(
            frame,
            (h, w),
            32,
            [0.0; 3],
            [1.0; 3],
        );
        let shown = figs["frames"].get(ci).unwrap().flatten_all().unwrap();
        let shown = shown.to_vec1::<u8>().unwrap();
        for (p, px) in shown.chunks(3).enumerate() {
            for ch in 0..3 {
                let want = chw[ch * 32 * 32 + p] * 255.0;
                assert!(
                    (px[ch] as f32 - want).abs() <= 0.5 + 1e-3,
                    "column {ci} pixel {p} channel {ch}: {} vs {want}",
                    px[ch]
                );
            }
        }
    }
    eprintln!("ground-truth masks vs encode --decoder: max abs diff {worst:e}");
    assert!(worst < 1e-5, "masks differ by {worst}");
}

/// An encoder variant with the decoder's tensors and configuration removed (what
/// `export_videosaur.py --no-decoder` writes).
fn encoder_without_decoder(dir: &Path) -> PathBuf {
    let src = PathBuf::from(encoder());
    let (mut meta, _) = read_header(&src).unwrap();
    let mut cfg: Value = serde_json::from_str(&meta["ljepa.config"]).unwrap();
    cfg["decoder"] = Value::Null;
    meta.insert("ljepa.config".into(), cfg.to_string());
    let tensors: Vec<(String, Tensor)> = candle_core::safetensors::load(&src, &Device::Cpu)
        .unwrap()
        .into_iter()
        .filter(|(k, _)| !k.starts_with("decoder."))
        .collect();
    let p = dir.join("encoder_nodecoder.safetensors");
    save_safetensors(
        &p,
        &tensors,
        Some(meta.into_iter().collect::<HashMap<_, _>>()),
    )
    .unwrap();
    p
}

#[test]
fn bad_inputs_are_refused_with_a_message_naming_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let (l2, _) = predictors();
    let out = dir.path().join("out");
    let nodec = encoder_without_decoder(dir.path());
    let d32 = fixture_dir("tiny", "report")
        .join("predictor_d32.safetensors")
        .display()
        .to_string();
    let timm = fixture_dir("tiny", "encoder")
        .join("encoder_timm.safetensors")
        .display()
        .to_string();
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    // a data folder whose files have the right names but other bytes (another download, say)
    let other = dir.path().join("other");
    let manifest = read_json(&base().join("slots").join("manifest.json"));
    for t in manifest["tasks"].as_array().unwrap() {
        let p = other.join(t["source_file"].as_str().unwrap());
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, b"not the extracted file").unwrap();
    }
    let (s, dat, e) = (slots(), data(), encoder());
    let run = |args: &[&str]| -> (Option<i32>, String) {
        let mut a = vec!["figures", "--out", out.to_str().unwrap()];
        a.extend_from_slice(args);
        ljepa(&a)
    };
    let common = |enc: &str, pred: &str, traj: &str, data: &str, extra: &[&str]| {
        let mut a = vec![
            "--slots",
            &s,
            "--encoder",
            enc,
            "--predictor",
            pred,
            "--trajectory",
            traj,
            "--data",
            data,
        ];
        a.extend_from_slice(extra);
        a.iter().map(|x| x.to_string()).collect::<Vec<String>>()
    };
    let nodec_s = nodec.display().to_string();
    let empty_s = empty.display().to_string();
    let other_s = other.display().to_string();
    let cases: Vec<(Vec<String>, Vec<&str>)> = vec![
        (
            common(&nodec_s, &l2, "0", &dat, &[]),
            vec!["encoder_nodecoder.safetensors", "no SlotMixer decoder"],
        ),
        (
            common(&e, &l2, "4", &dat, &["--horizons", HORIZONS]),
            vec!["--trajectory 4 is out of range", "4 test trajectories"],
        ),
        (
            common(&e, &d32, "0", &dat, &[]),
            vec!["predictor_d32.safetensors", "slots of 32", "slots of 16"],
        ),
        (
            common(&e, &l2, "0", &dat, &["--horizons", "1,40"]),
            vec![
                "--horizons up to 40",
                "need 43 kept frames",
                "longest test demo",
            ],
        ),
        (
            common(&timm, &l2, "0", &dat, &[]),
            vec![
                "encoder_timm.safetensors",
                "differs from the encoder the slots",
            ],
        ),
        (
            common(&e, &l2, "0", &empty_s, &[]),
            vec!["--data", "is missing", "the file the slots of task"],
        ),
        (
            common(&e, &l2, "0", &other_s, &[]),
            vec![
                "differs from the file the slots were extracted from",
                "--data",
            ],
        ),
        (
            common(&e, &l2, "0", &dat, &["--cell-size", "4"]),
            vec!["--cell-size 4"],
        ),
    ];
    // a list of horizons is checked where it is parsed: a usage error (exit 2)
    let twice = common(&e, &l2, "0", &dat, &["--horizons", "3,1,3"]);
    let (code, err) = run(&twice.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(code, Some(2), "--horizons 3,1,3: exit code; stderr: {err}");
    assert!(err.contains("--horizons lists 3 twice"), "{err}");
    for (args, needles) in cases {
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let (code, err) = run(&a);
        assert_eq!(code, Some(1), "{args:?}: exit code; stderr: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        for n in needles {
            assert!(
                err.contains(n),
                "{args:?}: stderr should mention {n:?}: {err}"
            );
        }
        assert!(
            !out.exists(),
            "{args:?}: a refused run wrote {}",
            out.display()
        );
    }
}
