//! AutoPlace*: the image of a scan, every variable's gradient, and a few
//! places overfitted.

use candle::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use tdfa_peers::{AutoPlace, AutoPlaceConfig, Error, IMAGE_CHANNELS};
use tdfa_radar::{RadarPoint, RadarScan};

use crate::{
    assert_every_gradient, assert_gradients_match_differences, assert_overfits, two_windows,
};

fn build(cfg: AutoPlaceConfig) -> (VarMap, AutoPlace) {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let net = AutoPlace::new(cfg, vb).unwrap();
    (vars, net)
}

/// `tiny` on 64 x 64 cells, so that a step is quick (a 2 x 2 feature grid).
fn small() -> AutoPlaceConfig {
    AutoPlaceConfig {
        x_range_m: [0.0, 64.0],
        y_range_m: [-32.0, 32.0],
        ..AutoPlaceConfig::tiny()
    }
}

fn point(x: f32, y: f32, rcs: f32) -> RadarPoint {
    RadarPoint {
        x,
        y,
        z: 0.5,
        v_r: 0.0,
        rcs,
    }
}

#[test]
fn a_scan_becomes_an_image_of_occupancy_and_the_strongest_rcs() {
    let (_, net) = build(AutoPlaceConfig::tiny());
    assert_eq!(net.config().grid(), (72, 80));
    assert_eq!(net.config().feature_dim(), 64 * 2 * 2);
    let scan = RadarScan::from_points(
        &[
            point(10.5, 0.5, 10.0),
            point(10.9, 0.1, 40.0),
            point(71.99, -39.99, -50.0),
            point(72.0, 0.0, 0.0),
            point(-0.01, 0.0, 0.0),
            point(5.0, f32::NAN, 0.0),
        ],
        0.0,
    );
    let mut image = vec![7.0; IMAGE_CHANNELS * 72 * 80];
    let report = net.raster(&scan, &mut image).unwrap();
    assert_eq!(
        (
            report.points,
            report.kept,
            report.outside,
            report.non_finite
        ),
        (6, 3, 2, 1)
    );
    let at = |c: usize, i: usize, j: usize| image[(c * 72 + i) * 80 + j];
    // Row 10 (x in [10, 11)), column 40 (y in [0, 1)): two points, the
    // stronger RCS (40 dBsm, the top of the range) wins.
    assert_eq!((at(0, 10, 40), at(1, 10, 40)), (1.0, 1.0));
    // The far corner, its RCS clamped to the bottom of the range.
    assert_eq!((at(0, 71, 0), at(1, 71, 0)), (1.0, 0.0));
    assert_eq!(image.iter().filter(|&&v| v != 0.0).count(), 3);
    // A buffer of another size is refused.
    assert!(matches!(
        net.raster(&scan, &mut image[1..]),
        Err(Error::Mismatch(_))
    ));
}

#[test]
fn every_trainable_variable_gets_a_gradient() {
    let (vars, net) = build(small());
    let windows = two_windows();
    let refs: Vec<&[RadarScan]> = windows.iter().map(Vec::as_slice).collect();
    let (d, reports) = net.describe(&refs).unwrap();
    assert_eq!(d.dims(), &[2, 256]);
    assert_eq!(reports.len(), 6);
    // 8 convolutions with a bias each, and the LSTM's two weights and biases.
    assert_every_gradient(&vars, &d, 20);
}

#[test]
fn the_gradients_are_the_finite_differences() {
    let (vars, net) = build(small());
    let windows = two_windows();
    let refs: Vec<&[RadarScan]> = windows.iter().map(Vec::as_slice).collect();
    assert_gradients_match_differences(&vars, &|| net.describe(&refs).unwrap().0);
}

#[test]
fn twenty_adam_steps_tell_a_handful_of_places_apart() {
    let (vars, net) = build(small());
    assert_overfits(&vars, |w| net.describe(w).unwrap().0, 20, 1e-3);
}

#[test]
fn bad_configs_and_windows_are_typed_errors() {
    let vb = |vars: &VarMap| VarBuilder::from_varmap(vars, DType::F32, &Device::Cpu);
    let vars = VarMap::new();
    let tiny_image = AutoPlaceConfig {
        x_range_m: [0.0, 20.0],
        ..AutoPlaceConfig::tiny()
    };
    let err = AutoPlace::new(tiny_image, vb(&vars)).unwrap_err();
    assert!(err.to_string().contains("under 32 cells"), "{err}");
    let fractional = AutoPlaceConfig {
        cell_m: 0.7,
        ..AutoPlaceConfig::tiny()
    };
    let err = AutoPlace::new(fractional, vb(&vars)).unwrap_err();
    assert!(err.to_string().contains("x_range_m"), "{err}");
    let (_, net) = build(small());
    let short = vec![RadarScan::empty(0.0); 2];
    let err = net.describe(&[&short]).unwrap_err();
    assert!(err.to_string().contains("the model takes 3"), "{err}");
}
