//! How well the demo encoder segments the synthetic scene: FG-ARI (docs/protocol.md §3.5) of the
//! SlotMixer decoder masks and of slot attention's masks of weights/videosaur_demo.safetensors,
//! through `ljepa encode --decoder`, against the ground-truth side files' masks of held-out demos
//! (a synth seed that demo/train_demo_encoder.py never used: it trains on seed 0 and validates
//! on seed 1). The masks are upsampled from the 14 × 14 patches to the 128-px frames as
//! docs/videosaur.md §3.9 says (`eval::ari::upsample_masks`), the true masks turned upright as the
//! frames are.
//!
//! The demo encoder learned from those masks (docs/models.md §2.6); a real VideoSAUR checkpoint
//! never sees any.

mod common;

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use common::*;
use libero_jepa::data::libero::{list_task_files, Flip, TaskFile};
use libero_jepa::data::truth::{read_truth, truth_path};
use libero_jepa::eval::ari::{adjusted_rand_index, argmax_slots, fg_ari, upsample_masks};
use libero_jepa::io::read_header;
use libero_jepa::io::save_safetensors;
use ndarray::{s, Array3, Array4};

/// The README's numbers: this test's measurements, printed by it (`-- --nocapture`), of the
/// decoder's masks (what the issue asked to be scored) and of slot attention's.
const README_FG_ARI_DECODER: f64 = 0.779;
const README_FG_ARI_SLOT_ATTENTION: f64 = 0.845;
/// The decoder masks' adjusted Rand index over every pixel, the background's included: FG-ARI
/// never looks at background pixels, so masks that spill over their objects' borders cost it
/// nothing; this number charges the spill (docs/models.md §2.6, the fifth stage).
const README_ARI_ALL_DECODER: f64 = 0.740;
/// Room for float differences between machines (an arg-max tie flipping a few pixels) — the
/// measurement itself is deterministic for given weights.
const TOLERANCE: f64 = 0.02;
/// Below this slot attention does not segment the scene in any useful sense, whatever the README
/// says (the untrained demo encoder scores about 0.1).
const FLOOR_SLOT_ATTENTION: f64 = 0.65;
/// The same for the decoder's masks (the untrained demo decoder scores about 0.0: every
/// foreground pixel goes to one slot).
const FLOOR_DECODER: f64 = 0.6;
/// Masks that give every border patch to its object keep the whole-frame ARI well above this (the
/// targets they learned from score 0.82 on the validation frames); a decoder that buys FG-ARI by
/// flooding the table with object masks falls below it.
const FLOOR_ARI_ALL_DECODER: f64 = 0.6;

/// Held-out synthetic demos: seed 1234, never a training or validation seed.
const HELD_OUT: &[&str] = &synth_set("3", "2", "1234");
/// Kept frames per demo: 0, 4, …, as `extract` keeps them (frameskip 4).
const FRAMES: usize = 8;
/// The larger held-out set: seed 4321 (no encoder training or validation run used it).
const MORE_HELD_OUT: &[&str] = &synth_set("5", "4", "4321");
const MORE_FRAMES: usize = 16;
/// The README's numbers for the larger set, as printed by its test.
const README_MORE_FG_ARI_DECODER: f64 = 0.850;
const README_MORE_FG_ARI_SLOT_ATTENTION: f64 = 0.877;
const README_MORE_ARI_ALL_DECODER: f64 = 0.737;
const FRAMESKIP: usize = 4;

fn demo_encoder() -> PathBuf {
    let p = root().join("weights/videosaur_demo.safetensors");
    assert!(
        p.exists(),
        "{} is missing: run `just demo-weights` (demo/make_demo_weights.py)",
        p.display()
    );
    let (meta, _) = read_header(&p).unwrap();
    let source = meta.get("ljepa.source").cloned().unwrap_or_default();
    assert!(
        source.contains("trained_parts"),
        "{} holds the untrained demo encoder (made with --untrained or before the trained \
         parts existed): remake it with `.venv/bin/python demo/make_demo_weights.py --out weights`",
        p.display()
    );
    p
}

