//! Pillarization: cells, decoration, overflow, limits, counts.

use tdfa_bev::{BevConfig, Error, POINT_FEATURES, Pillarizer};

use crate::{assert_close, pt, scan};

fn tiny() -> Pillarizer {
    Pillarizer::new(BevConfig::tiny()).unwrap()
}

#[test]
fn presets_have_the_design_grids() {
    assert_eq!(BevConfig::paper().grid(), (216, 248));
    assert_eq!(BevConfig::tiny().grid(), (108, 124));
    assert_eq!(BevConfig::preset("tiny"), Some(BevConfig::tiny()));
    assert_eq!(BevConfig::preset("huge"), None);
}

#[test]
fn a_hand_placed_point_lands_in_its_cell_with_its_decoration() {
    let p = tiny();
    // x = 10.0: 10 / 0.64 = 15.6 -> row 15 (centre 9.92);
    // y = 1.0: (1 + 39.68) / 0.64 = 63.6 -> column 63 (centre 0.96).
    let batch = p
        .pillarize(&scan(&[pt(10.0, 1.0, 0.5, -3.0, 5.0)]))
        .unwrap();
    assert_eq!(batch.len(), 1);
    assert_eq!(batch.cells, vec![15 * 124 + 63]);
    assert_eq!(batch.cell_of(0), Some((0, 15, 63)));
    assert_eq!(batch.counts, vec![1]);
    assert_close(
        batch.point_features(0, 0).unwrap(),
        &[10.0, 1.0, 0.5, -3.0, 5.0, 0.0, 0.0, 0.0, 0.08, 0.04],
        1e-5,
        "decoration",
    );
    // The rest of the pillar is zero padding, masked out.
    assert!(
        batch
            .point_features(0, 1)
            .unwrap()
            .iter()
            .all(|&v| v == 0.0)
    );
    assert_eq!(batch.mask[0], 1.0);
    assert!(batch.mask[1..32].iter().all(|&m| m == 0.0));
    assert_eq!(batch.features.len(), 32 * POINT_FEATURES);
}

#[test]
fn two_points_of_one_pillar_share_its_mean() {
    let p = tiny();
    let batch = p
        .pillarize(&scan(&[
            pt(10.0, 1.0, 0.5, -3.0, 5.0),
            pt(10.2, 0.8, 1.5, 1.0, 7.0),
        ]))
        .unwrap();
    assert_eq!(batch.len(), 1);
    assert_eq!(batch.counts, vec![2]);
    // Mean (10.1, 0.9, 1.0); the stronger point (rcs 7) comes first.
    assert_close(
        batch.point_features(0, 0).unwrap(),
        &[10.2, 0.8, 1.5, 1.0, 7.0, 0.1, -0.1, 0.5, 0.28, -0.16],
        1e-5,
        "first",
    );
    assert_close(
        batch.point_features(0, 1).unwrap(),
        &[10.0, 1.0, 0.5, -3.0, 5.0, -0.1, 0.1, -0.5, 0.08, 0.04],
        1e-5,
        "second",
    );
}

#[test]
fn cells_follow_the_design_index_convention() {
    // Row i along x, column j along y, y increasing with j.
    let p = tiny();
    let b = p
        .pillarize(&scan(&[
            pt(0.1, -39.6, 0.0, 0.0, 0.0),
            pt(69.0, 39.6, 0.0, 0.0, 0.0),
        ]))
        .unwrap();
    assert_eq!(b.cell_of(0), Some((0, 0, 0)));
    assert_eq!(b.cell_of(1), Some((0, 107, 123)));
    assert_eq!(p.cell(0.0, 0.0, 0.0), Some((0, 62)));
    assert_eq!(p.cell(0.64, -0.01, 0.0), Some((1, 61)));
}

#[test]
fn an_overflowing_pillar_keeps_its_strongest_points_whatever_their_order() {
    let p = tiny();
    // 40 points in one pillar with distinct RCS, in a scrambled order.
    let points: Vec<_> = (0..40)
        .map(|k| {
            let r = ((k * 17) % 40) as f32;
            pt(20.1 + 0.01 * (k % 7) as f32, 0.1, 0.2, 0.0, r)
        })
        .collect();
    let a = p.pillarize(&scan(&points)).unwrap();
    assert_eq!(a.len(), 1);
    assert_eq!(a.counts, vec![32]);
    let r = a.reports[0];
    assert_eq!((r.points, r.kept, r.pillar_overflow), (40, 32, 8));
    let kept_rcs: Vec<f32> = (0..32)
        .map(|k| a.point_features(0, k).unwrap()[4])
        .collect();
    let want: Vec<f32> = (8..40).rev().map(|v| v as f32).collect();
    assert_eq!(kept_rcs, want, "the 32 strongest, strongest first");
    // Same points in another order: the same pillar, bit for bit.
    let mut reversed = points.clone();
    reversed.reverse();
    let b = p.pillarize(&scan(&reversed)).unwrap();
    assert_eq!(a.features, b.features);
    assert_eq!(a.cells, b.cells);
}

