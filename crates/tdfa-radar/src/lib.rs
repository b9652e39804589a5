//! 4D radar scans, ego-velocity estimation and dynamic point removal: the
//! first stage of TDFANet (paper Sec. III-A.1, eq. 1-3), usable on its own in
//! a radar odometry stack. No tensor library is involved.
//!
//! - [`RadarScan`]: a scan as a struct of arrays (x, y, z, range rate, RCS),
//!   with a timestamp and an optional sensor name; [`RadarScan::sanitize`]
//!   drops unusable points and counts them.
//! - [`EgoVelocityEstimator`]: RANSAC over 3-point minimal sets, a
//!   least-squares refit with faer, a covariance and a condition number;
//!   planar fallback when the elevation spread is too small; typed errors
//!   when there is no consensus. [`EgoVelocityEstimator::estimate_batch`]
//!   runs many scans with rayon, equal to the sequential calls.
//! - [`DynamicSplit`] and [`remove_dynamic_points`]: static and dynamic points
//!   by the estimate.
//! - [`EgoVelocityFilter`] and [`smooth_ego_velocities`]: the ego-velocity
//!   over a sequence of scans, a Kalman filter online and a
//!   Rauch-Tung-Striebel smoother offline, with gating and restarts counted.
//! - [`RigidTransform`], [`body_velocity_from_radar`]: the radar's velocity in
//!   the body frame, with the lever arm of a yaw rate.
//! - [`synthetic`]: scans with a known ego-velocity, for tests and benchmarks;
//!   [`random`]: the seeded draws that every tdfa crate uses.
//!
//! Frames: x forward, y left, z up (metres). `v_r` is the range rate,
//! positive moving away; a static point at unit direction `u` seen by a
//! radar moving with `v_e` has `v_r = -u . v_e`.
//!
//! ```
//! use tdfa_radar::synthetic::{SyntheticScanConfig, synthetic_scan};
//! use tdfa_radar::{EgoVelocityEstimator, remove_dynamic_points, scan_rng};
//!
//! let truth = synthetic_scan(&SyntheticScanConfig::default(), &mut scan_rng(1, 0));
//! let estimator = EgoVelocityEstimator::new(Default::default())?;
//! let dpr = remove_dynamic_points(&truth.scan, &estimator, &mut scan_rng(2, 0))?;
//! let v = dpr.ego_velocity.velocity;
//! assert!((v[0] - truth.ego_velocity[0]).abs() < 0.05);
//! assert!(dpr.static_scan.len() < truth.scan.len());
//! # Ok::<(), tdfa_radar::Error>(())
//! ```

mod dpr;
mod ego;
mod error;
mod frame;
mod linalg;
pub mod random;
mod scan;
pub mod synthetic;
mod track;

pub use dpr::{Dpr, DynamicSplit, remove_dynamic_points};
pub use ego::{
    AngleNoise, EgoVelocity, EgoVelocityConfig, EgoVelocityEstimator, Observability, RefitMethod,
    SnrScaling,
};
pub use error::{Error, Result};
pub use frame::{BodyVelocity, RigidTransform, body_velocity_from_radar, radar_velocity_from_body};
pub use random::scan_rng;
pub use scan::{MIN_RANGE_M, PointDefect, PointLabel, RadarPoint, RadarScan, SanitizeReport};
pub use track::{
    EgoVelocityFilter, SmoothedTrack, StartReason, TrackConfig, TrackCounts, TrackEvent,
    TrackedVelocity, smooth_ego_velocities,
};

/// The generator type every seeded function takes.
pub use rand_chacha::ChaCha8Rng;

/// The README's Rust examples, compiled as doctests so that they stay true.
#[cfg(doctest)]
#[doc = include_str!("../../../README.md")]
pub struct ReadmeDoctests;
