//! The alignment check against the poses of a small simulated world: the
//! trajectory-guided alignment puts the newest frame's static points where
//! the poses put them in the window's oldest frame, to within a fraction of
//! a cell away from turns; unaligned they lie metres off.

#![allow(clippy::unwrap_used)]

use tdfa::alignment::alignment_check;
use tdfa::candle::{DType, Device};
use tdfa::candle_nn::VarMap;
use tdfa::data::Sequence;
use tdfa::{ModelConfig, TdfaNet, seeded_var_builder};

fn first_sequence() -> Sequence {
    let mut seqs = tdfa::simulate_sequences(&tdfa::sim::SimConfig::tiny()).unwrap();
    seqs.swap_remove(0)
}

fn net(cfg: ModelConfig) -> TdfaNet {
    let vars = VarMap::new();
    TdfaNet::new(cfg, seeded_var_builder(&vars, 0, DType::F32, &Device::Cpu)).unwrap()
}

#[test]
fn the_alignment_lines_the_oldest_frame_up_to_a_fraction_of_a_cell() {
    let seq = first_sequence();
    let check = alignment_check(&net(ModelConfig::tiny()), &seq, 0, 0).unwrap();
    let cell = check.cell_m[0];
    assert_eq!(check.lag, 2);
    let all = check.all;
    assert!(all.aligned.windows > 100, "{check:?}");
    assert_eq!(all.aligned.windows + check.skipped, seq.scans.len() - 2);
    // Driving at several m/s, two scans back the points lie over a cell off.
    assert!(all.unaligned.median_m > cell, "{check:?}");
    // Aligned, under half a cell at the median (a third of this curvy
    // town's windows turn): the RANSAC velocity is close to the truth.
    assert!(all.aligned.median_m < 0.5 * cell, "{check:?}");
    assert!(
        all.aligned.median_m < 0.2 * all.unaligned.median_m,
        "{check:?}"
    );
    // The true translation is the floor of a translation-only warp: the
    // estimated one comes close to it.
    assert!(
        all.aligned.median_m < all.true_translation.median_m + 0.1 * cell,
        "{check:?}"
    );
    // The turning windows are a subset, where a translation cannot line
    // the frames up as well.
    assert!(check.turning.aligned.windows < all.aligned.windows);
    if check.turning.aligned.windows > 0 {
        assert!(
            check.turning.true_translation.median_m > all.true_translation.median_m,
            "{check:?}"
        );
    }
}

#[test]
fn a_wrong_velocity_shows_as_residual() {
    // Poses shifted along the path by a constant ratio are a world where
    // the estimated speed is a fifth too low: the aligned residual grows
    // to about a fifth of the unaligned one.
    let mut seq = first_sequence();
    let origin = seq.poses[0].position;
    for p in &mut seq.poses {
        for (x, o) in p.position.iter_mut().zip(origin).take(2) {
            *x = o + (*x - o) * 1.25;
        }
    }
    let check = alignment_check(&net(ModelConfig::tiny()), &seq, 0, 0).unwrap();
    let all = check.all;
    let ratio = all.aligned.median_m / all.unaligned.median_m;
    assert!((0.12..0.3).contains(&ratio), "{ratio}: {check:?}");
}

#[test]
fn the_check_places_points_by_the_shift_the_warp_applies() {
    // With whole cells the warp moves by the rounded shift, and the
    // check measures that: each window's point lands at most half a
    // cell's diagonal further off than the exact shift would put it.
    let seq = first_sequence();
    let exact = alignment_check(&net(ModelConfig::tiny()), &seq, 0, 0).unwrap();
    let mut cfg = ModelConfig::tiny();
    cfg.align.whole_cells = true;
    let whole = alignment_check(&net(cfg), &seq, 0, 0).unwrap();
    let (a, b) = (exact.all.aligned, whole.all.aligned);
    assert_eq!(a.windows, b.windows);
    assert_ne!(a.median_m, b.median_m, "{exact:?} {whole:?}");
    let half_diagonal = 0.5 * exact.cell_m[0].hypot(exact.cell_m[1]);
    assert!(
        b.median_m <= a.median_m + half_diagonal,
        "{exact:?} {whole:?}"
    );
    // The other placements do not depend on the warp.
    assert_eq!(exact.all.unaligned, whole.all.unaligned);
    assert_eq!(exact.all.true_translation, whole.all.true_translation);
}

#[test]
fn a_one_frame_model_or_missing_poses_are_errors() {
    let seq = first_sequence();
    let cfg = ModelConfig {
        frames: 1,
        ..ModelConfig::tiny()
    };
    let err = alignment_check(&net(cfg), &seq, 0, 0).unwrap_err();
    assert!(err.to_string().contains("no older frame"), "{err}");
    let mut short = seq.clone();
    short.poses.truncate(5);
    let err = alignment_check(&net(ModelConfig::tiny()), &short, 0, 0).unwrap_err();
    assert!(err.to_string().contains("5 poses for"), "{err}");
}
