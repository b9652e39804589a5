//! `load`: reading a sequence of 10 000 scans of 500 points (the issue's
//! target: under 1 s), whole-file and one scan by random access.

use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use tdfa_data::scanfile::{ScanFile, read_scan_file, write_scan_file};
use tdfa_radar::scan_rng;
use tdfa_radar::synthetic::{SyntheticScanConfig, synthetic_scan};

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().expect("temp dir");
    let path = dir.path().join("scans.bin");
    let base: Vec<_> = (0..100)
        .map(|i| synthetic_scan(&SyntheticScanConfig::default(), &mut scan_rng(3, i)).scan)
        .collect();
    let scans: Vec<_> = (0..10_000)
        .map(|i| {
            let mut s = base[i % base.len()].clone();
            s.set_timestamp_secs(0.1 * i as f64);
            s
        })
        .collect();
    write_scan_file(&path, &scans, None).expect("write");
    let mut group = c.benchmark_group("load");
    group.sample_size(10);
    group.bench_function("10000_scans_of_500_points", |b| {
        b.iter(|| black_box(read_scan_file(&path).expect("read").len()))
    });
    let mut file = ScanFile::open(&path).expect("open");
    let mut i = 0;
    group.bench_function("one_scan_random_access", |b| {
        b.iter(|| {
            i = (i + 7919) % 10_000;
            black_box(file.read_scan(i).expect("read").scan.len())
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
