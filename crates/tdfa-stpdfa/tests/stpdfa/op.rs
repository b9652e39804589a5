//! The deformable sampling op: the CPU kernel against the reference, in
//! values and in all three gradients, and against finite differences.

use candle::{DType, Device, Tensor, Var};
use tdfa_stpdfa::{OpPath, deformable_sample, deformable_sample_from_cells, reference_points};

use crate::{max_diff, uniform, values};

/// (B, Q, heads, points, H, W, Dh)
const SHAPES: [(usize, usize, usize, usize, usize, usize, usize); 4] = [
    (1, 6, 1, 1, 3, 4, 2),
    (2, 20, 4, 4, 5, 7, 8),
    (1, 35, 8, 4, 5, 7, 4),
    (3, 12, 2, 3, 9, 2, 5),
];

struct Inputs {
    value: Var,
    loc: Var,
    attn: Var,
    probe: Tensor,
}

fn inputs(
    shape: (usize, usize, usize, usize, usize, usize, usize),
    seed: u64,
    dtype: DType,
) -> Inputs {
    let (b, q, nh, np, h, w, dh) = shape;
    // Locations from 2 cells outside to 2 beyond the far edge: many
    // samples have corners off the map, some lie wholly outside.
    let rows = uniform(&[b, q, nh, np, 1], -2.0, h as f64 + 1.0, seed + 1, dtype);
    let cols = uniform(&[b, q, nh, np, 1], -2.0, w as f64 + 1.0, seed + 2, dtype);
    Inputs {
        value: Var::from_tensor(&uniform(&[b, nh, h, w, dh], -1.0, 1.0, seed, dtype)).unwrap(),
        loc: Var::from_tensor(&Tensor::cat(&[rows, cols], 4).unwrap()).unwrap(),
        attn: Var::from_tensor(&uniform(&[b, q, nh, np], 0.0, 1.0, seed + 3, dtype)).unwrap(),
        probe: uniform(&[b, q, nh, dh], -1.0, 1.0, seed + 4, dtype),
    }
}

/// The output and the gradients of `sum(probe * out)` for value,
/// locations and weights.
fn run(x: &Inputs, path: OpPath) -> [Vec<f64>; 4] {
    let out = deformable_sample(
        x.value.as_tensor(),
        x.loc.as_tensor(),
        x.attn.as_tensor(),
        path,
    )
    .unwrap();
    let grads = (&out * &x.probe)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let g = |v: &Var| values(grads.get(v.as_tensor()).unwrap());
    [values(&out), g(&x.value), g(&x.loc), g(&x.attn)]
}

#[test]
fn the_kernel_matches_the_reference_in_values_and_gradients() {
    for (k, &shape) in SHAPES.iter().enumerate() {
        let x = inputs(shape, 10 * k as u64, DType::F32);
        let fast = run(&x, OpPath::Auto);
        let slow = run(&x, OpPath::Reference);
        for (what, (a, b)) in ["forward", "d value", "d locations", "d weights"]
            .iter()
            .zip(fast.iter().zip(&slow))
        {
            let scale = b.iter().map(|v| v.abs()).fold(1.0, f64::max);
            let diff = max_diff(a, b);
            assert!(
                diff <= 1e-5 * scale,
                "shape {shape:?} {what}: {diff:e} (scale {scale})"
            );
        }
        // Non-trivial: some samples landed, some gradients are non-zero.
        assert!(fast[0].iter().any(|v| *v != 0.0));
        assert!(fast[2].iter().any(|v| *v != 0.0));
    }
}

