//! The warp: impulses, the three paths against each other, gradients.

use candle::{DType, Device, Tensor, Var};
use tdfa_align::{AlignConfig, Aligner, FrameOffset, Grid, WarpPath, sample_bilinear, translate};

use crate::{max_diff, noise_map, values};

const PATHS: [WarpPath; 3] = [WarpPath::Auto, WarpPath::Composed, WarpPath::Reference];

fn impulse(h: usize, w: usize, at: (usize, usize)) -> Tensor {
    let mut v = vec![0f32; 2 * h * w];
    // Channel 0 and channel 1 (twice as large), one cell each.
    v[at.0 * w + at.1] = 1.0;
    v[h * w + at.0 * w + at.1] = 2.0;
    Tensor::from_vec(v, (1, 2, h, w), &Device::Cpu).unwrap()
}

fn nonzero(t: &Tensor, h: usize, w: usize) -> Vec<(usize, usize, usize, f64)> {
    values(t)
        .iter()
        .enumerate()
        .filter(|(_, v)| **v != 0.0)
        .map(|(k, v)| (k / (h * w), (k % (h * w)) / w, k % w, *v))
        .collect()
}

#[test]
fn an_integer_shift_moves_an_impulse_by_exactly_its_cells() {
    let (h, w) = (12, 10);
    let map = impulse(h, w, (5, 6));
    for path in PATHS {
        // out[i, j] = in[i + 2, j - 3]: the impulse moves to (3, 9).
        let out = translate(&map, &[[2.0, -3.0]], path).unwrap();
        assert_eq!(
            nonzero(&out, h, w),
            vec![(0, 3, 9, 1.0), (1, 3, 9, 2.0)],
            "{path:?}"
        );
        // Shifted off the map: nothing is left.
        let gone = translate(&map, &[[-7.0, 0.0]], path).unwrap();
        assert!(nonzero(&gone, h, w).is_empty(), "{path:?}");
        let far = translate(&map, &[[1e9, -1e12]], path).unwrap();
        assert!(nonzero(&far, h, w).is_empty(), "{path:?}");
    }
}

#[test]
fn a_fractional_shift_splits_an_impulse_over_its_neighbours() {
    let (h, w) = (12, 10);
    let map = impulse(h, w, (5, 6));
    for path in PATHS {
        // Row 5 reads 5.25 (0.75 of row 5), row 4 reads 4.25 (0.25 of row
        // 5); columns 6 and 5 read 6.5 and 5.5 (half of column 6 each).
        let out = translate(&map, &[[0.25, 0.5]], path).unwrap();
        let got = nonzero(&out, h, w);
        let want = [
            (0, 4, 5, 0.125),
            (0, 4, 6, 0.125),
            (0, 5, 5, 0.375),
            (0, 5, 6, 0.375),
            (1, 4, 5, 0.25),
            (1, 4, 6, 0.25),
            (1, 5, 5, 0.75),
            (1, 5, 6, 0.75),
        ];
        assert_eq!(got.len(), want.len(), "{path:?}: {got:?}");
        for (g, w) in got.iter().zip(want) {
            assert_eq!((g.0, g.1, g.2), (w.0, w.1, w.2), "{path:?}");
            assert!((g.3 - w.3).abs() < 1e-7, "{path:?}: {g:?} vs {w:?}");
        }
        let total: f64 = got.iter().map(|g| g.3).sum();
        assert!((total - 3.0).abs() < 1e-6, "mass is kept inside the map");
    }
}

/// The warped map and the gradient of `sum(weights * warp(map))` to the map.
fn warp_and_gradient(
    map: &Tensor,
    weights: &Tensor,
    shifts: &[[f64; 2]],
    path: WarpPath,
) -> (Vec<f64>, Vec<f64>) {
    let var = Var::from_tensor(map).unwrap();
    let out = translate(var.as_tensor(), shifts, path).unwrap();
    let loss = (&out * weights).unwrap().sum_all().unwrap();
    let grads = loss.backward().unwrap();
    (values(&out), values(grads.get(var.as_tensor()).unwrap()))
}