struct Measured {
    decoder: f64,
    slot_attention: f64,
    /// the decoder masks' ARI over all pixels
    decoder_all: f64,
    frames: usize,
}

/// Encodes every held-out demo's first `frames` kept frames as one batch of clips and scores
/// each frame's decoder masks against its true masks.
fn measure(dir: &Path, synth_args: &[&str], frames: usize) -> Measured {
    let encoder = demo_encoder();
    let data = dir.join("libero");
    let mut args = vec!["synth", "--out", data.to_str().unwrap()];
    args.extend_from_slice(synth_args);
    let (ok, _, err) = run_ljepa(&args);
    assert!(ok, "synth failed: {err}");

    // [B, T, H, W, 3] upright frames, and the upright true masks of the same frames
    let kept: Vec<usize> = (0..frames).map(|i| i * FRAMESKIP).collect();
    let (mut rgb, mut truths) = (vec![], vec![]);
    let mut hw = (0, 0);
    for f in list_task_files(&data).unwrap() {
        let task = TaskFile::open(&f).unwrap();
        for d in &task.demos {
            assert!(d.len > *kept.last().unwrap(), "{}: demo too short", d.key);
            let demo = task.read_demo(d, &kept, Flip::Vertical).unwrap();
            hw = demo.hw;
            rgb.extend(demo.rgb);
            let truth = read_truth(&truth_path(&f).unwrap(), d.index).unwrap();
            let upright = truth.mask_flipped(Flip::Vertical);
            let picked: Vec<_> = kept.iter().map(|&t| upright.slice(s![t, .., ..])).collect();
            truths.push(ndarray::stack(ndarray::Axis(0), &picked).unwrap());
        }
    }
    let b = truths.len();
    let clip = dir.join("clip.safetensors");
    let t = Tensor::from_vec(rgb, (b, frames, hw.0, hw.1, 3), &Device::Cpu).unwrap();
    save_safetensors(&clip, &[("rgb".into(), t)], None).unwrap();
    let out = dir.join("encoded.safetensors");
    let (ok, _, err) = run_ljepa(&[
        "encode",
        "--encoder",
        encoder.to_str().unwrap(),
        "--input",
        clip.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--seed",
        "0",
        "--decoder",
    ]);
    assert!(ok, "encode failed: {err}");
    let encoded = load(&out);
    // (mean FG-ARI, mean ARI over all pixels, frames)
    let score = |name: &str| -> (f64, f64, usize) {
        let masks = &encoded[name];
        let (mb, mt, n, p) = masks.dims4().unwrap();
        assert_eq!((mb, mt), (b, frames), "{name}");
        let g = (p as f64).sqrt() as usize;
        assert_eq!(g * g, p, "{name} over {p} patches: not a square grid");
        let masks = Array4::from_shape_vec(
            (b, frames, n, p),
            masks.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
        )
        .unwrap();
        let (mut scores, mut all) = (vec![], vec![]);
        for (c, truth) in truths.iter().enumerate() {
            for f in 0..frames {
                let grid: Array3<f32> = masks
                    .slice(s![c, f, .., ..])
                    .to_owned()
                    .into_shape_with_order((n, g, g))
                    .unwrap();
                let up = upsample_masks(grid.view(), hw.0, hw.1).unwrap();
                let tm = truth.slice(s![f, .., ..]);
                assert!(
                    tm.iter().any(|v| *v != 0),
                    "clip {c} frame {f}: no foreground"
                );
                scores.push(fg_ari(tm, up.view()).unwrap());
                let pred = argmax_slots(up.view()).unwrap();
                let truth_labels: Vec<u8> = tm.iter().copied().collect();
                let pred_labels: Vec<u32> = pred.iter().copied().collect();
                all.push(adjusted_rand_index(&truth_labels, &pred_labels).unwrap());
            }
        }
        let mean = scores.iter().sum::<f64>() / scores.len() as f64;
        let worst = scores.iter().cloned().fold(f64::INFINITY, f64::min);
        let mean_all = all.iter().sum::<f64>() / all.len() as f64;
        eprintln!(
            "demo encoder {name}: FG-ARI on {} held-out frames ({b} demos x {frames}): mean {mean:.4}, worst frame {worst:.3}; ARI over all pixels {mean_all:.4}",
            scores.len()
        );
        (mean, mean_all, scores.len())
    };
    let (decoder, decoder_all, frames_scored) = score("decoder_masks");
    let (slot_attention, _, _) = score("masks");
    Measured {
        decoder,
        slot_attention,
        decoder_all,
        frames: frames_scored,
    }
}

