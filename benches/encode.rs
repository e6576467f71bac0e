//! Slot-encoding throughput at full size (DINOv2-S/14 at 196 px, 7 slots × 128) on CPU.
//! Needs the demo weights: `just demo-weights`. Criterion reports elements/s = frames/s.

mod common;

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use libero_jepa::models::videosaur::{EncodeOptions, VideoSaur};
use libero_jepa::util::seeded_normal;

fn encoder() -> VideoSaur {
    let path = common::demo_weights("videosaur_demo.safetensors");
    VideoSaur::load(&path, &Device::Cpu).unwrap()
}

fn bench_encode(c: &mut Criterion) {
    let model = encoder();
    let (t, s, n, d) = (
        16,
        model.cfg.image_size,
        model.cfg.num_slots,
        model.cfg.slot_dim,
    );
    let frames = seeded_normal(1, &[1, t, 3, s, s], &Device::Cpu).unwrap();
    let noise = seeded_normal(2, &[1, n, d], &Device::Cpu).unwrap();
    let mut g = c.benchmark_group("encode");
    g.sample_size(10).throughput(Throughput::Elements(t as u64));
    g.bench_function("clip_16_frames", |b| {
        b.iter(|| {
            model
                .encode(&frames, &noise, EncodeOptions::default())
                .unwrap()
        })
    });
    let flat = frames.squeeze(0).unwrap();
    g.bench_function("backbone_16_frames", |b| {
        b.iter(|| model.backbone_features(&flat).unwrap())
    });
    let features = model
        .features(&model.backbone_features(&flat).unwrap())
        .unwrap()
        .unsqueeze(0)
        .unwrap();
    let slots0: Tensor = model.initial_slots(&noise).unwrap();
    g.bench_function("slot_scan_16_frames", |b| {
        b.iter(|| model.scan(&slots0, &features).unwrap())
    });
    g.finish();
}

criterion_group!(benches, bench_encode);
criterion_main!(benches);
