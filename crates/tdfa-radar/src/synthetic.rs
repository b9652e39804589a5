//! Synthetic scans with a known ego-velocity, for tests, benchmarks and
//! examples of the estimator. (Whole synthetic worlds, with roads, revisits
//! and a sensor model, live in `tdfa-sim`.)
//!
//! Static points are spread over the field of view; dynamic points belong to
//! a few moving objects, each a small cluster of directions at one range with
//! its own velocity. Every range rate gets Gaussian noise, and the reported
//! angles optionally too.

use rand_chacha::ChaCha8Rng;

use crate::linalg::dot3;
use crate::random::{gaussian, uniform, uniform_index};
use crate::scan::{RadarPoint, RadarScan};

/// What [`synthetic_scan`] draws.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticScanConfig {
    /// Points in the scan.
    pub points: usize,
    /// Fraction of them on moving objects.
    pub dynamic_fraction: f64,
    /// The radar's velocity in its frame (m/s).
    pub ego_velocity: [f64; 3],
    /// Standard deviation of the range-rate noise (m/s).
    pub doppler_noise_mps: f64,
    /// Half field of view in azimuth (radians).
    pub azimuth_half_fov_rad: f64,
    /// Half field of view in elevation (radians).
    pub elevation_half_fov_rad: f64,
    /// Elevation of the field of view's centre (radians): a radar mounted
    /// low sees most of a street scene above it.
    pub elevation_centre_rad: f64,
    /// Standard deviation of the reported azimuth's error (radians); the
    /// range rate stays that of the true direction.
    pub azimuth_noise_rad: f64,
    /// Standard deviation of the reported elevation's error (radians).
    pub elevation_noise_rad: f64,
    /// Nearest and farthest range (m).
    pub range_m: [f64; 2],
    /// Moving objects the dynamic points are spread over.
    pub moving_objects: usize,
    /// Largest speed of a moving object over the ground (m/s).
    pub max_object_speed_mps: f64,
    /// The scan's timestamp.
    pub timestamp_secs: f64,
}

impl Default for SyntheticScanConfig {
    fn default() -> Self {
        Self {
            points: 500,
            dynamic_fraction: 0.3,
            ego_velocity: [8.0, 0.4, 0.1],
            doppler_noise_mps: 0.05,
            azimuth_half_fov_rad: 56f64.to_radians(),
            elevation_half_fov_rad: 15f64.to_radians(),
            elevation_centre_rad: 0.0,
            azimuth_noise_rad: 0.0,
            elevation_noise_rad: 0.0,
            range_m: [2.0, 70.0],
            moving_objects: 5,
            max_object_speed_mps: 15.0,
            timestamp_secs: 0.0,
        }
    }
}

/// A synthetic scan and its truth.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticScan {
    /// The scan.
    pub scan: RadarScan,
    /// Whether each point lies on a moving object.
    pub is_dynamic: Vec<bool>,
    /// Each point's noise-free range rate had it been static, `-u . v_e`.
    pub static_v_r: Vec<f64>,
    /// The true ego-velocity.
    pub ego_velocity: [f64; 3],
}

fn direction(az: f64, el: f64) -> [f64; 3] {
    [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()]
}

/// Draws a scan; the same generator state gives the same scan.
pub fn synthetic_scan(cfg: &SyntheticScanConfig, rng: &mut ChaCha8Rng) -> SyntheticScan {
    let (az_max, el_max) = (cfg.azimuth_half_fov_rad, cfg.elevation_half_fov_rad);
    let el_centre = cfg.elevation_centre_rad;
    let n_dynamic = ((cfg.points as f64) * cfg.dynamic_fraction.clamp(0.0, 1.0)).round() as usize;
    let n_objects = cfg.moving_objects.max(1);
    // Each object: a centre direction, a range, an angular size and a
    // horizontal velocity over the ground.
    let objects: Vec<(f64, f64, f64, [f64; 3])> = (0..n_objects)
        .map(|_| {
            let speed = uniform(rng, 0.0, cfg.max_object_speed_mps);
            let heading = uniform(rng, -std::f64::consts::PI, std::f64::consts::PI);
            (
                uniform(rng, -az_max, az_max),
                el_centre + uniform(rng, -el_max, el_max) * 0.5,
                uniform(rng, cfg.range_m[0], cfg.range_m[1]),
                [speed * heading.cos(), speed * heading.sin(), 0.0],
            )
        })
        .collect();
    let mut scan = RadarScan::with_capacity(cfg.points, cfg.timestamp_secs);
    let mut is_dynamic = Vec::with_capacity(cfg.points);
    let mut static_v_r = Vec::with_capacity(cfg.points);
    let v_e = cfg.ego_velocity;
    for i in 0..cfg.points {
        let dynamic = i < n_dynamic;
        let ((az, el), range, v_rel) = if dynamic {
            let (az0, el0, r0, v_obj) = objects[uniform_index(rng, n_objects)];
            let spread = 3f64.to_radians();
            let az = (az0 + uniform(rng, -spread, spread)).clamp(-az_max, az_max);
            let el =
                (el0 + uniform(rng, -spread, spread)).clamp(el_centre - el_max, el_centre + el_max);
            let v_rel = [v_obj[0] - v_e[0], v_obj[1] - v_e[1], v_obj[2] - v_e[2]];
            ((az, el), r0 + uniform(rng, -1.5, 1.5), v_rel)
        } else {
            let az = uniform(rng, -az_max, az_max);
            let el = el_centre + uniform(rng, -el_max, el_max);
            let range = uniform(rng, cfg.range_m[0], cfg.range_m[1]);
            ((az, el), range, v_e.map(|v| -v))
        };
        let u = direction(az, el);
        let range = range.max(cfg.range_m[0].max(0.1));
        // eq. (1): the range rate is the relative velocity along the ray.
        let v_r = dot3(u, v_rel) + cfg.doppler_noise_mps * gaussian(rng);
        // The angles are reported with their errors (drawn only when there
        // are any, so that noise-free configurations keep their scans).
        let mut noisy = |sigma: f64| {
            if sigma > 0.0 {
                sigma * gaussian(rng)
            } else {
                0.0
            }
        };
        let (d_az, d_el) = (noisy(cfg.azimuth_noise_rad), noisy(cfg.elevation_noise_rad));
        let reported = direction(az + d_az, el + d_el);
        scan.push(RadarPoint {
            x: (range * reported[0]) as f32,
            y: (range * reported[1]) as f32,
            z: (range * reported[2]) as f32,
            v_r: v_r as f32,
            rcs: uniform(rng, -10.0, 20.0) as f32,
        });
        is_dynamic.push(dynamic);
        static_v_r.push(-dot3(u, v_e));
    }
    SyntheticScan {
        scan,
        is_dynamic,
        static_v_r,
        ego_velocity: v_e,
    }
}