/// Checks the README's quotes of `m` (`{prefix}decoder masks: FG-ARI 0.779` and the like) and the
/// floors.
fn check(m: &Measured, row: &str, readme_values: [f64; 3]) {
    // docs/results.md §2 quotes the numbers, one table row per set of held-out demos
    let results = std::fs::read_to_string(root().join("docs/results.md")).unwrap();
    let line = results
        .lines()
        .find(|l| l.starts_with('|') && l.contains(row))
        .unwrap_or_else(|| panic!("docs/results.md has no table row for `{row}`"));
    let [decoder, slot_attention, decoder_all] = readme_values;
    for (what, got, want) in [
        ("decoder masks: FG-ARI", m.decoder, decoder),
        (
            "slot-attention masks: FG-ARI",
            m.slot_attention,
            slot_attention,
        ),
        (
            "decoder masks: ARI over all pixels",
            m.decoder_all,
            decoder_all,
        ),
    ] {
        let quoted = format!("| {want:.3} ");
        assert!(
            format!("{line} ").contains(&quoted),
            "docs/results.md's row `{row}` does not quote {what} as {want:.3}: {line}"
        );
        assert!(
            (got - want).abs() <= TOLERANCE,
            "{row}, {what} {got:.4}, but docs/results.md says {want:.3} (± {TOLERANCE})"
        );
    }
    assert!(
        m.slot_attention >= FLOOR_SLOT_ATTENTION,
        "slot-attention masks: FG-ARI {:.4} is below the floor {FLOOR_SLOT_ATTENTION}",
        m.slot_attention
    );
    assert!(
        m.decoder >= FLOOR_DECODER,
        "decoder masks: FG-ARI {:.4} is below the floor {FLOOR_DECODER}",
        m.decoder
    );
    assert!(
        m.decoder_all >= FLOOR_ARI_ALL_DECODER,
        "decoder masks: ARI over all pixels {:.4} is below the floor {FLOOR_ARI_ALL_DECODER}",
        m.decoder_all
    );
}

#[test]
fn demo_encoder_segments_held_out_demos_as_the_readme_says() {
    let dir = tempfile::tempdir().unwrap();
    let m = measure(dir.path(), HELD_OUT, FRAMES);
    assert_eq!(m.frames, 6 * FRAMES);
    // the README quotes the same numbers, to three decimals
    check(
        &m,
        "seed 1234, 6 demos",
        [
            README_FG_ARI_DECODER,
            README_FG_ARI_SLOT_ATTENTION,
            README_ARI_ALL_DECODER,
        ],
    );
}

/// The larger held-out measurement the README leads with: 5 task files × 4 demos × the first 16
/// kept frames (320 frames, another unseen seed; about 25 s on 2 cores). The scores rise along a
/// demo (the open gripper of the first frames is the hardest segment, docs/models.md §2.6), so
/// this one, with twice the frames per demo, reads higher than the 8-frame set above.
#[test]
fn demo_encoder_on_more_held_out_demos() {
    let dir = tempfile::tempdir().unwrap();
    let m = measure(dir.path(), MORE_HELD_OUT, MORE_FRAMES);
    assert_eq!(m.frames, 20 * MORE_FRAMES);
    check(
        &m,
        "seed 4321, 20 demos",
        [
            README_MORE_FG_ARI_DECODER,
            README_MORE_FG_ARI_SLOT_ATTENTION,
            README_MORE_ARI_ALL_DECODER,
        ],
    );
}
