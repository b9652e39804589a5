//! `stpdfa`: the deformable sampling op, forward and forward + backward,
//! the CPU kernel against the reference (candle primitives), at the shapes
//! of `tiny`'s level 0 and `paper`'s level 1 (B = 1, 4 points); the kernel
//! alone at `paper`'s level 0; and the aggregator's forward (pyramid, DFA
//! layers, head) for a window of K = 3 maps of `tiny` and `paper`, with
//! frozen weights as inference runs, and two of its parts: the pyramid
//! over the three frames and the head on the newest frame's level 0; and
//! candle's matrix product at the head's shape (`matmul`); the pyramid's
//! convolutions against candle's (`conv`).

use std::collections::HashMap;

use candle::{DType, Device, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};
use std::hint::black_box;
use tdfa_stpdfa::{GemHead, OpPath, Pyramid, Stpdfa, StpdfaConfig, deformable_sample, to_tokens};

// As the `tdfa` binary: see docs/benchmarks.md, "Allocation".
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

struct OpInputs {
    value: Var,
    loc: Var,
    attn: Var,
}

fn op_inputs(heads: usize, dh: usize, h: usize, w: usize) -> OpInputs {
    let dev = &Device::Cpu;
    let q = h * w;
    let rand = |dims: &[usize], lo: f32, hi: f32| {
        Var::from_tensor(&Tensor::rand(lo, hi, dims, dev).expect("rand")).expect("var")
    };
    // Locations within a few cells of every query, as trained offsets are.
    let refs: Vec<f32> = (0..q)
        .flat_map(|k| [(k / w) as f32, (k % w) as f32])
        .collect();
    let refs = Tensor::from_vec(refs, (1, q, 1, 1, 2), dev).expect("refs");
    let jitter = Tensor::rand(-4f32, 4.0, (1, q, heads, 4, 2), dev).expect("rand");
    OpInputs {
        value: rand(&[1, heads, h, w, dh], -1.0, 1.0),
        loc: Var::from_tensor(&jitter.broadcast_add(&refs).expect("loc")).expect("var"),
        attn: rand(&[1, q, heads, 4], 0.0, 0.25),
    }
}

fn bench_op(c: &mut Criterion) {
    let mut group = c.benchmark_group("deformable_op");
    group.sample_size(10);
    for (name, heads, dh, h, w, reference) in [
        ("tiny_level0", 4, 4, 108, 124, true),
        ("paper_level1", 8, 16, 108, 124, true),
        ("paper_level0", 8, 8, 216, 248, false),
    ] {
        let x = op_inputs(heads, dh, h, w);
        let paths: &[(&str, OpPath)] = if reference {
            &[("kernel", OpPath::Auto), ("reference", OpPath::Reference)]
        } else {
            &[("kernel", OpPath::Auto)]
        };
        for &(path_name, path) in paths {
            let run = || {
                deformable_sample(
                    x.value.as_tensor(),
                    x.loc.as_tensor(),
                    x.attn.as_tensor(),
                    path,
                )
                .expect("op")
            };
            group.bench_function(
                BenchmarkId::new(format!("forward_{path_name}"), name),
                |b| b.iter(|| black_box(run())),
            );
            group.bench_function(
                BenchmarkId::new(format!("backward_{path_name}"), name),
                |b| {
                    b.iter(|| {
                        black_box(run().sum_all().expect("sum").backward().expect("backward"))
                    })
                },
            );
        }
    }
    group.finish();
}

/// Freshly initialised weights as plain tensors: no autograd graph is
/// kept, as in inference.
fn frozen_tensors(cfg: &StpdfaConfig) -> HashMap<String, Tensor> {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    Stpdfa::new(cfg.clone(), vb).expect("net");
    let data = vars.data().lock().expect("lock");
    data.iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect()
}

fn frozen(cfg: StpdfaConfig) -> Stpdfa {
    let vb = VarBuilder::from_tensors(frozen_tensors(&cfg), DType::F32, &Device::Cpu);
    Stpdfa::new(cfg, vb).expect("net")
}

