//! The sparse convolution against a dense one (built from candle's
//! `conv2d`, slice by slice in z) on random small grids: values and both
//! gradients to 1e-5; the transposed map as the downsample's adjoint.

use std::sync::Arc;

use candle::{DType, Device, Tensor, Var};
use tdfa_peers::sparse::{KernelMap, SparseCoords, sparse_conv};

use crate::{Stream, max_abs};

const GRID: [usize; 3] = [6, 4, 4];

/// A random set of voxels of item 0 in the grid (about `density` of it)
/// and their features `[n, cin]`.
fn random_voxels(density: f32, cin: usize, seed: u64) -> (SparseCoords, Var) {
    let mut s = Stream::new(seed);
    let mut coords = Vec::new();
    for z in 0..GRID[2] {
        for y in 0..GRID[1] {
            for x in 0..GRID[0] {
                if s.draw() < density {
                    coords.push([0, x as i32, y as i32, z as i32]);
                }
            }
        }
    }
    let n = coords.len();
    let values: Vec<f32> = (0..n * cin).map(|_| 2.0 * s.draw() - 1.0).collect();
    let f = Var::from_tensor(&Tensor::from_vec(values, (n, cin), &Device::Cpu).unwrap()).unwrap();
    (SparseCoords::new(coords).unwrap(), f)
}

fn random(shape: (usize, usize, usize), scale: f32, seed: u64) -> Var {
    let mut s = Stream::new(seed);
    let n = shape.0 * shape.1 * shape.2;
    let values: Vec<f32> = (0..n).map(|_| scale * (2.0 * s.draw() - 1.0)).collect();
    Var::from_tensor(&Tensor::from_vec(values, shape, &Device::Cpu).unwrap()).unwrap()
}

/// The one-hot `[X Y Z, n]` that places voxel i at cell `(z X + x) Y + y`
/// of a grid of `dims`.
fn placement(coords: &SparseCoords, dims: [usize; 3]) -> Tensor {
    let [gx, gy, gz] = dims;
    let mut p = vec![0f32; gx * gy * gz * coords.len()];
    for (i, c) in coords.coords().iter().enumerate() {
        let cell = (c[3] as usize * gx + c[1] as usize) * gy + c[2] as usize;
        p[cell * coords.len() + i] = 1.0;
    }
    Tensor::from_vec(p, (gx * gy * gz, coords.len()), &Device::Cpu).unwrap()
}

/// Features `[n, C]` on a dense grid, as z slices `[1, C, X, Y]`.
fn slices(features: &Tensor, place: &Tensor, dims: [usize; 3]) -> Vec<Tensor> {
    let [gx, gy, gz] = dims;
    let c = features.dim(1).unwrap();
    let dense = place
        .matmul(features)
        .unwrap()
        .reshape((gz, gx, gy, c))
        .unwrap()
        .permute((0, 3, 1, 2))
        .unwrap();
    (0..gz)
        .map(|z| dense.narrow(0, z, 1).unwrap().contiguous().unwrap())
        .collect()
}

/// z slices `[1, C, X, Y]` back to the voxels' rows `[n, C]`.
fn gather(out: &[Tensor], place: &Tensor) -> Tensor {
    let stacked = Tensor::cat(out, 0).unwrap();
    let (gz, c, gx, gy) = stacked.dims4().unwrap();
    let flat = stacked
        .permute((0, 2, 3, 1))
        .unwrap()
        .reshape((gz * gx * gy, c))
        .unwrap();
    place.t().unwrap().matmul(&flat).unwrap()
}

/// The kernel of offset plane `dz` as conv2d's `[C_out, C_in, kx, ky]`,
/// from weights `[volume, C_in, C_out]` laid out x fastest.
fn plane(weight: &Tensor, k: usize, dz: usize) -> Tensor {
    let (_, cin, cout) = weight.dims3().unwrap();
    weight
        .reshape((k, k, k, cin, cout))
        .unwrap()
        .narrow(0, dz, 1)
        .unwrap()
        .squeeze(0)
        .unwrap()
        .permute((3, 2, 1, 0))
        .unwrap()
        .contiguous()
        .unwrap()
}

fn assert_close(a: &Tensor, b: &Tensor, what: &str) {
    let diff = max_abs(&(a - b).unwrap());
    let size = max_abs(b);
    assert!(size > 0.1, "{what}: nothing to compare ({size})");
    assert!(
        diff <= 1e-5,
        "{what}: differs by {diff} (values up to {size})"
    );
}

/// Compares the sparse output and both gradients of `sum(out * probe)`
/// with the dense path's.
fn compare(sparse: &Tensor, dense: &Tensor, f: &Var, w: &Var, seed: u64) {
    let (n, c) = sparse.dims2().unwrap();
    let probe = random((1, n, c), 1.0, seed).as_tensor().squeeze(0).unwrap();
    assert_close(sparse, dense, "forward");
    let gs = (sparse * &probe)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let gd = (dense * &probe)
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    for (v, what) in [
        (f.as_tensor(), "features' gradient"),
        (w.as_tensor(), "weights' gradient"),
    ] {
        assert_close(gs.get(v).unwrap(), gd.get(v).unwrap(), what);
    }
}