#[test]
fn out_of_range_and_non_finite_points_are_counted() {
    let p = tiny();
    let b = p
        .pillarize(&scan(&[
            pt(0.0, 0.0, 0.0, 0.0, 0.0),    // on the lower edges: kept
            pt(-0.01, 0.0, 0.0, 0.0, 0.0),  // behind
            pt(69.12, 0.0, 0.0, 0.0, 0.0),  // on the upper edge: out
            pt(10.0, 39.7, 0.0, 0.0, 0.0),  // left of the range
            pt(10.0, -39.7, 0.0, 0.0, 0.0), // right of the range
            pt(10.0, 0.0, -3.01, 0.0, 0.0), // below
            pt(10.0, 0.0, 10.0, 0.0, 0.0),  // above
            pt(f32::NAN, 0.0, 0.0, 0.0, 0.0),
            pt(10.0, 0.0, 0.0, f32::INFINITY, 0.0),
            pt(10.0, 0.0, 0.0, 0.0, f32::NAN),
        ]))
        .unwrap();
    let r = b.reports[0];
    assert_eq!(r.points, 10);
    assert_eq!(r.kept, 1);
    assert_eq!(r.out_of_range, 6);
    assert_eq!(r.non_finite, 3);
    assert_eq!(r.dropped(), 9);
    assert_eq!(b.len(), 1);
}

#[test]
fn the_pillar_limit_keeps_the_fullest_pillars() {
    let cfg = BevConfig {
        max_pillars: 2,
        ..BevConfig::tiny()
    };
    let p = Pillarizer::new(cfg).unwrap();
    let mut points = Vec::new();
    // Pillars at x = 5 (3 points), 15 (1 point), 25 (2 points).
    for (x, n) in [(5.0, 3), (15.0, 1), (25.0, 2)] {
        for k in 0..n {
            points.push(pt(x, 0.1, 0.01 * k as f32, 0.0, k as f32));
        }
    }
    let b = p.pillarize(&scan(&points)).unwrap();
    let r = b.reports[0];
    assert_eq!(
        (r.pillars, r.pillars_dropped, r.pillar_limit, r.kept),
        (2, 1, 1, 5)
    );
    let rows: Vec<usize> = (0..b.len()).map(|k| b.cell_of(k).unwrap().1).collect();
    assert_eq!(rows, vec![7, 39], "x = 5 and x = 25, in cell order");
}

#[test]
fn a_batch_offsets_each_scan_by_one_grid() {
    let p = tiny();
    let a = scan(&[pt(10.0, 1.0, 0.5, -3.0, 5.0)]);
    let empty = scan(&[]);
    let c = scan(&[pt(10.0, 1.0, 0.5, -3.0, 5.0), pt(30.0, -5.0, 0.0, 1.0, 2.0)]);
    let b = p.pillarize_batch(&[a, empty, c]).unwrap();
    assert_eq!(b.batch_size(), 3);
    assert_eq!(b.len(), 3);
    assert_eq!(b.cell_of(0).unwrap().0, 0);
    assert_eq!(b.cell_of(1).unwrap().0, 2);
    assert_eq!(b.cell_of(1).unwrap().1, 15);
    assert_eq!(b.cell_of(2).unwrap().0, 2);
    assert_eq!(b.reports[1].points, 0);
    assert_eq!(b.points(), 3);
}

#[test]
fn bad_configs_are_errors_that_name_the_key() {
    let bad = |cfg: BevConfig| match Pillarizer::new(cfg) {
        Err(Error::InvalidConfig { key, .. }) => key,
        other => panic!("expected InvalidConfig, got {other:?}"),
    };
    assert_eq!(
        bad(BevConfig {
            pillar_size_m: [0.5, 0.32],
            ..BevConfig::paper()
        }),
        "pillar_size_m"
    );
    assert_eq!(
        bad(BevConfig {
            x_range_m: [1.0, 1.0],
            ..BevConfig::paper()
        }),
        "x_range_m"
    );
    assert_eq!(
        bad(BevConfig {
            max_points_per_pillar: 0,
            ..BevConfig::paper()
        }),
        "max_points_per_pillar"
    );
    assert_eq!(
        bad(BevConfig {
            bn_momentum: 1.5,
            ..BevConfig::paper()
        }),
        "bn_momentum"
    );
    assert_eq!(
        bad(BevConfig {
            channels: 0,
            ..BevConfig::paper()
        }),
        "channels"
    );
}

#[test]
fn a_toml_config_with_an_unknown_key_is_refused() {
    let good = toml::to_string(&BevConfig::tiny()).unwrap();
    let back: BevConfig = toml::from_str(&good).unwrap();
    assert_eq!(back, BevConfig::tiny());
    let bad = format!("{good}\npilar_size = 3\n");
    let err = toml::from_str::<BevConfig>(&bad).unwrap_err().to_string();
    assert!(err.contains("pilar_size"), "{err}");
}