fn bench_aggregator(c: &mut Criterion) {
    let mut group = c.benchmark_group("aggregator");
    group.sample_size(10);
    for (preset, ch, h, w) in [("tiny", 16, 108, 124), ("paper", 64, 216, 248)] {
        let net = frozen(StpdfaConfig::preset(preset).expect("preset"));
        let frames: Vec<Tensor> = (0..3)
            .map(|_| {
                Tensor::rand(-2f32, 1.0, (1, ch, h, w), &Device::Cpu)
                    .and_then(|t| t.relu())
                    .expect("map")
            })
            .collect();
        group.bench_function(BenchmarkId::new("forward_k3", preset), |b| {
            b.iter(|| black_box(net.forward(&frames, None).expect("forward")))
        });
        // Its parts: the pyramid over the three frames, the head on level 0.
        let cfg = net.config().clone();
        let tensors = frozen_tensors(&cfg);
        let vb = VarBuilder::from_tensors(tensors, DType::F32, &Device::Cpu);
        let pyramid = Pyramid::new(&cfg, vb.pp("pyramid")).expect("pyramid");
        let head = GemHead::new(ch, &cfg, vb.pp("head")).expect("head");
        let batch = Tensor::cat(&frames, 0).expect("cat");
        group.bench_function(BenchmarkId::new("pyramid_k3", preset), |b| {
            b.iter(|| black_box(pyramid.forward(&batch, false).expect("pyramid")))
        });
        let tokens = to_tokens(&frames[2]).expect("tokens");
        group.bench_function(BenchmarkId::new("head", preset), |b| {
            b.iter(|| black_box(head.forward(&tokens).expect("head")))
        });
    }
    group.finish();
}

/// candle's matrix product at the head's `fc2` shape (13392 x 256 times
/// 256 x 256, 1.76 GFLOP): with `gemm`'s `x86-v4` feature it runs the
/// AVX-512 kernels where the processor has them.
fn bench_matmul(c: &mut Criterion) {
    let mut group = c.benchmark_group("matmul");
    group.sample_size(20);
    let dev = &Device::Cpu;
    let a = Tensor::rand(0f32, 1.0, (13392, 256), dev).expect("rand");
    let b = Tensor::rand(0f32, 1.0, (256, 256), dev).expect("rand");
    let bt = b.t().expect("t");
    group.bench_function("13392x256x256", |bench| {
        bench.iter(|| black_box(a.matmul(&bt).expect("matmul")))
    });
    group.finish();
}

/// The pyramid's two 3 x 3 convolutions of `paper`'s first stage on a
/// window of 3 frames (`[3, 64, 216, 248]` to 128 channels at stride 2;
/// `[3, 128, 108, 124]` to 128 at stride 1), forward and forward +
/// backward, through the crate's `Conv` (strided products over row phases)
/// and candle's `conv2d`: 5.92 and 11.85 GFLOP forward (the backward twice
/// that).
fn bench_conv(c: &mut Criterion) {
    let mut group = c.benchmark_group("conv");
    group.sample_size(10);
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    for (name, cin, h, w, stride) in [
        ("paper_stage1_conv1", 64, 216, 248, 2),
        ("paper_stage1_conv2", 128, 108, 124, 1),
    ] {
        let conv = tdfa_stpdfa::Conv::new(cin, 128, 3, stride, 1, vb.pp(name)).expect("conv");
        let x = Tensor::rand(-1f32, 1.0, (3, cin, h, w), &Device::Cpu).expect("rand");
        group.bench_function(BenchmarkId::new("forward_phases", name), |b| {
            b.iter(|| black_box(conv.forward(&x).expect("conv")))
        });
        group.bench_function(BenchmarkId::new("forward_candle", name), |b| {
            b.iter(|| black_box(conv.forward_candle(&x).expect("conv")))
        });
        let xv = Var::from_tensor(&x).expect("var");
        group.bench_function(BenchmarkId::new("backward_phases", name), |b| {
            b.iter(|| {
                let y = conv.forward(xv.as_tensor()).expect("conv");
                black_box(y.sum_all().expect("sum").backward().expect("backward"))
            })
        });
    }
    group.finish();
}

criterion_group!(
    benches,
    bench_op,
    bench_aggregator,
    bench_matmul,
    bench_conv
);
criterion_main!(benches);