#[test]
fn a_submanifold_convolution_equals_the_dense_one_at_the_occupied_voxels() {
    for (seed, density, k) in [(1, 0.35, 3), (2, 0.6, 3), (3, 0.3, 5)] {
        let (coords, f) = random_voxels(density, 3, seed);
        let w = random((k * k * k, 3, 4), 0.3, 10 + seed);
        let map = Arc::new(KernelMap::submanifold(&coords, k).unwrap());
        assert_eq!(
            (map.inputs(), map.outputs(), map.volume()),
            (coords.len(), coords.len(), k * k * k)
        );
        let sparse = sparse_conv(f.as_tensor(), w.as_tensor(), &map).unwrap();
        // Dense: out_z = sum over dz of conv2d(in_{z + dz - r}, plane dz).
        let place = placement(&coords, GRID);
        let input = slices(f.as_tensor(), &place, GRID);
        let r = k / 2;
        let out: Vec<Tensor> = (0..GRID[2])
            .map(|z| {
                let mut acc: Option<Tensor> = None;
                for dz in 0..k {
                    let src = z as i64 + dz as i64 - r as i64;
                    if !(0..GRID[2] as i64).contains(&src) {
                        continue;
                    }
                    let y = input[src as usize]
                        .conv2d(&plane(w.as_tensor(), k, dz), r, 1, 1, 1)
                        .unwrap();
                    acc = Some(match acc {
                        Some(a) => (a + y).unwrap(),
                        None => y,
                    });
                }
                acc.unwrap()
            })
            .collect();
        compare(&sparse, &gather(&out, &place), &f, &w, 20 + seed);
    }
}

#[test]
fn a_stride_two_convolution_equals_the_dense_one_at_the_coarse_voxels() {
    for (seed, density) in [(4, 0.3), (5, 0.7)] {
        let (coords, f) = random_voxels(density, 2, seed);
        let w = random((8, 2, 3), 0.5, 10 + seed);
        let (coarse, map) = coords.downsample();
        let map = Arc::new(map);
        assert_eq!((map.inputs(), map.outputs()), (coords.len(), coarse.len()));
        let sparse = sparse_conv(f.as_tensor(), w.as_tensor(), &map).unwrap();
        let place = placement(&coords, GRID);
        let input = slices(f.as_tensor(), &place, GRID);
        let half = GRID.map(|g| g / 2);
        let out: Vec<Tensor> = (0..half[2])
            .map(|z| {
                let a = input[2 * z]
                    .conv2d(&plane(w.as_tensor(), 2, 0), 0, 2, 1, 1)
                    .unwrap();
                let b = input[2 * z + 1]
                    .conv2d(&plane(w.as_tensor(), 2, 1), 0, 2, 1, 1)
                    .unwrap();
                (a + b).unwrap()
            })
            .collect();
        compare(
            &sparse,
            &gather(&out, &placement(&coarse, half)),
            &f,
            &w,
            30 + seed,
        );
    }
}

#[test]
fn the_transposed_map_is_the_downsample_s_adjoint() {
    // <down(x), y> = <x, up(y)> with each offset's weights transposed.
    let (coords, x) = random_voxels(0.5, 3, 6);
    let (coarse, map) = coords.downsample();
    let map = Arc::new(map);
    let up = Arc::new(map.transposed());
    assert_eq!((up.inputs(), up.outputs()), (coarse.len(), coords.len()));
    let w = random((8, 3, 5), 0.5, 7);
    let y = random((1, coarse.len(), 5), 1.0, 8)
        .as_tensor()
        .squeeze(0)
        .unwrap();
    let down = sparse_conv(x.as_tensor(), w.as_tensor(), &map).unwrap();
    let wt = w.as_tensor().transpose(1, 2).unwrap();
    let back = sparse_conv(&y, &wt, &up).unwrap();
    let lhs = (down * &y)
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    let rhs = (x.as_tensor() * back)
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(
        (lhs - rhs).abs() < 1e-4 * lhs.abs().max(1.0),
        "{lhs} vs {rhs}"
    );
}

#[test]
fn kernels_never_join_two_items_and_bad_inputs_are_errors() {
    let (coords, f) = random_voxels(0.5, 2, 9);
    let w = random((27, 2, 2), 0.5, 10);
    let alone = sparse_conv(
        f.as_tensor(),
        w.as_tensor(),
        &Arc::new(KernelMap::submanifold(&coords, 3).unwrap()),
    )
    .unwrap();
    // The same voxels again as item 1, with other features: item 0's
    // output does not change.
    let n = coords.len();
    let mut both = coords.coords().to_vec();
    both.extend(coords.coords().iter().map(|c| [1, c[1], c[2], c[3]]));
    let both = SparseCoords::new(both).unwrap();
    let other = (f.as_tensor() * -3.0).unwrap();
    let features = Tensor::cat(&[f.as_tensor(), &other], 0).unwrap();
    let map = Arc::new(KernelMap::submanifold(&both, 3).unwrap());
    let joint = sparse_conv(&features, w.as_tensor(), &map).unwrap();
    assert_close(
        &joint.narrow(0, 0, n).unwrap(),
        &alone,
        "item 0 beside item 1",
    );
    // A repeated voxel, an even kernel, a map of another size, f64.
    assert!(SparseCoords::new(vec![[0, 1, 2, 3], [0, 1, 2, 3]]).is_err());
    assert!(KernelMap::submanifold(&coords, 2).is_err());
    assert!(
        sparse_conv(
            &features,
            w.as_tensor(),
            &Arc::new(KernelMap::submanifold(&coords, 3).unwrap())
        )
        .is_err()
    );
    let f64s = f.as_tensor().to_dtype(DType::F64).unwrap();
    let w64 = w.as_tensor().to_dtype(DType::F64).unwrap();
    let map = Arc::new(KernelMap::submanifold(&coords, 3).unwrap());
    assert!(sparse_conv(&f64s, &w64, &map).is_err());
}