#[test]
fn samples_wholly_outside_the_map_give_zero() {
    let x = inputs((1, 4, 1, 2, 3, 3, 2), 99, DType::F64);
    let far = Tensor::full(-5.0f64, (1, 4, 1, 2, 2), &Device::Cpu).unwrap();
    for path in [OpPath::Auto, OpPath::Reference] {
        let out = deformable_sample(x.value.as_tensor(), &far, x.attn.as_tensor(), path).unwrap();
        assert!(values(&out).iter().all(|v| *v == 0.0), "{path:?}");
    }
    // At integer locations the op reads the cell itself.
    let value = Tensor::arange(0.0f64, 9.0, &Device::Cpu)
        .unwrap()
        .reshape((1, 1, 3, 3, 1))
        .unwrap();
    let loc = Tensor::new(&[2.0f64, 1.0], &Device::Cpu)
        .unwrap()
        .reshape((1, 1, 1, 1, 2))
        .unwrap();
    let attn = Tensor::new(&[0.5f64], &Device::Cpu)
        .unwrap()
        .reshape((1, 1, 1, 1))
        .unwrap();
    for path in [OpPath::Auto, OpPath::Reference] {
        let out = deformable_sample(&value, &loc, &attn, path).unwrap();
        assert_eq!(values(&out), vec![0.5 * 7.0], "{path:?}");
    }
}

#[test]
fn the_kernel_gradients_match_finite_differences_in_f64() {
    let shape = (2, 5, 2, 3, 4, 5, 3);
    let x = inputs(shape, 7, DType::F64);
    let [_, gv, gl, ga] = run(&x, OpPath::Auto);
    let loss = |value: &Tensor, loc: &Tensor, attn: &Tensor| -> f64 {
        let out = deformable_sample(value, loc, attn, OpPath::Auto).unwrap();
        (&out * &x.probe)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar()
            .unwrap()
    };
    let eps = 1e-6;
    let check = |which: usize, analytic: &[f64]| {
        let vars = [&x.value, &x.loc, &x.attn];
        let base = values(vars[which].as_tensor());
        let dims = vars[which].as_tensor().dims().to_vec();
        for k in (0..base.len()).step_by(5) {
            let at = |delta: f64| {
                let mut v = base.clone();
                v[k] += delta;
                let t = Tensor::from_vec(v, dims.as_slice(), &Device::Cpu).unwrap();
                let mut args: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
                args[which] = t;
                loss(&args[0], &args[1], &args[2])
            };
            let fd = (at(eps) - at(-eps)) / (2.0 * eps);
            assert!(
                (fd - analytic[k]).abs() < 1e-6,
                "input {which} [{k}]: {fd} vs {}",
                analytic[k]
            );
        }
    };
    check(0, &gv);
    check(1, &gl);
    check(2, &ga);
}

#[test]
fn bad_shapes_are_errors() {
    let x = inputs((1, 4, 2, 2, 3, 3, 2), 1, DType::F32);
    let short = x.attn.as_tensor().narrow(3, 0, 1).unwrap();
    assert!(
        deformable_sample(x.value.as_tensor(), x.loc.as_tensor(), &short, OpPath::Auto).is_err()
    );
    let f64_loc = x.loc.as_tensor().to_dtype(DType::F64).unwrap();
    assert!(
        deformable_sample(
            x.value.as_tensor(),
            &f64_loc,
            x.attn.as_tensor(),
            OpPath::Auto
        )
        .is_err()
    );
}

#[test]
fn a_token_major_value_view_gives_the_same_values_and_gradients() {
    for (k, &shape) in SHAPES.iter().enumerate() {
        let (b, _, nh, _, h, w, dh) = shape;
        let x = inputs(shape, 40 + k as u64, DType::F64);
        // The same values stored as `[B, H, W, heads, Dh]`, viewed as
        // `[B, heads, H, W, Dh]`: the layout the DFA layer hands the op.
        let stored = Var::from_tensor(
            &x.value
                .as_tensor()
                .permute((0, 2, 3, 1, 4))
                .unwrap()
                .contiguous()
                .unwrap(),
        )
        .unwrap();
        let view = stored.as_tensor().permute((0, 3, 1, 2, 4)).unwrap();
        assert_eq!(view.dims(), &[b, nh, h, w, dh]);
        let want = run(&x, OpPath::Auto);
        for path in [OpPath::Auto, OpPath::Reference] {
            let out =
                deformable_sample(&view, x.loc.as_tensor(), x.attn.as_tensor(), path).unwrap();
            let grads = (&out * &x.probe)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            // The value gradient comes back in the stored layout.
            let gv = grads
                .get(stored.as_tensor())
                .unwrap()
                .permute((0, 3, 1, 2, 4))
                .unwrap();
            let got = [
                values(&out),
                values(&gv),
                values(grads.get(x.loc.as_tensor()).unwrap()),
                values(grads.get(x.attn.as_tensor()).unwrap()),
            ];
            for (i, (a, b)) in got.iter().zip(&want).enumerate() {
                assert!(
                    max_diff(a, b) < 1e-12,
                    "{path:?} {shape:?} output/gradient {i}"
                );
            }
        }
    }
}