#[test]
fn the_three_paths_agree_in_values_and_gradients() {
    let shifts = [[1.7, -2.2], [-0.4, 0.9], [0.0, 3.0], [-13.5, 20.25]];
    for dtype in [DType::F32, DType::F64] {
        let map = noise_map((4, 3, 11, 9), 5, dtype);
        let weights = noise_map((4, 3, 11, 9), 6, dtype);
        let mut results = Vec::new();
        for path in PATHS {
            results.push(warp_and_gradient(&map, &weights, &shifts, path));
        }
        let tol = if dtype == DType::F32 { 1e-6 } else { 1e-13 };
        for (k, r) in results.iter().enumerate().skip(1) {
            assert!(
                max_diff(&results[0].0, &r.0) < tol,
                "{dtype:?} path {k} values"
            );
            assert!(
                max_diff(&results[0].1, &r.1) < tol,
                "{dtype:?} path {k} gradients"
            );
        }
        assert!(results[0].1.iter().any(|g| *g != 0.0));
    }
}

#[test]
fn the_warp_gradient_matches_finite_differences() {
    // L = sum(W * warp(F)) is linear in F, so central differences are exact
    // up to rounding; f64.
    let dims = (2, 2, 7, 6);
    let map = noise_map(dims, 8, DType::F64);
    let weights = noise_map(dims, 9, DType::F64);
    let shifts = [[0.3, -1.6], [-2.75, 0.45]];
    for path in PATHS {
        let loss = |m: &Tensor| -> f64 {
            let out = translate(m, &shifts, path).unwrap();
            (&out * &weights)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar()
                .unwrap()
        };
        let (_, analytic) = warp_and_gradient(&map, &weights, &shifts, path);
        let base = values(&map);
        let eps = 1e-6;
        for k in (0..base.len()).step_by(3) {
            let mut plus = base.clone();
            plus[k] += eps;
            let mut minus = base.clone();
            minus[k] -= eps;
            let t = |v: Vec<f64>| Tensor::from_vec(v, dims, &Device::Cpu).unwrap();
            let fd = (loss(&t(plus)) - loss(&t(minus))) / (2.0 * eps);
            assert!(
                (fd - analytic[k]).abs() < 1e-8,
                "{path:?} [{k}]: {fd} vs {}",
                analytic[k]
            );
        }
    }
}

#[test]
fn the_general_sampler_rotates_a_map_about_the_sensor() {
    // A quarter turn on a square grid centred on the sensor: the sample of
    // output cell (i, j) comes from a rotated position.
    let grid = Grid {
        x_min_m: -4.0,
        y_min_m: -4.0,
        cell_m: [1.0, 1.0],
        rows: 8,
        cols: 8,
    };
    let aligner = Aligner::new(AlignConfig::default(), grid).unwrap();
    let offset = FrameOffset {
        shift_m: [0.0, 0.0],
        shift_cells: [0.0, 0.0],
        yaw_rad: std::f64::consts::FRAC_PI_2,
    };
    // A point ahead of the sensor at (2.5, 0.5) m is cell (6, 4).
    let map = impulse(8, 8, (6, 4));
    let out = aligner.warp(&map, &[offset]).unwrap();
    // Rotated by +90 deg, the newest frame sees it at (0.5, -2.5): cell (4, 1).
    let got = nonzero(&out, 8, 8);
    assert_eq!(got.len(), 2, "{got:?}");
    assert_eq!((got[0].1, got[0].2), (4, 1));
    assert!((got[0].3 - 1.0).abs() < 1e-6);
    // A zero rotation is the translation path.
    let shifted = FrameOffset {
        shift_cells: [1.0, 0.0],
        shift_m: [1.0, 0.0],
        yaw_rad: 0.0,
    };
    let a = aligner.warp(&map, &[shifted]).unwrap();
    let coords = vec![
        (0..64)
            .map(|c| [(c / 8) as f64 + 1.0, (c % 8) as f64])
            .collect(),
    ];
    let b = sample_bilinear(&map, &coords).unwrap();
    assert_eq!(values(&a), values(&b));
}

#[test]
fn bad_warp_inputs_are_errors() {
    let map = noise_map((2, 1, 4, 4), 1, DType::F32);
    assert!(
        translate(&map, &[[0.0, 0.0]], WarpPath::Auto).is_err(),
        "one shift for two maps"
    );
    assert!(translate(&map, &[[f64::NAN, 0.0], [0.0, 0.0]], WarpPath::Auto).is_err());
    let flat = Tensor::zeros((4, 4), DType::F32, &Device::Cpu).unwrap();
    assert!(translate(&flat, &[[0.0, 0.0]], WarpPath::Auto).is_err());
    assert!(sample_bilinear(&map, &[vec![[0.0, 0.0]; 16]]).is_err());
}

