//! The ego-velocity over a sequence of scans: a Kalman filter (online) and a
//! Rauch-Tung-Striebel smoother (offline) over the per-scan estimates.
//!
//! One scan determines the velocity only as well as its points' geometry
//! allows: the vertical component of a street scene rests on a few degrees
//! of elevation, the lateral one of a highway scene on a few degrees of
//! azimuth. Consecutive scans 50-100 ms apart see almost the same velocity,
//! so fusing them adds information that no single scan holds. The model is
//! a velocity driven by white, piecewise-constant acceleration whose
//! standard deviation is given per axis of the body frame: a road vehicle
//! speeds up and brakes much harder than it moves sideways or vertically.
//! Each scan's [`EgoVelocity::covariance`] is its measurement noise; a
//! [`Observability::Planar`] estimate updates only its plane.
//!
//! Nothing is dropped silently: an estimate outside the gate is not fused
//! and is reported ([`TrackEvent::Rejected`]); after a run of them, or after
//! a gap in time, the track restarts from the next estimate
//! ([`TrackEvent::Started`] with its [`StartReason`]); a scan without an
//! estimate is predicted across ([`TrackEvent::Predicted`]).
//! [`TrackCounts`] sums the events.

use crate::ego::{EgoVelocity, Observability};
use crate::error::{Error, Result, bad_config};
use crate::frame::RigidTransform;
use crate::linalg::{
    M3, V3, add3, cross3, dot3, inverse_small, mat_mul3, mat_vec3, sub3, symmetric, transpose3,
};

/// The filter's model and its guards.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackConfig {
    /// Standard deviation of the acceleration (m/s^2) along the body's x
    /// (forward), y (left) and z (up), held constant between two scans:
    /// the velocity's variance grows by `(std * dt)^2` a step. The default
    /// `[3, 1, 0.3]` is a road vehicle: hard braking is 3-4 m/s^2, the
    /// lateral velocity at a radar some metres from the rear axle changes
    /// with the yaw rate, the vertical one with the road's grade.
    pub accel_std_mps2: [f64; 3],
    /// Where the radar sits on the body; only its rotation is used, to take
    /// [`Self::accel_std_mps2`] into the radar frame. Identity (a radar
    /// looking forward) by default.
    pub body_from_radar: RigidTransform,
    /// Gate on the innovation's squared Mahalanobis distance: beyond it an
    /// estimate is not fused. The default 16.27 is the 99.9 % quantile of
    /// chi-square with 3 degrees of freedom (99.97 % for a planar
    /// estimate's 2).
    pub gate_chi2: f64,
    /// After this many estimates in a row outside the gate, the track
    /// restarts from the next one: the velocity changed more than the model
    /// allows (a collision, a wrong extrinsic, a long run of bad scans).
    pub restart_after_rejections: usize,
    /// A track that has fused no estimate for longer than this (seconds),
    /// whether the scans in between had none or were rejected, ends; the
    /// next estimate starts a new one.
    pub max_gap_secs: f64,
    /// Prior standard deviation (m/s) of a component that the first
    /// estimate of a track does not observe (vz of a planar radar).
    pub initial_std_mps: f64,
    /// Added in quadrature to each estimate's standard deviation (m/s):
    /// a floor under covariances from scans with few, well-fitting points.
    pub measurement_floor_mps: f64,
}

impl Default for TrackConfig {
    fn default() -> Self {
        Self {
            accel_std_mps2: [3.0, 1.0, 0.3],
            body_from_radar: RigidTransform::IDENTITY,
            gate_chi2: 16.27,
            restart_after_rejections: 3,
            max_gap_secs: 1.0,
            initial_std_mps: 10.0,
            measurement_floor_mps: 0.005,
        }
    }
}

