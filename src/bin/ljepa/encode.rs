//! `ljepa encode`: one clip (or a batch of clips) through the VideoSAUR encoder.

use crate::dtype_arg::DtypeArg;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Tensor;
use clap::Args;
use serde_json::json;

use libero_jepa::data::clip::Clip;
use libero_jepa::device::parse_device;
use libero_jepa::formats::{kind, metadata};
use libero_jepa::io::LjepaFile;
use libero_jepa::io::{save_safetensors, sha256_file};
use libero_jepa::models::videosaur::{EncodeOptions, EncodeStage, EncoderOutput, VideoSaur};
use libero_jepa::util::seeded_normal;

#[derive(Args, Debug, Clone)]
pub struct EncodeArgs {
    /// Exported encoder (export/export_videosaur.py)
    #[arg(long)]
    pub encoder: PathBuf,
    /// Clip safetensors: `frames` f32 [T,3,S,S] (normalised) or `rgb` u8 [T,H,W,3]; optional `noise` [N,D] (a leading batch axis B for several clips)
    #[arg(long)]
    pub input: PathBuf,
    /// Output safetensors: slots, predicted_slots, masks [, decoder_masks]
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the slot initialisation ε (ignored when the clip carries `noise`)
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also run the SlotMixer decoder and write its masks
    #[arg(long)]
    pub decoder: bool,
    /// Also write the backbone features [T,P,C]
    #[arg(long)]
    pub backbone_features: bool,
    /// Frames per backbone batch
    #[arg(long, default_value_t = 16)]
    pub frame_batch: usize,
    #[command(flatten)]
    pub precision: DtypeArg,
    /// cpu or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Hide the progress bar
    #[arg(long)]
    pub no_progress: bool,
}

pub fn run(args: &EncodeArgs) -> Result<()> {
    anyhow::ensure!(args.frame_batch >= 1, "--frame-batch must be at least 1");
    let device = parse_device(&args.device)?;
    let file = LjepaFile::open_kind(&args.encoder, kind::VIDEOSAUR_ENCODER, &device)?;
    let mut model = VideoSaur::from_file(&file, &device)?;
    model.set_precision(args.precision.dtype);
    let cfg = &model.cfg;
    let clip = Clip::load(
        &args.input,
        cfg.image_size,
        cfg.slot_dim,
        cfg.image_mean,
        cfg.image_std,
        &device,
    )?;
    let single = clip.frames.dims().len() == 5 && args_single_clip(&args.input)?;
    let (b, t) = (clip.frames.dim(0)?, clip.frames.dim(1)?);
    let (noise, noise_source) = match &clip.noise {
        Some(n) => (n.clone(), "clip".to_string()),
        None => (
            seeded_normal(args.seed, &[b, cfg.num_slots, cfg.slot_dim], &device)?,
            format!("seed {}", args.seed),
        ),
    };
    if args.decoder && !model.has_decoder() {
        anyhow::bail!(
            "{}: --decoder was asked for, but this encoder was exported without its decoder",
            args.encoder.display()
        );
    }
    let start = Instant::now();
    let out = encode_with_bar(
        &model,
        &clip.frames,
        &noise,
        EncodeOptions {
            decoder: args.decoder,
            keep_backbone_features: args.backbone_features,
            frame_batch: args.frame_batch,
        },
        !args.no_progress,
    )
    .with_context(|| format!("{}: cannot encode", args.input.display()))?;
    let secs = start.elapsed().as_secs_f64();
    tracing::info!(
        clips = b,
        frames = b * t,
        seconds = secs,
        fps = (b * t) as f64 / secs,
        "encoded"
    );
    let squeeze = |x: Tensor| -> Result<Tensor> { Ok(if single { x.squeeze(0)? } else { x }) };
    let mut tensors = vec![
        ("slots".to_string(), squeeze(out.slots)?),
        ("predicted_slots".to_string(), squeeze(out.predicted_slots)?),
        ("masks".to_string(), squeeze(out.masks)?),
    ];
    if let Some(m) = out.decoder_masks {
        tensors.push(("decoder_masks".to_string(), squeeze(m)?));
    }
    if let Some(f) = out.backbone_features {
        tensors.push(("backbone_features".to_string(), squeeze(f)?));
    }
    let config = json!({
        "encoder": file.config,
        "encoder_file": args.encoder.display().to_string(),
        "encoder_sha256": sha256_file(&args.encoder)?,
        "clip_file": args.input.display().to_string(),
        "clip_sha256": sha256_file(&args.input)?,
        "noise": noise_source,
        "seed": args.seed,
        "decoder": args.decoder,
        "dtype": args.precision.dtype.name(),
        "matmul_kernel": args.precision.dtype.kernel_name(&device),
    });
    let meta = metadata(kind::ENCODED_CLIP, &config);
    save_safetensors(&args.out, &tensors, Some(meta))?;
    eprintln!(
        "wrote {}: {b} clip(s) x {t} frames, {:.2} frames/s",
        args.out.display(),
        (b * t) as f64 / secs
    );
    Ok(())
}

/// [`VideoSaur::encode`] with a bar over its work: each frame through the backbone, each time
/// step of the slot-attention scan, then the decoder (the library's observed encode: the same
/// calls, so the same bits).
fn encode_with_bar(
    model: &VideoSaur,
    frames: &Tensor,
    noise: &Tensor,
    opts: EncodeOptions,
    progress: bool,
) -> Result<EncoderOutput> {
    let (b, t) = (frames.dim(0)?, frames.dim(1)?);
    let (bar, _shown) = libero_jepa::progress::bar(
        (2 * b * t + usize::from(opts.decoder)) as u64,
        "{bar:40} {pos}/{len} {msg} {elapsed} eta {eta}",
        progress,
    );
    bar.set_message("frames through the backbone");
    let out = model.encode_observed(frames, noise, opts, &mut |stage| match stage {
        EncodeStage::Backbone(n) => bar.inc(n as u64),
        EncodeStage::SlotAttention(n) => {
            bar.set_message("time steps of slot attention");
            bar.inc(n as u64)
        }
        EncodeStage::Decoder => bar.inc(1),
    })?;
    bar.finish_and_clear();
    Ok(out)
}

/// A clip file without a batch axis gets outputs without one.
fn args_single_clip(path: &std::path::Path) -> Result<bool> {
    let (_, table) = libero_jepa::io::read_header(path)?;
    Ok(table
        .get("frames")
        .or_else(|| table.get("rgb"))
        .map(|e| e.shape.len() == 4)
        .unwrap_or(false))
}