/// A grid of 1 m cells ahead of the sensor, centred across.
fn metre_grid(rows: usize, cols: usize) -> Grid {
    Grid {
        x_min_m: 0.0,
        y_min_m: -(cols as f64) / 2.0,
        cell_m: [1.0, 1.0],
        rows,
        cols,
    }
}

#[test]
fn a_coarser_level_moves_by_the_shift_over_its_stride() {
    let grid = metre_grid(9, 8);
    let aligner = Aligner::new(AlignConfig::default(), grid).unwrap();
    let offset = FrameOffset {
        shift_m: [3.0, -2.0],
        shift_cells: [3.0, -2.0],
        yaw_rad: 0.0,
    };
    // Level 1 of a 9 x 8 grid is 5 x 4; the shift there is half.
    let level1 = noise_map((1, 2, 5, 4), 3, DType::F64);
    let got = aligner.warp_level(&level1, &[offset], 1).unwrap();
    let want = translate(&level1, &[[1.5, -1.0]], WarpPath::Auto).unwrap();
    assert_eq!(values(&got), values(&want));
    // Level 0 is the warp itself.
    let level0 = noise_map((1, 2, 9, 8), 4, DType::F64);
    assert_eq!(
        values(&aligner.warp_level(&level0, &[offset], 0).unwrap()),
        values(&aligner.warp(&level0, &[offset]).unwrap())
    );
    // The wrong size for the level, or a rotation, is an error.
    assert!(aligner.warp_level(&level0, &[offset], 1).is_err());
    let turning = FrameOffset {
        yaw_rad: 0.1,
        ..offset
    };
    assert!(aligner.warp_level(&level1, &[turning], 1).is_err());
}

#[test]
fn whole_cells_moves_a_cell_whole_at_every_level() {
    let grid = metre_grid(12, 10);
    let cfg = AlignConfig {
        whole_cells: true,
        ..Default::default()
    };
    let whole = Aligner::new(cfg, grid).unwrap();
    let resampled = Aligner::new(AlignConfig::default(), grid).unwrap();
    let offset = FrameOffset {
        shift_m: [2.4, -2.6],
        shift_cells: [2.4, -2.6],
        yaw_rad: 0.0,
    };
    let map = impulse(12, 10, (5, 6));
    // Rounded to (2, -3): the impulse lands whole on (3, 9), where the
    // bilinear warp spreads it over four cells.
    assert_eq!(whole.applied_shift(&offset, 0), [2.0, -3.0]);
    assert_eq!(resampled.applied_shift(&offset, 1), [1.2, -1.3]);
    let out = whole.warp(&map, &[offset]).unwrap();
    assert_eq!(nonzero(&out, 12, 10), vec![(0, 3, 9, 1.0), (1, 3, 9, 2.0)]);
    let spread = resampled.warp(&map, &[offset]).unwrap();
    assert_eq!(nonzero(&spread, 12, 10).len(), 8);
    // Level 1 rounds the halved shift, (1.2, -1.3) to (1, -1).
    let level1 = noise_map((1, 2, 6, 5), 5, DType::F64);
    let got = whole.warp_level(&level1, &[offset], 1).unwrap();
    let want = translate(&level1, &[[1.0, -1.0]], WarpPath::Auto).unwrap();
    assert_eq!(values(&got), values(&want));
    // The gradient moves back whole too: d sum(out) / d map is one on
    // the cells that land on the grid and zero on the others.
    let var = Var::from_tensor(&map).unwrap();
    let grads = whole
        .warp(var.as_tensor(), &[offset])
        .unwrap()
        .sum_all()
        .unwrap()
        .backward()
        .unwrap();
    let g = values(grads.get(var.as_tensor()).unwrap());
    assert!(g.iter().all(|&v| v == 0.0 || v == 1.0), "{g:?}");
    // Rotating and rounding at once is refused.
    let both = AlignConfig {
        whole_cells: true,
        use_yaw_rate: true,
        ..Default::default()
    };
    let err = Aligner::new(both, grid).unwrap_err().to_string();
    assert!(err.contains("whole_cells"), "{err}");
}
