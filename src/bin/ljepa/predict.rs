//! `ljepa predict`: one inference call of an exported C-JEPA predictor on given slots.

use crate::dtype_arg::DtypeArg;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::Tensor;
use clap::Args;
use serde_json::json;

use libero_jepa::device::parse_device;
use libero_jepa::formats::{kind, metadata};
use libero_jepa::io::LjepaFile;
use libero_jepa::io::{read_input_tensors, save_safetensors, sha256_file};
use libero_jepa::models::cjepa::Cjepa;

#[derive(Args, Debug, Clone)]
pub struct PredictArgs {
    /// Exported predictor (export/export_predictor.py)
    #[arg(long)]
    pub predictor: PathBuf,
    /// Input safetensors: `slots` [B,T',N,D]; `actions` [B,T',A] (with FAC [B,T'+T_p,A]) and
    /// `proprio` [B,T',P], normalised, when the predictor has those tokens. A missing batch axis
    /// is allowed (then the output has none either).
    #[arg(long)]
    pub input: PathBuf,
    /// Output safetensors: `pred` [B,T_p,S,D], the full predicted token grid
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub precision: DtypeArg,
    /// cpu or cuda:N
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Hide the progress spinner (predict is one predictor call: the spinner shows it running and for how long, not how far it is)
    #[arg(long)]
    pub no_progress: bool,
}

pub fn run(args: &PredictArgs) -> Result<()> {
    let device = parse_device(&args.device)?;
    let file = LjepaFile::open_kind(&args.predictor, kind::CJEPA_PREDICTOR, &device)?;
    let mut model = Cjepa::from_file(&file, &device)?;
    model.set_precision(args.precision.dtype);
    let inputs = read_input_tensors(&args.input, &["slots", "actions", "proprio"], &device)?;
    let ip = args.input.display();
    let slots = inputs
        .get("slots")
        .with_context(|| format!("{ip}: no `slots` tensor [B,T',N,D]"))?;
    let unbatched = slots.rank() == 3;
    let batch = |t: &Tensor, rank: usize| -> Result<Tensor> {
        Ok(if unbatched && t.rank() == rank - 1 {
            t.unsqueeze(0)?
        } else {
            t.clone()
        })
    };
    let slots = batch(slots, 4)?;
    let actions = inputs.get("actions").map(|t| batch(t, 3)).transpose()?;
    let proprio = inputs.get("proprio").map(|t| batch(t, 3)).transpose()?;
    let start = Instant::now();
    // one call, whose progress cannot be seen from here: a spinner and the time spent
    let (bar, _shown) = libero_jepa::progress::bar(
        1,
        "{spinner} one predictor call over {msg}: {elapsed}",
        !args.no_progress,
    );
    bar.set_message(format!("{} window(s)", slots.dim(0)?));
    bar.enable_steady_tick(std::time::Duration::from_millis(120));
    let pred = model
        .predict(&slots, actions.as_ref(), proprio.as_ref())
        .with_context(|| {
            format!(
                "{ip} does not fit the predictor {}",
                args.predictor.display()
            )
        })?;
    bar.inc(1);
    bar.finish_and_clear();
    tracing::info!(
        batch = slots.dim(0)?,
        history = slots.dim(1)?,
        seconds = start.elapsed().as_secs_f64(),
        "predicted"
    );
    let pred = if unbatched { pred.squeeze(0)? } else { pred };
    let config = json!({
        "predictor": file.config,
        "predictor_file": args.predictor.display().to_string(),
        "predictor_sha256": sha256_file(&args.predictor)?,
        "input_file": args.input.display().to_string(),
        "input_sha256": sha256_file(&args.input)?,
        "history": slots.dim(1)?,
        "token_order": model.cfg.token_order,
        "dtype": args.precision.dtype.name(),
        "matmul_kernel": args.precision.dtype.kernel_name(&device),
    });
    let meta = metadata(kind::PREDICTION, &config);
    save_safetensors(&args.out, &[("pred".to_string(), pred.clone())], Some(meta))?;
    eprintln!("wrote {}: pred {:?}", args.out.display(), pred.dims());
    Ok(())
}
