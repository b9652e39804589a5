//! `warp`: the translation warp of one BEV map `[1, C, H, W]` for the
//! `paper` (C = 64, 216 x 248) and `tiny` (C = 16, 108 x 124) presets, by a
//! fractional shift: the CPU kernel, the composed path (narrow + pad, any
//! backend) and the general sampler (the reference); forward, and forward
//! plus the backward to the map.

use candle::{Device, Tensor, Var};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use tdfa_align::{WarpPath, translate};

// As the `tdfa` binary: see docs/benchmarks.md, "Allocation".
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("warp");
    let shift = [[4.37, -1.21]];
    for (preset, dims) in [("tiny", (1, 16, 108, 124)), ("paper", (1, 64, 216, 248))] {
        let map = Tensor::randn(0f32, 1.0, dims, &Device::Cpu).expect("map");
        let var = Var::from_tensor(&map).expect("var");
        for (name, path) in [
            ("kernel", WarpPath::Auto),
            ("composed", WarpPath::Composed),
            ("reference", WarpPath::Reference),
        ] {
            group.bench_function(BenchmarkId::new(format!("forward_{name}"), preset), |b| {
                b.iter(|| black_box(translate(&map, &shift, path).expect("warp")))
            });
            if path == WarpPath::Reference {
                continue;
            }
            group.bench_function(BenchmarkId::new(format!("backward_{name}"), preset), |b| {
                b.iter(|| {
                    let out = translate(var.as_tensor(), &shift, path).expect("warp");
                    let loss = out.sum_all().expect("sum");
                    black_box(loss.backward().expect("backward"))
                })
            });
        }
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench
}
criterion_main!(benches);
