//! SeqOT*: the range image of a scan, every variable's gradient, a few
//! places overfitted, the streaming path.

use candle::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use tdfa_peers::{Peer, PeerConfig, RANGE_CHANNELS, SeqOt, SeqOtConfig};
use tdfa_radar::{RadarPoint, RadarScan};

use crate::{
    assert_every_gradient, assert_gradients_match_differences, assert_overfits, max_abs,
    two_windows,
};

fn build(cfg: SeqOtConfig) -> (VarMap, SeqOt) {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    (vars, SeqOt::new(cfg, vb).unwrap())
}

fn point(x: f32, y: f32, z: f32, rcs: f32) -> RadarPoint {
    RadarPoint {
        x,
        y,
        z,
        v_r: 0.0,
        rcs,
    }
}

fn windows_describe(net: &SeqOt, windows: &[&[RadarScan]]) -> Tensor {
    let scans: Vec<&RadarScan> = (0..3)
        .flat_map(|f| windows.iter().map(move |w| &w[f]))
        .collect();
    let (images, _) = net.images(&scans).unwrap();
    net.describe_images(&images, windows.len()).unwrap()
}

#[test]
fn a_scan_becomes_a_range_image_of_the_nearest_return() {
    let (_, net) = build(SeqOtConfig::tiny());
    let (rows, cols) = (16, 112);
    let scan = RadarScan::from_points(
        &[
            // Just right of ahead and just under the horizon: column 56,
            // row 8; the nearer of two returns in the pixel wins, with its
            // RCS.
            point(50.0, -0.1, -0.1, 40.0),
            point(20.0, -0.05, -0.05, -20.0),
            // 49.5 degrees left, 9.5 up: column 6, row 2.
            point(
                10.0 * 49.5f32.to_radians().cos(),
                10.0 * 49.5f32.to_radians().sin(),
                10.0 * 9.5f32.to_radians().tan(),
                10.0,
            ),
            point(-5.0, 0.0, 0.0, 0.0),
            point(150.0, 0.0, 0.0, 0.0),
            point(f32::INFINITY, 0.0, 0.0, 0.0),
        ],
        0.0,
    );
    let mut image = vec![9.0; RANGE_CHANNELS * rows * cols];
    let r = net.range_image(&scan, &mut image).unwrap();
    assert_eq!((r.points, r.kept, r.outside, r.non_finite), (6, 3, 2, 1));
    let at = |c: usize, i: usize, j: usize| image[(c * rows + i) * cols + j];
    assert!((at(0, 8, 56) - 0.8).abs() < 1e-4, "{}", at(0, 8, 56));
    assert_eq!(at(1, 8, 56), 0.0);
    let near = 1.0 - (100.0f32 + (10.0 * 9.5f32.to_radians().tan()).powi(2)).sqrt() / 100.0;
    assert!((at(0, 2, 6) - near).abs() < 1e-4, "{}", at(0, 2, 6));
    assert!((at(1, 2, 6) - 0.5).abs() < 1e-6);
    assert_eq!(image.iter().filter(|&&v| v != 0.0).count(), 3);
    assert!(net.range_image(&scan, &mut image[1..]).is_err());
}

#[test]
fn every_trainable_variable_gets_a_gradient() {
    // Four convolutions (weight, bias), two transformer layers of 12, the
    // head's two layers and GeM's exponent; with `positional`, the two
    // embeddings.
    for (positional, expected) in [(false, 8 + 24 + 5), (true, 8 + 24 + 5 + 2)] {
        let (vars, net) = build(SeqOtConfig {
            positional,
            ..SeqOtConfig::tiny()
        });
        let windows = two_windows();
        let refs: Vec<&[RadarScan]> = windows.iter().map(Vec::as_slice).collect();
        let d = windows_describe(&net, &refs);
        assert_eq!(d.dims(), &[2, 256]);
        assert_every_gradient(&vars, &d, expected);
    }
}

#[test]
fn the_gradients_are_the_finite_differences() {
    let (vars, net) = build(SeqOtConfig::tiny());
    let windows = two_windows();
    let refs: Vec<&[RadarScan]> = windows.iter().map(Vec::as_slice).collect();
    assert_gradients_match_differences(&vars, &|| windows_describe(&net, &refs));
}

#[test]
fn sixty_adam_steps_tell_a_handful_of_places_apart() {
    let (vars, net) = build(SeqOtConfig::tiny());
    assert_overfits(&vars, |w| windows_describe(&net, w), 60, 1e-3);
}

#[test]
fn streaming_each_scan_s_columns_gives_the_batch_s_descriptor() {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let peer = Peer::new(&PeerConfig::preset("seqot", "tiny").unwrap(), vb).unwrap();
    let windows = two_windows();
    let scans: Vec<&RadarScan> = (0..3)
        .flat_map(|f| windows.iter().map(move |w| &w[f]))
        .collect();
    let batch = peer.describe_scans(&scans, 2).unwrap();
    let frames: Vec<Tensor> = windows[1].iter().map(|s| peer.encode(s).unwrap()).collect();
    let streamed = peer.describe_features(&frames).unwrap();
    let diff = max_abs(&(batch.narrow(0, 1, 1).unwrap() - streamed).unwrap());
    assert!(diff < 1e-5, "{diff}");
}

#[test]
fn bad_configs_and_windows_are_typed_errors() {
    let vars = VarMap::new();
    let vb = || VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    for cfg in [
        SeqOtConfig {
            heads: 3,
            ..SeqOtConfig::tiny()
        },
        SeqOtConfig {
            azimuth_bins: 0,
            ..SeqOtConfig::tiny()
        },
        SeqOtConfig {
            max_range_m: f32::NAN,
            ..SeqOtConfig::tiny()
        },
    ] {
        assert!(SeqOt::new(cfg, vb()).is_err());
    }
    let (_, net) = build(SeqOtConfig::tiny());
    let (images, _) = net.images(&[&RadarScan::empty(0.0); 2]).unwrap();
    let err = net.describe_images(&images, 1).unwrap_err();
    assert!(err.to_string().contains("2 images for 1 windows"), "{err}");
}
