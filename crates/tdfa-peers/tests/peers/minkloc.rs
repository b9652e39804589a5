//! MinkLoc3D: the voxels of a scan, every variable's gradient, a few
//! places overfitted, the window's newest scan as its place.

use candle::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use tdfa_peers::{MinkLoc3d, MinkLoc3dConfig, Peer, PeerConfig};
use tdfa_radar::{RadarPoint, RadarScan};

use crate::{assert_every_gradient, assert_overfits, max_abs, two_windows};

fn build(cfg: MinkLoc3dConfig) -> (VarMap, MinkLoc3d) {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    (vars, MinkLoc3d::new(cfg, vb).unwrap())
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

#[test]
fn a_scan_becomes_voxels_of_occupancy_and_the_strongest_rcs() {
    let (_, net) = build(MinkLoc3dConfig::tiny());
    let scan = RadarScan::from_points(
        &[
            point(10.1, 0.2, 0.1, 10.0),
            point(10.4, 0.4, 0.4, 40.0),
            point(71.9, -39.9, -2.9, -50.0),
            point(72.0, 0.0, 0.0, 0.0),
            point(5.0, 0.0, 11.0, 0.0),
            point(5.0, f32::NAN, 0.0, 0.0),
        ],
        0.0,
    );
    let empty = RadarScan::empty(0.1);
    let (coords, features, reports) = net.voxelise(&[&scan, &empty]);
    let r = reports[0];
    assert_eq!((r.points, r.kept, r.outside, r.non_finite), (6, 3, 2, 1));
    // Two points share the voxel (20, 80, 6): the stronger RCS (the top
    // of the range) wins; the corner's RCS is clamped to 0. The empty scan
    // gets one empty voxel.
    assert_eq!(
        coords.coords(),
        [[0, 20, 80, 6], [0, 143, 0, 0], [1, 0, 0, 0]]
    );
    assert_eq!(features, vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
    assert_eq!(reports[1].kept, 0);
    let (d, _) = net.describe_scans(&[&scan, &empty]).unwrap();
    assert_eq!(d.dims(), &[2, 256]);
}

#[test]
fn every_trainable_variable_gets_a_gradient() {
    let (vars, net) = build(MinkLoc3dConfig::tiny());
    let windows = two_windows();
    let newest: Vec<&RadarScan> = windows.iter().map(|w| &w[2]).collect();
    let (d, _) = net.describe_scans(&newest).unwrap();
    // conv0, three downsamples and three blocks of two convolutions (a
    // weight and a bias each), the first block's shortcut, two laterals,
    // the transposed convolution, GeM's exponent.
    assert_every_gradient(&vars, &d, 2 + 6 + 12 + 2 + 4 + 2 + 1);
}

#[test]
fn forty_adam_steps_tell_a_handful_of_places_apart() {
    let (vars, net) = build(MinkLoc3dConfig::tiny());
    assert_overfits(
        &vars,
        |w| {
            let newest: Vec<&RadarScan> = w.iter().map(|w| &w[w.len() - 1]).collect();
            net.describe_scans(&newest).unwrap().0
        },
        40,
        1e-3,
    );
}

#[test]
fn a_window_s_descriptor_is_its_newest_scan_s() {
    let vars = VarMap::new();
    let vb = VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    let cfg = PeerConfig::preset("minkloc3d", "tiny").unwrap();
    let peer = Peer::new(&cfg, vb).unwrap();
    let windows = two_windows();
    // Frame-major, as the facade gives them.
    let scans: Vec<&RadarScan> = (0..3)
        .flat_map(|f| windows.iter().map(move |w| &w[f]))
        .collect();
    let batch = peer.describe_scans(&scans, 2).unwrap();
    let one: Vec<Tensor> = windows
        .iter()
        .map(|w| peer.encode(&w[2]).unwrap())
        .collect();
    let streamed = peer
        .describe_features(&[
            one[0].clone(),
            one[0].clone(),
            Tensor::cat(&one, 0).unwrap(),
        ])
        .unwrap();
    let diff = max_abs(&(batch - streamed).unwrap());
    assert!(diff < 1e-5, "{diff}");
}

#[test]
fn bad_configs_are_typed_errors() {
    let vars = VarMap::new();
    let vb = || VarBuilder::from_varmap(&vars, DType::F32, &Device::Cpu);
    for cfg in [
        MinkLoc3dConfig {
            conv0_kernel: 4,
            ..MinkLoc3dConfig::tiny()
        },
        MinkLoc3dConfig {
            planes: vec![16],
            ..MinkLoc3dConfig::tiny()
        },
        MinkLoc3dConfig {
            voxel_m: 0.0,
            ..MinkLoc3dConfig::tiny()
        },
        MinkLoc3dConfig {
            voxel_m: 1e-6,
            ..MinkLoc3dConfig::tiny()
        },
    ] {
        assert!(MinkLoc3d::new(cfg, vb()).is_err());
    }
    let (_, net) = build(MinkLoc3dConfig::tiny());
    assert!(net.describe_scans(&[]).is_err());
}
