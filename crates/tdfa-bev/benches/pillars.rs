//! `pillars`: the BEV stage per scan and per window of K = 3 scans, for the
//! `paper` and `tiny` presets, on synthetic 500-point scans (2-70 m, the
//! radar's field of view): pillarization alone, and pillarize + PFN +
//! scatter in evaluation mode. A window is three scans, the shape of
//! PyTorch's reference timing, encoded as one `[3, C, H, W]` tensor or as
//! three `[1, C, H, W]` maps (one BatchNorm batch either way).

use candle::{DType, Device};

// As the `tdfa` binary: see docs/benchmarks.md, "Allocation".
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

use candle_nn::{VarBuilder, VarMap};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use tdfa_bev::{BevConfig, PillarFeatureNet};
use tdfa_radar::RadarScan;
use tdfa_radar::synthetic::{SyntheticScanConfig, synthetic_scan};

fn scans() -> Vec<RadarScan> {
    // About 500 points a scan, the size of PyTorch's reference timing.
    let cfg = SyntheticScanConfig {
        points: 500,
        ..Default::default()
    };
    (0..60)
        .map(|i| synthetic_scan(&cfg, &mut tdfa_radar::scan_rng(11, i)).scan)
        .collect()
}

fn bench(c: &mut Criterion) {
    let scans = scans();
    let mut group = c.benchmark_group("bev");
    for preset in ["tiny", "paper"] {
        let cfg = BevConfig::preset(preset).expect("preset");
        let vars = VarMap::new();
        let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
        let net = PillarFeatureNet::new(cfg, vb).expect("net");
        let mut k = 0;
        group.bench_function(BenchmarkId::new("pillarize_scan", preset), |b| {
            b.iter(|| {
                k = (k + 1) % scans.len();
                black_box(net.pillarizer().pillarize(&scans[k]).expect("pillars"))
            })
        });
        group.bench_function(BenchmarkId::new("encode_scan", preset), |b| {
            b.iter(|| {
                k = (k + 1) % scans.len();
                black_box(
                    net.encode(std::slice::from_ref(&scans[k]), false)
                        .expect("encode"),
                )
            })
        });
        group.bench_function(BenchmarkId::new("encode_window3", preset), |b| {
            b.iter(|| {
                k = (k + 1) % (scans.len() - 2);
                black_box(net.encode(&scans[k..k + 3], false).expect("encode"))
            })
        });
        group.bench_function(BenchmarkId::new("encode_window3_per_scan", preset), |b| {
            b.iter(|| {
                k = (k + 1) % (scans.len() - 2);
                black_box(
                    net.encode_per_scan(&scans[k..k + 3], false)
                        .expect("encode"),
                )
            })
        });
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30);
    targets = bench
}
criterion_main!(benches);
