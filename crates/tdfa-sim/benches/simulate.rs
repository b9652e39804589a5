//! `simulate`: generating the `tiny` and `demo` presets in memory (the
//! dataset write is timed by `tdfa simulate`).

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use tdfa_sim::{SimConfig, simulate};

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("simulate");
    group.sample_size(10);
    for preset in ["tiny", "demo"] {
        let cfg = SimConfig::preset(preset).expect("preset");
        group.bench_function(preset, |b| {
            b.iter(|| black_box(simulate(&cfg).expect("simulate").len()))
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
