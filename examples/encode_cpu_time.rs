//! CPU seconds (user + system, from /proc/self/stat) per frame for the backbone and the full
//! encode: a load-insensitive companion to `cargo bench --bench encode` when other work shares the
//! machine. `cargo run --release --example encode_cpu_time [frames] [repeats]`.

use candle_core::Device;
use libero_jepa::models::videosaur::{EncodeOptions, VideoSaur};
use libero_jepa::util::seeded_normal;

fn cpu_seconds() -> f64 {
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap();
    let fields: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap()
        .split_whitespace()
        .collect();
    let ticks: f64 = fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap();
    ticks / 100.0
}

fn main() {
    ljepa_kernels::prepare_process();
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().unwrap())
        .collect();
    let (t, reps) = (
        args.first().copied().unwrap_or(16),
        args.get(1).copied().unwrap_or(3),
    );
    let path =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("weights/videosaur_demo.safetensors");
    let model = VideoSaur::load(&path, &Device::Cpu).unwrap();
    let s = model.cfg.image_size;
    let frames = seeded_normal(1, &[1, t, 3, s, s], &Device::Cpu).unwrap();
    let noise = seeded_normal(
        2,
        &[1, model.cfg.num_slots, model.cfg.slot_dim],
        &Device::Cpu,
    )
    .unwrap();
    let flat = frames.squeeze(0).unwrap();
    for (name, f) in [
        (
            "backbone",
            Box::new(|| drop(model.backbone_features(&flat).unwrap())) as Box<dyn Fn()>,
        ),
        (
            "encode",
            Box::new(|| {
                drop(
                    model
                        .encode(&frames, &noise, EncodeOptions::default())
                        .unwrap(),
                )
            }),
        ),
    ] {
        f();
        let (c0, w0) = (cpu_seconds(), std::time::Instant::now());
        for _ in 0..reps {
            f();
        }
        let (cpu, wall) = (cpu_seconds() - c0, w0.elapsed().as_secs_f64());
        let n = (t * reps) as f64;
        println!(
            "{name:9} cpu {:.1} ms/frame  wall {:.1} ms/frame ({:.2} frames/s)",
            1e3 * cpu / n,
            1e3 * wall / n,
            n / wall
        );
    }
}