impl TrackConfig {
    /// Checks every value's range.
    pub fn validate(&self) -> Result<()> {
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !self.accel_std_mps2.iter().all(|&v| positive(v)) {
            return bad_config("accel_std_mps2", "each must be finite and positive");
        }
        if !positive(self.gate_chi2) {
            return bad_config("gate_chi2", "must be finite and positive");
        }
        if self.restart_after_rejections == 0 {
            return bad_config("restart_after_rejections", "must be at least 1");
        }
        if !positive(self.max_gap_secs) {
            return bad_config("max_gap_secs", "must be finite and positive");
        }
        if !positive(self.initial_std_mps) {
            return bad_config("initial_std_mps", "must be finite and positive");
        }
        if !(self.measurement_floor_mps.is_finite() && self.measurement_floor_mps >= 0.0) {
            return bad_config("measurement_floor_mps", "must be finite and not negative");
        }
        // The rotation was checked when the transform was built; a
        // hand-written one is checked here.
        RigidTransform::new(
            self.body_from_radar.rotation,
            self.body_from_radar.translation,
        )
        .map(|_| ())
        .map_err(|e| Error::InvalidConfig {
            key: "body_from_radar",
            reason: e.to_string(),
        })
    }

    /// The velocity's process covariance over `dt` seconds, in the radar
    /// frame: `R^T diag(std^2) R dt^2`.
    fn process_noise(&self, dt: f64) -> M3 {
        let r = &self.body_from_radar.rotation;
        let mut d = [[0.0; 3]; 3];
        for (k, row) in d.iter_mut().enumerate() {
            row[k] = (self.accel_std_mps2[k] * dt).powi(2);
        }
        mat_mul3(&mat_mul3(&transpose3(r), &d), r)
    }
}

/// Why a track (re)started.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StartReason {
    /// The first estimate of the sequence.
    First,
    /// The previous track ended at a gap of this many seconds.
    Gap {
        /// Seconds since the previous track's last fused estimate.
        secs: f64,
    },
    /// The previous track had this many estimates in a row outside the gate.
    Rejections {
        /// Estimates rejected in a row.
        count: usize,
    },
}

/// What one step did with its scan's estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum TrackEvent {
    /// A track started from this estimate alone.
    Started(StartReason),
    /// The estimate was fused; `chi2` is its innovation's squared
    /// Mahalanobis distance.
    Fused {
        /// Squared Mahalanobis distance of the innovation.
        chi2: f64,
    },
    /// The estimate was outside the gate and not used: the output is the
    /// prediction.
    Rejected {
        /// Squared Mahalanobis distance of the innovation.
        chi2: f64,
    },
    /// The scan had no estimate: the output is the prediction.
    Predicted,
}

/// The tracked velocity at one scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackedVelocity {
    /// The scan's time (seconds).
    pub timestamp_secs: f64,
    /// The radar's velocity in its own frame (m/s).
    pub velocity: [f64; 3],
    /// Its covariance (m^2/s^2). A component that no estimate of the track
    /// observed (vz of a planar radar) stays at the prior's zero with a
    /// variance of [`TrackConfig::initial_std_mps`] squared and growing.
    pub covariance: [[f64; 3]; 3],
    /// What the step did with the scan's estimate.
    pub event: TrackEvent,
}

/// How many steps of each kind a filter or a smoother has seen.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TrackCounts {
    /// Estimates fused into a running track.
    pub fused: usize,
    /// Tracks started (the first included).
    pub started: usize,
    /// Estimates outside the gate, not used.
    pub rejected: usize,
    /// Scans without an estimate, predicted across.
    pub predicted: usize,
    /// Scans without an estimate and without a track to predict from
    /// (before the first estimate, or after a gap): no output.
    pub untracked: usize,
}

/// A running track's state.
#[derive(Debug, Clone, Copy)]
struct State {
    t: f64,
    /// The time of the last estimate fused (or started from).
    measured_t: f64,
    x: V3,
    p: M3,
    rejections: usize,
}

