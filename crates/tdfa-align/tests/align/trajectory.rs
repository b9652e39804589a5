//! The trajectory: eq. 4-5 with real time steps, signs, fallbacks, yaw.

use tdfa_align::{AlignConfig, Error, Grid, MotionSample, Trajectory};

fn grid() -> Grid {
    Grid {
        x_min_m: 0.0,
        y_min_m: -39.68,
        cell_m: [0.32, 0.32],
        rows: 216,
        cols: 248,
    }
}

fn sample(v: [f64; 3], t: Option<f64>) -> MotionSample {
    MotionSample {
        velocity_mps: v,
        timestamp_secs: t,
        yaw_rate_rps: None,
    }
}

#[test]
fn each_step_uses_the_older_frames_velocity_and_its_real_dt() {
    let motion = [
        sample([10.0, 1.0, 0.3], Some(100.0)),
        sample([12.0, -2.0, 0.0], Some(100.08)),
        sample([50.0, 50.0, 0.0], Some(100.2)),
    ];
    let t = Trajectory::from_motion(&motion, &AlignConfig::default(), &grid()).unwrap();
    assert_eq!(t.frame_rate_steps, 0);
    // Frame 1 -> 2: 0.12 s at frame 1's velocity.
    let d1 = [12.0 * 0.12, -2.0 * 0.12];
    // Frame 0 -> 2: 0.08 s at frame 0's velocity, then the step above.
    let d0 = [10.0 * 0.08 + d1[0], 1.0 * 0.08 + d1[1]];
    for (k, d) in [(0, d0), (1, d1), (2, [0.0, 0.0])] {
        let o = t.offsets[k];
        assert!((o.shift_m[0] - d[0]).abs() < 1e-12, "frame {k}: {o:?}");
        assert!((o.shift_m[1] - d[1]).abs() < 1e-12, "frame {k}: {o:?}");
        assert!((o.shift_cells[0] - d[0] / 0.32).abs() < 1e-9);
        assert!((o.shift_cells[1] - d[1] / 0.32).abs() < 1e-9);
        assert_eq!(o.yaw_rad, 0.0);
    }
    // The newest frame's velocity never enters.
    assert!(t.offsets[0].shift_m[0] < 3.0);
}

#[test]
fn missing_or_backward_timestamps_fall_back_to_the_frame_rate_and_are_counted() {
    let cfg = AlignConfig {
        frame_rate_hz: 20.0,
        ..Default::default()
    };
    let motion = [
        sample([10.0, 0.0, 0.0], None),
        sample([10.0, 0.0, 0.0], Some(5.0)),
        sample([10.0, 0.0, 0.0], Some(4.9)),
        sample([10.0, 0.0, 0.0], Some(5.1)),
    ];
    let t = Trajectory::from_motion(&motion, &cfg, &grid()).unwrap();
    assert_eq!(t.frame_rate_steps, 2);
    // 0.05 + 0.05 + 0.2 s at 10 m/s.
    assert!((t.offsets[0].shift_m[0] - 3.0).abs() < 1e-12);
    assert!((t.offsets[2].shift_m[0] - 2.0).abs() < 1e-12);
}

#[test]
fn a_window_of_one_has_no_offset_and_bad_motion_is_an_error() {
    let one = Trajectory::from_motion(&[sample([3.0; 3], None)], &Default::default(), &grid());
    assert_eq!(one.unwrap().offsets.len(), 1);
    let err = Trajectory::from_motion(
        &[
            sample([1.0, 0.0, 0.0], Some(0.0)),
            sample([f64::NAN, 0.0, 0.0], Some(0.1)),
        ],
        &Default::default(),
        &grid(),
    )
    .unwrap_err();
    assert!(
        matches!(err, Error::InvalidMotion { frame: 1, .. }),
        "{err}"
    );
    let err = Trajectory::from_motion(
        &[],
        &AlignConfig {
            frame_rate_hz: 0.0,
            ..Default::default()
        },
        &grid(),
    )
    .unwrap_err();
    assert!(
        matches!(
            err,
            Error::InvalidConfig {
                key: "frame_rate_hz",
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn with_a_yaw_rate_the_offset_is_the_integrated_arc() {
    let cfg = AlignConfig {
        use_yaw_rate: true,
        ..Default::default()
    };
    let w = 0.5; // rad/s, turning left
    let motion: Vec<MotionSample> = (0..3)
        .map(|k| MotionSample {
            velocity_mps: [8.0, 0.5, 0.0],
            timestamp_secs: Some(0.1 * k as f64),
            yaw_rate_rps: Some(w),
        })
        .collect();
    let t = Trajectory::from_motion(&motion, &cfg, &grid()).unwrap();
    // Integrate the pose of the newest frame in the oldest by small steps.
    let (mut x, mut y, mut yaw) = (0.0f64, 0.0f64, 0.0f64);
    let n = 200_000;
    let dt = 0.2 / n as f64;
    for _ in 0..n {
        let (s, c) = (yaw + 0.5 * w * dt).sin_cos();
        x += (c * 8.0 - s * 0.5) * dt;
        y += (s * 8.0 + c * 0.5) * dt;
        yaw += w * dt;
    }
    let o = t.offsets[0];
    assert!((o.shift_m[0] - x).abs() < 1e-9, "{o:?} vs {x}");
    assert!((o.shift_m[1] - y).abs() < 1e-9, "{o:?} vs {y}");
    assert!((o.yaw_rad - 0.1).abs() < 1e-12);
    // Turning left, the path bends to +y beyond the straight line's 0.1 m.
    assert!(o.shift_m[1] > 0.1);
    // Without the option the same samples give a straight translation.
    let straight = Trajectory::from_motion(&motion, &Default::default(), &grid()).unwrap();
    assert_eq!(straight.offsets[0].yaw_rad, 0.0);
    assert!((straight.offsets[0].shift_m[1] - 0.1).abs() < 1e-12);
}

#[test]
fn source_cells_follow_the_sign_convention() {
    let g = grid();
    let t = Trajectory::from_motion(
        &[
            sample([3.2, -0.64, 0.0], Some(0.0)),
            sample([0.0; 3], Some(1.0)),
        ],
        &Default::default(),
        &g,
    )
    .unwrap();
    // Forward 10 cells, right 2 cells: the older map is read 10 rows
    // further and 2 columns to the right (lower j).
    let src = Trajectory::source_cell(&t.offsets[0], &g, 50, 60);
    assert!(
        (src[0] - 60.0).abs() < 1e-9 && (src[1] - 58.0).abs() < 1e-9,
        "{src:?}"
    );
    let same = Trajectory::source_cell(&t.offsets[1], &g, 50, 60);
    assert!((same[0] - 50.0).abs() < 1e-9 && (same[1] - 60.0).abs() < 1e-9);
}
