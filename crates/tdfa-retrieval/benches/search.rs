//! `search`: exact top-25 over clustered 256-d descriptors (L2-normalised,
//! like GeM descriptors of places), databases of 20 000 and 200 000, for
//! the flat scan, the projected KD-tree (the default) and kiddo's plain
//! 256-d tree. `single` runs queries one after another (a robot's loop
//! closure); `batch` hands 1 000 queries to `search_batch` (rayon).

use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use std::hint::black_box;
use std::num::NonZeroUsize;
use tdfa_retrieval::{Backend, DescriptorIndex, Exclude};

#[path = "data.rs"]
mod data;

use data::{DIM, clustered, structured};

fn bench(c: &mut Criterion) {
    let mut group = c.benchmark_group("search");
    group.sample_size(10);
    for (kind, n) in [
        ("structured", 20_000usize),
        ("structured", 200_000),
        ("isotropic", 20_000),
    ] {
        let all = if kind == "structured" {
            structured(n + 1000, n / 100, 9)
        } else {
            clustered(n + 1000, n / 100, 0.35, 9)
        };
        let (db, queries) = all.split_at(n * DIM);
        let n = format!("{kind}_{n}");
        let flat = DescriptorIndex::from_batch(DIM, db, None, Backend::Flat).expect("flat");
        let tree = DescriptorIndex::from_batch(DIM, db, None, Backend::default()).expect("tree");
        eprintln!("{n}: projection keeps, uses tree: {:?}", tree.projection());
        for (name, idx) in [("flat", &flat), ("projected16", &tree)] {
            group.throughput(Throughput::Elements(100));
            group.bench_function(BenchmarkId::new(format!("single_{name}"), &n), |b| {
                b.iter(|| {
                    for q in queries.chunks(DIM).take(100) {
                        black_box(idx.search(q, 25, Exclude::None).expect("search"));
                    }
                })
            });
            group.throughput(Throughput::Elements(1000));
            group.bench_function(BenchmarkId::new(format!("batch_{name}"), &n), |b| {
                b.iter(|| black_box(idx.search_batch(queries, 25, Exclude::None).expect("batch")))
            });
        }
        let points: Vec<[f32; DIM]> = db
            .chunks_exact(DIM)
            .map(|c| {
                let mut a = [0.0; DIM];
                a.copy_from_slice(c);
                a
            })
            .collect();
        let plain: ImmutableKdTree<f32, DIM> =
            ImmutableKdTree::new_from_slice(&points).expect("kiddo");
        let k = NonZeroUsize::new(25).expect("k");
        group.throughput(Throughput::Elements(20));
        group.bench_function(BenchmarkId::new("single_kiddo256", &n), |b| {
            b.iter(|| {
                for q in queries.chunks_exact(DIM).take(20) {
                    let mut a = [0.0; DIM];
                    a.copy_from_slice(q);
                    black_box(
                        plain
                            .query(&a)
                            .nearest_n::<SquaredEuclidean<f32>>(k)
                            .execute(),
                    );
                }
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
