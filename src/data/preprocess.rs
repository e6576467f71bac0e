//! Image preprocessing of the slot-extraction path (docs/videosaur.md §3.1): uint8 RGB → float in
//! [0, 1] → antialiased bilinear resize (torchvision `Resize` on tensors, i.e. PyTorch's
//! `_upsample_bilinear2d_aa`) → ImageNet normalisation.

use crate::error::{ensure, Result};
use candle_core::{Device, Tensor};
use rayon::prelude::*;

/// Taps and weights of the antialiased (triangle) filter along one axis.
#[derive(Debug, Clone)]
pub struct AxisFilter {
    /// (first input index, weights) per output index
    pub taps: Vec<(usize, Vec<f64>)>,
}

impl AxisFilter {
    /// PyTorch's antialiased bilinear: with s = in/out, centre c = s(i + ½), support
    /// r = max(s, 1); taps ⌊c − r + ½⌋ … ⌊c + r + ½⌋ − 1 clipped to the input; weight
    /// max(0, 1 − |(j − c + ½)/max(s, 1)|), normalised to sum to one.
    pub fn bilinear_antialias(input: usize, output: usize) -> Self {
        let s = input as f64 / output as f64;
        let support = s.max(1.0);
        let taps = (0..output)
            .map(|i| {
                let c = s * (i as f64 + 0.5);
                let lo = ((c - support + 0.5).floor().max(0.0)) as usize;
                let hi = ((c + support + 0.5).floor() as i64)
                    .min(input as i64)
                    .max(lo as i64 + 1) as usize;
                let mut w: Vec<f64> = (lo..hi)
                    .map(|j| (1.0 - ((j as f64 - c + 0.5) / support).abs()).max(0.0))
                    .collect();
                let total: f64 = w.iter().sum();
                if total > 0.0 {
                    w.iter_mut().for_each(|x| *x /= total);
                }
                (lo, w)
            })
            .collect();
        Self { taps }
    }
}

/// Resizes one HWC uint8 image to CHW float, normalised: (resize(x/255) − mean)/std.
/// The filter is separable; computed in f64 and rounded once to f32.
pub fn preprocess_rgb_frame(
    rgb: &[u8],
    (h, w): (usize, usize),
    out: usize,
    mean: [f32; 3],
    std: [f32; 3],
) -> Vec<f32> {
    let fy = AxisFilter::bilinear_antialias(h, out);
    let fx = AxisFilter::bilinear_antialias(w, out);
    let mut dst = vec![0f32; 3 * out * out];
    // horizontal pass: [h, out, 3]
    let mut tmp = vec![0f64; h * out * 3];
    for y in 0..h {
        for (ox, (lo, ws)) in fx.taps.iter().enumerate() {
            for c in 0..3 {
                let mut acc = 0.0;
                for (k, wk) in ws.iter().enumerate() {
                    acc += wk * rgb[(y * w + lo + k) * 3 + c] as f64;
                }
                tmp[(y * out + ox) * 3 + c] = acc / 255.0;
            }
        }
    }
    for (oy, (lo, ws)) in fy.taps.iter().enumerate() {
        for ox in 0..out {
            for c in 0..3 {
                let mut acc = 0.0;
                for (k, wk) in ws.iter().enumerate() {
                    acc += wk * tmp[((lo + k) * out + ox) * 3 + c];
                }
                dst[(c * out + oy) * out + ox] = ((acc - mean[c] as f64) / std[c] as f64) as f32;
            }
        }
    }
    dst
}

/// Preprocesses frames `rgb` [T,H,W,3] u8 into [T,3,out,out] f32, frames in parallel.
pub fn preprocess_rgb(
    rgb: &[u8],
    (t, h, w): (usize, usize, usize),
    out: usize,
    mean: [f32; 3],
    std: [f32; 3],
    device: &Device,
) -> Result<Tensor> {
    ensure!(
        t > 0 && h > 0 && w > 0,
        "rgb frames have shape [{t},{h},{w},3]; every axis needs at least one element"
    );
    ensure!(
        rgb.len() == t * h * w * 3,
        "rgb buffer has {} bytes, expected {t}x{h}x{w}x3",
        rgb.len()
    );
    let frame = h * w * 3;
    let frames: Vec<Vec<f32>> = rgb
        .par_chunks(frame)
        .map(|f| preprocess_rgb_frame(f, (h, w), out, mean, std))
        .collect();
    let flat: Vec<f32> = frames.into_iter().flatten().collect();
    Ok(Tensor::from_vec(flat, (t, 3, out, out), device)?)
}