/// Offsets from the queries' cells, summed over groups of items (the DFA
/// layers' form) against the absolute locations `offsets +
/// reference_points` and the sum of the groups' outputs, on both paths, in
/// values and in the gradients of all three inputs.
#[test]
fn offsets_from_the_cells_summed_over_groups_equal_the_absolute_locations() {
    let dev = &Device::Cpu;
    let shapes = [(1, 1, 1, 3, 4, 2), (2, 4, 4, 5, 7, 8), (3, 2, 3, 9, 2, 5)];
    for (k, (b, nh, np, h, w, dh)) in shapes.into_iter().enumerate() {
        for groups in [1, 2, 3] {
            let (q, items) = (h * w, groups * b);
            let seed = 50 + 10 * k as u64 + groups as u64;
            let var = |dims: &[usize], lo: f64, hi: f64, seed: u64| {
                Var::from_tensor(&uniform(dims, lo, hi, seed, DType::F64)).unwrap()
            };
            let value = var(&[items, nh, h, w, dh], -1.0, 1.0, seed);
            let offsets = var(&[items, q, nh, np, 2], -3.0, 3.0, seed + 1);
            let attn = var(&[items, q, nh, np], 0.0, 1.0, seed + 2);
            let probe = uniform(&[b, q, nh, dh], -1.0, 1.0, seed + 3, DType::F64);
            let run = |out: Tensor| {
                let g = (&out * &probe)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
                let g = |v: &Var| values(g.get(v.as_tensor()).unwrap());
                [values(&out), g(&value), g(&offsets), g(&attn)]
            };
            let refs = reference_points(h, w, offsets.as_tensor()).unwrap();
            let loc = offsets.as_tensor().broadcast_add(&refs).unwrap();
            let each = deformable_sample(value.as_tensor(), &loc, attn.as_tensor(), OpPath::Auto);
            let summed = each
                .unwrap()
                .reshape((groups, b, q, nh, dh))
                .unwrap()
                .sum(0)
                .unwrap();
            let want = run(summed);
            for path in [OpPath::Auto, OpPath::Reference] {
                let got = run(deformable_sample_from_cells(
                    value.as_tensor(),
                    offsets.as_tensor(),
                    attn.as_tensor(),
                    groups,
                    path,
                )
                .unwrap());
                for (what, (a, b)) in ["forward", "d value", "d offsets", "d weights"]
                    .iter()
                    .zip(got.iter().zip(&want))
                {
                    let diff = max_diff(a, b);
                    assert!(diff < 1e-12, "{path:?} {groups} groups {what}: {diff:e}");
                }
                assert!(got[2].iter().any(|v| *v != 0.0));
            }
        }
    }
    // Queries that are not the map's cells, or items that do not divide
    // into the groups, are errors.
    let value = Tensor::zeros((2, 1, 3, 3, 1), DType::F64, dev).unwrap();
    let off = Tensor::zeros((2, 8, 1, 1, 2), DType::F64, dev).unwrap();
    let attn = Tensor::zeros((2, 8, 1, 1), DType::F64, dev).unwrap();
    assert!(deformable_sample_from_cells(&value, &off, &attn, 1, OpPath::Auto).is_err());
    let off = Tensor::zeros((2, 9, 1, 1, 2), DType::F64, dev).unwrap();
    let attn = Tensor::zeros((2, 9, 1, 1), DType::F64, dev).unwrap();
    assert!(deformable_sample_from_cells(&value, &off, &attn, 1, OpPath::Auto).is_ok());
    for groups in [0, 3] {
        assert!(deformable_sample_from_cells(&value, &off, &attn, groups, OpPath::Auto).is_err());
    }
}