/// An online ego-velocity filter: feed it each scan's estimate in time
/// order.
///
/// ```
/// use tdfa_radar::synthetic::{SyntheticScanConfig, synthetic_scan};
/// use tdfa_radar::{EgoVelocityEstimator, EgoVelocityFilter, scan_rng};
///
/// let estimator = EgoVelocityEstimator::new(Default::default())?;
/// let mut filter = EgoVelocityFilter::new(Default::default())?;
/// for k in 0..20 {
///     let truth = synthetic_scan(&SyntheticScanConfig::default(), &mut scan_rng(3, k));
///     let estimate = estimator.estimate(&truth.scan, &mut scan_rng(4, k)).ok();
///     let tracked = filter.update(0.1 * k as f64, estimate.as_ref())?;
///     assert!(tracked.is_some());
/// }
/// assert_eq!(filter.counts().started, 1);
/// # Ok::<(), tdfa_radar::Error>(())
/// ```
#[derive(Debug, Clone)]
pub struct EgoVelocityFilter {
    config: TrackConfig,
    state: Option<State>,
    /// The previous step's time, tracked or not.
    last_step_secs: Option<f64>,
    /// The last fused estimate of a track that a gap ended.
    ended_secs: Option<f64>,
    counts: TrackCounts,
}

impl EgoVelocityFilter {
    /// A filter with no track yet; fails on an invalid config.
    pub fn new(config: TrackConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self {
            config,
            state: None,
            last_step_secs: None,
            ended_secs: None,
            counts: TrackCounts::default(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &TrackConfig {
        &self.config
    }

    /// What the steps so far did.
    pub fn counts(&self) -> TrackCounts {
        self.counts
    }

    /// One step: the scan at `timestamp_secs` with its estimate (`None`
    /// where the estimator failed). Returns the tracked velocity, or `None`
    /// when there is neither an estimate nor a track to predict from.
    /// Fails on a non-finite timestamp or one not after the previous step's.
    pub fn update(
        &mut self,
        timestamp_secs: f64,
        estimate: Option<&EgoVelocity>,
    ) -> Result<Option<TrackedVelocity>> {
        Ok(self.step(timestamp_secs, estimate)?.map(|s| s.out))
    }

    /// One step, with what the smoother needs: the prior covariance.
    fn step(&mut self, t: f64, estimate: Option<&EgoVelocity>) -> Result<Option<Step>> {
        let previous = self.last_step_secs;
        if !t.is_finite() || previous.is_some_and(|p| t <= p) {
            return Err(Error::Timestamp {
                timestamp_secs: t,
                previous_secs: previous,
            });
        }
        self.last_step_secs = Some(t);
        let measurement = estimate.map(|e| Measurement::new(e, self.config.measurement_floor_mps));
        // Predict, or end the track at a gap.
        let prior = match self.state {
            Some(s) if t - s.measured_t > self.config.max_gap_secs => {
                self.ended_secs = Some(s.measured_t);
                None
            }
            Some(s) => {
                let q = self.config.process_noise(t - s.t);
                Some(State {
                    t,
                    p: add3(&s.p, &q),
                    ..s
                })
            }
            None => None,
        };
        let Some(measurement) = measurement else {
            self.state = prior;
            return Ok(match prior {
                Some(s) => {
                    self.counts.predicted += 1;
                    Some(Step::new(s, s.p, TrackEvent::Predicted))
                }
                None => {
                    self.counts.untracked += 1;
                    None
                }
            });
        };
        let Some(prior) = prior else {
            let reason = match self.ended_secs {
                Some(end) => StartReason::Gap { secs: t - end },
                None => StartReason::First,
            };
            return Ok(Some(self.start(t, &measurement, reason)));
        };
        let Some(fused) = measurement.fuse(&prior) else {
            // A singular innovation covariance cannot happen with the
            // floor and a positive prior; restart rather than trust it.
            let reason = StartReason::Rejections {
                count: prior.rejections + 1,
            };
            return Ok(Some(self.start(t, &measurement, reason)));
        };
        if fused.chi2 > self.config.gate_chi2 {
            let rejections = prior.rejections + 1;
            if rejections >= self.config.restart_after_rejections {
                let reason = StartReason::Rejections { count: rejections };
                return Ok(Some(self.start(t, &measurement, reason)));
            }
            self.counts.rejected += 1;
            let s = State {
                rejections,
                ..prior
            };
            self.state = Some(s);
            let event = TrackEvent::Rejected { chi2: fused.chi2 };
            return Ok(Some(Step::new(s, prior.p, event)));
        }
        self.counts.fused += 1;
        let s = State {
            t,
            measured_t: t,
            x: fused.x,
            p: fused.p,
            rejections: 0,
        };
        self.state = Some(s);
        Ok(Some(Step::new(
            s,
            prior.p,
            TrackEvent::Fused { chi2: fused.chi2 },
        )))
    }

    /// A new track from one estimate: its observed part as measured, the
    /// rest at zero with [`TrackConfig::initial_std_mps`].
    fn start(&mut self, t: f64, m: &Measurement, reason: StartReason) -> Step {
        let (x, p) = m.as_state(self.config.initial_std_mps.powi(2));
        let s = State {
            t,
            measured_t: t,
            x,
            p,
            rejections: 0,
        };
        self.counts.started += 1;
        self.state = Some(s);
        self.ended_secs = None;
        Step::new(s, s.p, TrackEvent::Started(reason))
    }
}

/// A filtered step with its prior covariance (the smoother's input).
#[derive(Debug, Clone, Copy)]
struct Step {
    out: TrackedVelocity,
    prior_p: M3,
}

impl Step {
    fn new(s: State, prior_p: M3, event: TrackEvent) -> Self {
        Self {
            out: TrackedVelocity {
                timestamp_secs: s.t,
                velocity: s.x,
                covariance: s.p,
                event,
            },
            prior_p,
        }
    }
}

/// A whole sequence smoothed: every step uses the estimates before and
/// after it.
#[derive(Debug, Clone, PartialEq)]
pub struct SmoothedTrack {
    /// One entry a scan, in the input's order: `None` where there was no
    /// track ([`TrackCounts::untracked`]).
    pub steps: Vec<Option<TrackedVelocity>>,
    /// What the forward filter did.
    pub counts: TrackCounts,
}

/// Smooths a sequence offline: the forward [`EgoVelocityFilter`], then a
/// Rauch-Tung-Striebel pass backwards within each track. Takes each scan's
/// time and estimate (`None` where the estimator failed), in time order.
///
/// ```
/// use tdfa_radar::synthetic::{SyntheticScanConfig, synthetic_scan};
/// use tdfa_radar::{EgoVelocityEstimator, scan_rng, smooth_ego_velocities};
///
/// let estimator = EgoVelocityEstimator::new(Default::default())?;
/// let estimates: Vec<_> = (0..20)
///     .map(|k| {
///         let truth = synthetic_scan(&SyntheticScanConfig::default(), &mut scan_rng(3, k));
///         estimator.estimate(&truth.scan, &mut scan_rng(4, k)).ok()
///     })
///     .collect();
/// let track = smooth_ego_velocities(
///     &Default::default(),
///     estimates.iter().enumerate().map(|(k, e)| (0.1 * k as f64, e.as_ref())),
/// )?;
/// assert_eq!(track.steps.len(), 20);
/// # Ok::<(), tdfa_radar::Error>(())
/// ```
pub fn smooth_ego_velocities<'a>(
    config: &TrackConfig,
    scans: impl IntoIterator<Item = (f64, Option<&'a EgoVelocity>)>,
) -> Result<SmoothedTrack> {
    let mut filter = EgoVelocityFilter::new(*config)?;
    let mut steps: Vec<Option<Step>> = Vec::new();
    for (t, estimate) in scans {
        steps.push(filter.step(t, estimate)?);
    }
    // Backwards: with the identity transition, the gain is
    // G_k = P_k (P_{k+1}^-)^-1, and
    // x_k += G_k (xs_{k+1} - x_k), P_k += G_k (Ps_{k+1} - P_{k+1}^-) G_k^T.
    // A track's first step (Started) does not take from the one before it.
    let mut next: Option<Step> = None;
    for slot in steps.iter_mut().rev() {
        let Some(step) = slot.as_mut() else {
            next = None;
            continue;
        };
        if let Some(n) = next
            && !matches!(n.out.event, TrackEvent::Started(_))
            && let Some(prior_inv) = inverse_small(n.prior_p)
        {
            let g = mat_mul3(&step.out.covariance, &prior_inv);
            let dx = [0, 1, 2].map(|k| n.out.velocity[k] - step.out.velocity[k]);
            let gdx = mat_vec3(&g, dx);
            for k in 0..3 {
                step.out.velocity[k] += gdx[k];
            }
            let dp = sub3(&n.out.covariance, &n.prior_p);
            let corr = mat_mul3(&mat_mul3(&g, &dp), &transpose3(&g));
            step.out.covariance = symmetric(&add3(&step.out.covariance, &corr));
        }
        next = Some(*step);
    }
    Ok(SmoothedTrack {
        steps: steps.into_iter().map(|s| s.map(|s| s.out)).collect(),
        counts: filter.counts(),
    })
}

/// An estimate as a measurement `z = H v + noise`, `H` the identity for a
/// full estimate and the two axes of its plane for a planar one.
#[derive(Debug, Clone, Copy)]
enum Measurement {
    Full {
        z: V3,
        r: M3,
    },
    Planar {
        h: [V3; 2],
        z: [f64; 2],
        r: [[f64; 2]; 2],
    },
}

/// The result of fusing a measurement into a prior.
struct Fused {
    x: V3,
    p: M3,
    chi2: f64,
}

impl Measurement {
    fn new(e: &EgoVelocity, floor_mps: f64) -> Self {
        let floor = floor_mps * floor_mps;
        match e.observability {
            Observability::Full => {
                let mut r = symmetric(&e.covariance);
                for (k, row) in r.iter_mut().enumerate() {
                    row[k] += floor;
                }
                Self::Full { z: e.velocity, r }
            }
            Observability::Planar { unobservable_axis } => {
                let h = plane_basis(unobservable_axis);
                let z = h.map(|a| dot3(a, e.velocity));
                let ch = h.map(|a| mat_vec3(&e.covariance, a));
                let mut r = [[0.0; 2]; 2];
                for i in 0..2 {
                    for j in 0..2 {
                        r[i][j] = dot3(h[i], ch[j]);
                    }
                    r[i][i] += floor;
                }
                let sym = 0.5 * (r[0][1] + r[1][0]);
                r[0][1] = sym;
                r[1][0] = sym;
                Self::Planar { h, z, r }
            }
        }
    }

    /// The state that this measurement alone gives: `H^T z` and `H^T R H`
    /// in its plane, zero with `unobserved_var` along a planar one's axis.
    fn as_state(&self, unobserved_var: f64) -> (V3, M3) {
        match self {
            Self::Full { z, r } => (*z, *r),
            Self::Planar { h, z, r } => {
                let n = cross3(h[0], h[1]);
                let mut x = [0.0; 3];
                let mut p = [[0.0; 3]; 3];
                for i in 0..3 {
                    x[i] = h[0][i] * z[0] + h[1][i] * z[1];
                    for j in 0..3 {
                        p[i][j] = unobserved_var * n[i] * n[j];
                        for a in 0..2 {
                            for b in 0..2 {
                                p[i][j] += h[a][i] * r[a][b] * h[b][j];
                            }
                        }
                    }
                }
                (x, p)
            }
        }
    }

    /// The Kalman update of `prior` (Joseph form, so that the covariance
    /// stays symmetric and positive), or `None` for a singular innovation.
    fn fuse(&self, prior: &State) -> Option<Fused> {
        match self {
            Self::Full { z, r } => {
                let h = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
                update(prior, &h, *z, r)
            }
            Self::Planar { h, z, r } => update(prior, h, *z, r),
        }
    }
}

/// The Kalman update with a `D x 3` measurement matrix.
fn update<const D: usize>(
    prior: &State,
    h: &[V3; D],
    z: [f64; D],
    r: &[[f64; D]; D],
) -> Option<Fused> {
    // P H^T (3 x D) and S = H P H^T + R (D x D).
    let mut pht = [[0.0; D]; 3];
    for (i, row) in pht.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = dot3(prior.p[i], h[j]);
        }
    }
    let mut s = *r;
    for (i, row) in s.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v += (0..3).map(|k| h[i][k] * pht[k][j]).sum::<f64>();
        }
    }
    let s_inv = inverse_small(s)?;
    let mut nu = [0.0; D];
    for (j, v) in nu.iter_mut().enumerate() {
        *v = z[j] - dot3(h[j], prior.x);
    }
    let chi2: f64 = (0..D)
        .map(|i| (0..D).map(|j| nu[i] * s_inv[i][j] * nu[j]).sum::<f64>())
        .sum();
    // K = P H^T S^-1 (3 x D).
    let mut k = [[0.0; D]; 3];
    for (i, row) in k.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..D).map(|m| pht[i][m] * s_inv[m][j]).sum();
        }
    }
    let mut x = prior.x;
    for (i, xi) in x.iter_mut().enumerate() {
        *xi += (0..D).map(|j| k[i][j] * nu[j]).sum::<f64>();
    }
    // Joseph form: (I - K H) P (I - K H)^T + K R K^T.
    let mut a = [[0.0; 3]; 3];
    for (i, row) in a.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            let kh: f64 = (0..D).map(|m| k[i][m] * h[m][j]).sum();
            *v = f64::from(u8::from(i == j)) - kh;
        }
    }
    let mut krk = [[0.0; 3]; 3];
    for (i, row) in krk.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..D)
                .map(|m| (0..D).map(|n| k[i][m] * r[m][n] * k[j][n]).sum::<f64>())
                .sum();
        }
    }
    let p = symmetric(&add3(
        &mat_mul3(&mat_mul3(&a, &prior.p), &transpose3(&a)),
        &krk,
    ));
    (x.iter().all(|v| v.is_finite()) && chi2.is_finite()).then_some(Fused { x, p, chi2 })
}

