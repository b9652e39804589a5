//! The alignment test that matters: BEV maps of consecutive simulated scans
//! of a static scene line up after alignment, and not without it.
//!
//! The tiny world's first traversal is run through the whole front end:
//! RANSAC ego-velocity and dynamic point removal (tdfa-radar), pillars and
//! a freshly initialised PFN in evaluation mode on the `tiny` grid
//! (0.64 m cells; tdfa-bev), then the trajectory and the warp. For windows
//! where the radar moved at least 1 m between the older frame (two scans
//! back) and the newest, the Pearson correlation of the older map with the
//! newest is compared unaligned, aligned, aligned with the sign flipped,
//! and aligned with the true yaw rate (the option beyond the paper).
//!
//! Measured (69 windows): median correlation unaligned 0.351, aligned
//! 0.653, wrong sign 0.155, with the yaw rate 0.689; aligned better than
//! unaligned in 63 windows (the others are at turns). On the `paper` grid
//! (0.32 m) the same run gave 0.111 unaligned against 0.449 aligned, but
//! takes 29 s, so the test runs `tiny`. The
//! maps are box-blurred over 3 x 3 cells before correlating, because radar
//! points scatter by a cell or so between scans (range and angle noise);
//! the blur measures overlap of structure, not of single cells.

use candle::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use std::f64::consts::{PI, TAU};
use tdfa_align::{AlignConfig, Aligner, Grid, MotionSample, WarpPath, translate};
use tdfa_bev::{BevConfig, PillarFeatureNet};

use tdfa_radar::{EgoVelocityEstimator, remove_dynamic_points, scan_rng};

fn pearson(a: &Tensor, b: &Tensor) -> f64 {
    let blur = |t: &Tensor| t.avg_pool2d_with_stride(3, 1).unwrap();
    let (a, b) = (crate::values(&blur(a)), crate::values(&blur(b)));
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(&b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    sab / (saa * sbb).sqrt()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

#[test]
fn aligned_maps_of_a_static_scene_correlate_far_better_than_unaligned() {
    let mut sim = tdfa_sim::SimConfig::tiny();
    sim.scenarios[0].traversals.truncate(1);
    let seq = tdfa_sim::simulate(&sim).unwrap().remove(0);

    let bev = BevConfig::tiny();
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let net = PillarFeatureNet::new(bev.clone(), vb).unwrap();
    // candle draws initial weights from an unseeded generator: replace the
    // random ones (the linear layer's) with seeded draws of the same
    // uniform law, so that the figures below are the same every run.
    for (name, var) in vars.data().lock().unwrap().iter() {
        if let [out, inp] = var.dims() {
            let bound = 1.0 / (*inp as f64).sqrt();
            let mut state = 0x9e37_79b9_7f4a_7c15_u64 ^ name.len() as u64;
            let v: Vec<f32> = (0..out * inp)
                .map(|_| {
                    state = state
                        .wrapping_mul(6_364_136_223_846_793_005)
                        .wrapping_add(1_442_695_040_888_963_407);
                    let u = (state >> 11) as f64 / (1u64 << 53) as f64;
                    ((2.0 * u - 1.0) * bound) as f32
                })
                .collect();
            var.set(&Tensor::from_vec(v, (*out, *inp), &Device::Cpu).unwrap())
                .unwrap();
        }
    }
    let (rows, cols) = bev.grid();
    let grid = Grid {
        x_min_m: f64::from(bev.x_range_m[0]),
        y_min_m: f64::from(bev.y_range_m[0]),
        cell_m: bev.pillar_size_m.map(f64::from),
        rows,
        cols,
    };
    let aligner = Aligner::new(AlignConfig::default(), grid).unwrap();
    let yaw_cfg = AlignConfig {
        use_yaw_rate: true,
        ..Default::default()
    };
    let yaw_aligner = Aligner::new(yaw_cfg, grid).unwrap();
    let estimator = EgoVelocityEstimator::new(Default::default()).unwrap();

    // Front end per scan: the static points and the estimated velocity.
    let mut statics = Vec::new();
    let mut motion = Vec::new();
    for (k, scan) in seq.scans.iter().enumerate() {
        // The true yaw rate from the poses, for the option beyond the paper.
        let (a, b) = if k + 1 < seq.poses.len() {
            (k, k + 1)
        } else {
            (k - 1, k)
        };
        let (pa, pb) = (&seq.poses[a], &seq.poses[b]);
        let dyaw = (pb.yaw - pa.yaw + PI).rem_euclid(TAU) - PI;
        let yaw_rate = dyaw / (pb.timestamp_secs - pa.timestamp_secs);
        let Ok(dpr) = remove_dynamic_points(scan, &estimator, &mut scan_rng(3, k)) else {
            statics.push(None);
            motion.push(None);
            continue;
        };
        motion.push(Some(MotionSample {
            velocity_mps: dpr.ego_velocity.velocity,
            timestamp_secs: Some(scan.timestamp_secs()),
            yaw_rate_rps: Some(yaw_rate),
        }));
        statics.push(Some(dpr.static_scan));
    }

    let (mut unaligned, mut aligned, mut flipped) = (Vec::new(), Vec::new(), Vec::new());
    let mut with_yaw = Vec::new();
    let mut t = 2;
    while t < seq.scans.len() {
        let window = [t - 2, t - 1, t];
        let samples: Option<Vec<MotionSample>> = window.iter().map(|&k| motion[k]).collect();
        let scans: Option<Vec<_>> = window.iter().map(|&k| statics[k].as_ref()).collect();
        t += 3;
        let (Some(samples), Some(scans)) = (samples, scans) else {
            continue;
        };
        let trajectory = aligner.trajectory(&samples).unwrap();
        let shift = trajectory.offsets[0].shift_cells;
        if shift[0].hypot(shift[1]) * 0.64 < 1.0 {
            continue;
        }
        let (maps, _) = net.encode_per_scan(&scans, false).unwrap();
        let out = aligner
            .align(&maps, std::slice::from_ref(&trajectory))
            .unwrap();
        let wrong = translate(&maps[0], &[[-shift[0], -shift[1]]], WarpPath::Auto).unwrap();
        unaligned.push(pearson(&maps[0], &maps[2]));
        aligned.push(pearson(&out[0], &maps[2]));
        flipped.push(pearson(&wrong, &maps[2]));
        let yaw_trajectory = yaw_aligner.trajectory(&samples).unwrap();
        let turned = yaw_aligner.align(&maps, &[yaw_trajectory]).unwrap();
        with_yaw.push(pearson(&turned[0], &maps[2]));
    }
    let n = aligned.len();
    let (u, a, f) = (
        median(unaligned.clone()),
        median(aligned.clone()),
        median(flipped.clone()),
    );
    let y = median(with_yaw.clone());
    let better = aligned
        .iter()
        .zip(&unaligned)
        .filter(|(a, u)| a > u)
        .count();
    eprintln!(
        "{n} windows: median correlation unaligned {u:.3}, aligned {a:.3}, wrong sign {f:.3}, with the true yaw rate {y:.3}; \
         aligned better in {better}"
    );
    assert!(n >= 20, "{n} windows moved 1 m");
    assert!(
        a > 0.5 && a > 1.5 * u,
        "aligned {a:.3} against unaligned {u:.3}"
    );
    assert!(
        f < 0.6 * u,
        "the wrong sign {f:.3} is worse than none {u:.3}"
    );
    assert!(better * 100 >= n * 85, "aligned better in {better} of {n}");
    assert!(y > a - 0.02, "the yaw rate {y:.3} does not hurt {a:.3}");
}