/// Two unit vectors that span the plane orthogonal to `axis`.
fn plane_basis(axis: V3) -> [V3; 2] {
    let len = dot3(axis, axis).sqrt();
    let n = if len > 0.0 {
        axis.map(|c| c / len)
    } else {
        [0.0, 0.0, 1.0]
    };
    // The coordinate axis least aligned with n, made orthogonal to it.
    let pick = if n[0].abs() <= n[1].abs() && n[0].abs() <= n[2].abs() {
        [1.0, 0.0, 0.0]
    } else if n[1].abs() <= n[2].abs() {
        [0.0, 1.0, 0.0]
    } else {
        [0.0, 0.0, 1.0]
    };
    let d = dot3(pick, n);
    let e1 = [pick[0] - d * n[0], pick[1] - d * n[1], pick[2] - d * n[2]];
    let l1 = dot3(e1, e1).sqrt();
    let e1 = e1.map(|c| c / l1);
    [e1, cross3(n, e1)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_basis_is_orthonormal_and_orthogonal_to_the_axis() {
        for axis in [[0.0, 0.0, 1.0], [1.0, 2.0, -0.5], [0.0, -3.0, 0.0]] {
            let [a, b] = plane_basis(axis);
            let l = dot3(axis, axis).sqrt();
            let n = axis.map(|c| c / l);
            assert!((dot3(a, a) - 1.0).abs() < 1e-12);
            assert!((dot3(b, b) - 1.0).abs() < 1e-12);
            assert!(dot3(a, b).abs() < 1e-12);
            assert!(dot3(a, n).abs() < 1e-12 && dot3(b, n).abs() < 1e-12);
        }
    }

    #[test]
    fn process_noise_follows_the_body_axes() {
        // A radar turned 90 deg to the left: its x is the body's y.
        let rot = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
        let cfg = TrackConfig {
            body_from_radar: RigidTransform::new(rot, [0.0; 3]).unwrap(),
            ..Default::default()
        };
        let q = cfg.process_noise(0.1);
        assert!((q[0][0] - (1.0f64 * 0.1).powi(2)).abs() < 1e-12);
        assert!((q[1][1] - (3.0f64 * 0.1).powi(2)).abs() < 1e-12);
        assert!((q[2][2] - (0.3f64 * 0.1).powi(2)).abs() < 1e-12);
    }
}
