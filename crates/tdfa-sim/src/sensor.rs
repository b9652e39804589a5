//! The 4D radar model: field of view, detection probability from RCS and
//! range (SNR proportional to RCS / r^4) and incidence, occlusion by an
//! azimuth-elevation depth buffer, measurement noise, multipath ghosts,
//! ground clutter and false alarms.

use rand_chacha::ChaCha8Rng;
use tdfa_radar::random::{gaussian, uniform, uniform_index};
use tdfa_radar::{RadarPoint, RadarScan};

use crate::Label;
use crate::config::{ANGLE_NOISE_FACTOR_RANGE, SensorConfig};
use crate::motion::{EgoState, Mover};
use crate::world::Scatterer;

/// Static scatterers binned on the ground for range queries.
#[derive(Debug, Clone)]
pub(crate) struct SceneIndex {
    cell_m: f64,
    origin: [f64; 2],
    dims: [usize; 2],
    cells: Vec<Vec<u32>>,
    scatterers: Vec<Scatterer>,
}

impl SceneIndex {
    /// Bins `scatterers` into square cells of `cell_m`.
    pub(crate) fn new(scatterers: Vec<Scatterer>, cell_m: f64) -> Self {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for s in &scatterers {
            for k in 0..2 {
                lo[k] = lo[k].min(s.p[k]);
                hi[k] = hi[k].max(s.p[k]);
            }
        }
        if scatterers.is_empty() {
            (lo, hi) = ([0.0; 2], [0.0; 2]);
        }
        let dims = [0, 1].map(|k| (((hi[k] - lo[k]) / cell_m).floor() as usize + 1).min(4096));
        let mut cells = vec![Vec::new(); dims[0] * dims[1]];
        for (i, s) in scatterers.iter().enumerate() {
            let c = [0, 1].map(|k| (((s.p[k] - lo[k]) / cell_m) as usize).min(dims[k] - 1));
            cells[c[1] * dims[0] + c[0]].push(i as u32);
        }
        Self {
            cell_m,
            origin: lo,
            dims,
            cells,
            scatterers,
        }
    }

    /// Scatterers in the cells that touch the disc of `radius` around `p`.
    fn near(&self, p: [f64; 2], radius: f64, out: &mut Vec<u32>) {
        out.clear();
        let lo = [0, 1].map(|k| {
            ((p[k] - radius - self.origin[k]) / self.cell_m)
                .floor()
                .max(0.0) as usize
        });
        let hi = [0, 1].map(|k| {
            (((p[k] + radius - self.origin[k]) / self.cell_m)
                .floor()
                .max(0.0) as usize)
                .min(self.dims[k] - 1)
        });
        if lo[0] > hi[0] || lo[1] > hi[1] {
            return;
        }
        for y in lo[1]..=hi[1] {
            for x in lo[0]..=hi[0] {
                out.extend_from_slice(&self.cells[y * self.dims[0] + x]);
            }
        }
    }
}

/// A reflector seen from the radar.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    range: f64,
    az: f64,
    el: f64,
    /// True range rate (m/s).
    v_r: f64,
    rcs_db: f64,
    /// Incidence penalty (dB, <= 0).
    incidence_db: f64,
    solid: bool,
    /// The object it belongs to (it does not occlude itself).
    object: u32,
    label: Label,
    /// World position and velocity (for multipath images).
    world: [f64; 3],
    velocity: [f64; 3],
}

/// Radar frame from world for a radar at `ego` (x forward along the heading,
/// z up, at the mounting height).
fn to_radar(ego: &EgoState, h: f64, p: [f64; 3]) -> [f64; 3] {
    let (s, c) = ego.yaw.sin_cos();
    let d = [p[0] - ego.p[0], p[1] - ego.p[1], p[2] - h];
    [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]]
}

/// One scan: the points, their labels, and the radar's true velocity in its
/// own frame.
pub(crate) struct SimScan {
    pub scan: RadarScan,
    pub labels: Vec<u8>,
}

/// Mirror of point `p` across the line through `a` and `b` (ground plane).
fn mirror(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len2 = (d[0] * d[0] + d[1] * d[1]).max(1e-12);
    let t = ((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2;
    let foot = [a[0] + t * d[0], a[1] + t * d[1]];
    [2.0 * foot[0] - p[0], 2.0 * foot[1] - p[1]]
}

/// Distance from `p` to segment `ab`.
fn segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let d = [b[0] - a[0], b[1] - a[1]];
    let len2 = (d[0] * d[0] + d[1] * d[1]).max(1e-12);
    let t = (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0);
    ((p[0] - a[0] - t * d[0]).powi(2) + (p[1] - a[1] - t * d[1]).powi(2)).sqrt()
}

/// A Poisson draw by inversion (small means only).
fn poisson(rng: &mut ChaCha8Rng, mean: f64) -> usize {
    let limit = (-mean).exp();
    let mut k = 0;
    let mut p = uniform(rng, 0.0, 1.0);
    while p > limit && k < 10_000 {
        k += 1;
        p *= uniform(rng, 0.0, 1.0);
    }
    k
}

/// What a traversal's radar can see: the static scene, the walls that make
/// multipath, the road users.
pub(crate) struct Scene<'a> {
    pub index: &'a SceneIndex,
    pub facades: &'a [[[f64; 2]; 2]],
    pub movers: &'a [Mover],
    /// A road user in the ego's lane up to this far ahead is not seen
    /// (`TrafficConfig::ego_clearance_m`).
    pub ego_clearance_m: f64,
}

/// Simulates one scan of the radar at `ego`.
pub(crate) fn scan(
    cfg: &SensorConfig,
    world: &Scene<'_>,
    ego: &EgoState,
    timestamp_secs: f64,
    scratch: &mut Vec<u32>,
    rng: &mut ChaCha8Rng,
) -> SimScan {
    let h = cfg.mount_height_m;
    // The radar's velocity in the world, and in its own frame.
    let v_ego = [ego.speed * ego.yaw.cos(), ego.speed * ego.yaw.sin(), 0.0];
    let view = |p: [f64; 3],
                v: [f64; 3],
                rcs_db: f64,
                normal: Option<[f64; 2]>,
                solid: bool,
                object: u32,
                label: Label| {
        let q = to_radar(ego, h, p);
        let range = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2]).sqrt();
        if !(0.5..=cfg.max_range_m).contains(&range) {
            return None;
        }
        let az = q[1].atan2(q[0]);
        let el = (q[2] / range).asin();
        if az.abs() > cfg.azimuth_half_fov_rad || el.abs() > cfg.elevation_half_fov_rad {
            return None;
        }
        // eq. (1): the range rate is the relative velocity along the ray.
        let u = [
            (p[0] - ego.p[0]) / range,
            (p[1] - ego.p[1]) / range,
            (p[2] - h) / range,
        ];
        let v_r = u[0] * (v[0] - v_ego[0]) + u[1] * (v[1] - v_ego[1]) + u[2] * (v[2] - v_ego[2]);
        let incidence_db = normal.map_or(0.0, |n| {
            let horiz = (u[0] * u[0] + u[1] * u[1]).sqrt().max(1e-9);
            let c = -(u[0] * n[0] + u[1] * n[1]) / horiz;
            10.0 * c.max(0.05).log10()
        });
        Some(Candidate {
            range,
            az,
            el,
            v_r,
            rcs_db,
            incidence_db,
            solid,
            object,
            label,
            world: p,
            velocity: v,
        })
    };

    let mut cands = Vec::with_capacity(2048);
    let (scene, facades, movers) = (world.index, world.facades, world.movers);
    scene.near(ego.p, cfg.max_range_m, scratch);
    for &i in scratch.iter() {
        let s = &scene.scatterers[i as usize];
        if let Some(c) = view(
            s.p,
            [0.0; 3],
            s.rcs_db,
            s.normal,
            s.solid(),
            s.object,
            Label::Static,
        ) {
            cands.push(c);
        }
    }
    for (k, m) in movers.iter().enumerate() {
        let pose = m.pose(ego.t);
        if ego.crowded_by(pose.0, world.ego_clearance_m) {
            continue;
        }
        let object = u32::MAX - k as u32;
        for (p, v, rcs) in m.reflectors(pose) {
            let dx = p[0] - ego.p[0];
            let dy = p[1] - ego.p[1];
            if dx * dx + dy * dy > cfg.max_range_m * cfg.max_range_m {
                continue;
            }
            let solid = matches!(m.kind, crate::motion::MoverKind::Car);
            if let Some(c) = view(p, v, rcs, None, solid, object, Label::Dynamic) {
                cands.push(c);
            }
        }
    }

    // Occlusion: the nearest solid surface per azimuth-elevation bin; each
    // solid reflector covers the bins its ~0.7 m footprint spans.
    let [bin_az, bin_el] = cfg.occlusion_bin_rad;
    let naz = ((2.0 * cfg.azimuth_half_fov_rad / bin_az).ceil() as usize).max(1);
    let nel = ((2.0 * cfg.elevation_half_fov_rad / bin_el).ceil() as usize).max(1);
    let bin = |az: f64, el: f64| {
        let i = (((az + cfg.azimuth_half_fov_rad) / bin_az) as usize).min(naz - 1);
        let j = (((el + cfg.elevation_half_fov_rad) / bin_el) as usize).min(nel - 1);
        (i, j)
    };
    // Per bin the nearest solid surface and whose it is.
    let mut depth = vec![(f64::INFINITY, 0u32); naz * nel];
    for c in cands.iter().filter(|c| c.solid) {
        let (i, j) = bin(c.az, c.el);
        let half = ((0.7f64).atan2(c.range) / bin_az).ceil() as usize;
        let half_el = ((1.0f64).atan2(c.range) / bin_el).ceil() as usize;
        for jj in j.saturating_sub(half_el)..=(j + half_el).min(nel - 1) {
            for ii in i.saturating_sub(half)..=(i + half).min(naz - 1) {
                let d = &mut depth[jj * naz + ii];
                if c.range < d.0 {
                    *d = (c.range, c.object);
                }
            }
        }
    }

    let mut points = Vec::with_capacity(cands.len() / 2);
    let mut labels = Vec::with_capacity(cands.len() / 2);
    let emit = |c: &Candidate,
                rng: &mut ChaCha8Rng,
                points: &mut Vec<RadarPoint>,
                labels: &mut Vec<u8>| {
        // Angle accuracy grows with SNR as an array's angle estimate does
        // (standard deviation ~ 1 / sqrt(SNR)): the configured noise at
        // `angle_noise_snr_db`, 3x less at +20 dB, at most 3x more.
        let snr_db =
            c.rcs_db + c.incidence_db + 40.0 * (cfg.reference_range_m / c.range.max(0.5)).log10();
        let f = 10f64
            .powf(-(snr_db - cfg.angle_noise_snr_db) / 20.0)
            .clamp(ANGLE_NOISE_FACTOR_RANGE[0], ANGLE_NOISE_FACTOR_RANGE[1]);
        let r = c.range + cfg.range_noise_m * gaussian(rng);
        let az = c.az + f * cfg.azimuth_noise_rad * gaussian(rng);
        let el = c.el + f * cfg.elevation_noise_rad * gaussian(rng);
        points.push(RadarPoint {
            x: (r * el.cos() * az.cos()) as f32,
            y: (r * el.cos() * az.sin()) as f32,
            z: (r * el.sin()) as f32,
            v_r: (c.v_r + cfg.doppler_noise_mps * gaussian(rng)) as f32,
            rcs: (c.rcs_db + c.incidence_db + cfg.rcs_noise_db * gaussian(rng)) as f32,
        });
        labels.push(c.label as u8);
    };
    let mut detected = Vec::new();
    for c in &cands {
        let (i, j) = bin(c.az, c.el);
        let (nearest, by) = depth[j * naz + i];
        if by != c.object && c.range > nearest + 1.0 {
            continue;
        }
        let snr_db = c.rcs_db + c.incidence_db + 40.0 * (cfg.reference_range_m / c.range).log10();
        let p_detect = 1.0 / (1.0 + (-snr_db / cfg.detection_softness_db).exp());
        if uniform(rng, 0.0, 1.0) < p_detect {
            emit(c, rng, &mut points, &mut labels);
            detected.push(*c);
        }
    }

    // Multipath: a strong or moving detection may reappear mirrored behind
    // a facade within 25 m of the target.
    for c in &detected {
        if !(c.label == Label::Dynamic || c.rcs_db > 5.0)
            || uniform(rng, 0.0, 1.0) >= cfg.ghost_probability
        {
            continue;
        }
        let pw = [c.world[0], c.world[1]];
        let wall = facades
            .iter()
            .map(|f| (segment_distance(pw, f[0], f[1]), f))
            .filter(|(d, _)| *d < 25.0)
            .min_by(|a, b| a.0.total_cmp(&b.0));
        if let Some((_, f)) = wall {
            let g = mirror(pw, f[0], f[1]);
            // The image moves as the target mirrored in the wall.
            let tip = mirror([pw[0] + c.velocity[0], pw[1] + c.velocity[1]], f[0], f[1]);
            let v = [tip[0] - g[0], tip[1] - g[1], c.velocity[2]];
            let z = c.world[2];
            if let Some(gc) = view(
                [g[0], g[1], z],
                v,
                c.rcs_db - 6.0,
                None,
                false,
                0,
                Label::Ghost,
            ) {
                emit(&gc, rng, &mut points, &mut labels);
            }
        }
    }

    // Ground clutter: weak static returns from the road surface, denser near
    // the radar (log-uniform in range from 2 m to 60 % of the maximum).
    let far = (cfg.max_range_m * 0.6 / 2.0).max(1.0);
    for _ in 0..poisson(rng, cfg.ground_clutter_per_scan) {
        let r = 2.0 * far.powf(uniform(rng, 0.0, 1.0));
        let az = uniform(rng, -cfg.azimuth_half_fov_rad, cfg.azimuth_half_fov_rad);
        let el = (-h / r).asin();
        if el.abs() > cfg.elevation_half_fov_rad {
            continue;
        }
        let (s, c) = ego.yaw.sin_cos();
        let hr = r * el.cos();
        let p = [
            ego.p[0] + hr * (c * az.cos() - s * az.sin()),
            ego.p[1] + hr * (s * az.cos() + c * az.sin()),
            0.0,
        ];
        if let Some(gc) = view(
            p,
            [0.0; 3],
            uniform(rng, -20.0, -10.0),
            None,
            false,
            0,
            Label::Clutter,
        ) {
            emit(&gc, rng, &mut points, &mut labels);
        }
    }
    // False alarms: anywhere in the field of view, any Doppler.
    for _ in 0..poisson(rng, cfg.false_alarms_per_scan) {
        let c = Candidate {
            range: uniform(rng, 1.0, cfg.max_range_m),
            az: uniform(rng, -cfg.azimuth_half_fov_rad, cfg.azimuth_half_fov_rad),
            el: uniform(rng, -cfg.elevation_half_fov_rad, cfg.elevation_half_fov_rad),
            v_r: uniform(rng, -15.0, 15.0),
            rcs_db: uniform(rng, -15.0, 0.0),
            incidence_db: 0.0,
            solid: false,
            object: 0,
            label: Label::Clutter,
            world: [0.0; 3],
            velocity: [0.0; 3],
        };
        emit(&c, rng, &mut points, &mut labels);
    }

    // Cap the point count with a random subset, order kept.
    if points.len() > cfg.max_points {
        let mut keep: Vec<usize> = (0..points.len()).collect();
        for k in 0..cfg.max_points {
            let j = k + uniform_index(rng, keep.len() - k);
            keep.swap(k, j);
        }
        keep.truncate(cfg.max_points);
        keep.sort_unstable();
        points = keep.iter().map(|&i| points[i]).collect();
        labels = keep.iter().map(|&i| labels[i]).collect();
    }
    SimScan {
        scan: RadarScan::from_points(&points, timestamp_secs),
        labels,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::Kind;

    fn quiet() -> SensorConfig {
        SensorConfig {
            range_noise_m: 0.0,
            azimuth_noise_rad: 0.0,
            elevation_noise_rad: 0.0,
            doppler_noise_mps: 0.0,
            rcs_noise_db: 0.0,
            ghost_probability: 0.0,
            false_alarms_per_scan: 0.0,
            ground_clutter_per_scan: 0.0,
            reference_range_m: 1e4,
            ..SensorConfig::default()
        }
    }

    fn wall(x: f64, object: u32, kind: Kind, y: std::ops::Range<i32>) -> Vec<Scatterer> {
        y.map(|k| Scatterer {
            p: [x, f64::from(k) * 0.25, 0.6],
            rcs_db: 20.0,
            normal: None,
            kind,
            object,
        })
        .collect()
    }

    fn run(cfg: &SensorConfig, scatterers: Vec<Scatterer>, ego: &EgoState) -> SimScan {
        let index = SceneIndex::new(scatterers, 10.0);
        let view = Scene {
            index: &index,
            facades: &[],
            movers: &[],
            ego_clearance_m: 0.0,
        };
        scan(
            cfg,
            &view,
            ego,
            0.0,
            &mut Vec::new(),
            &mut tdfa_radar::scan_rng(1, 1),
        )
    }

    #[test]
    fn a_parked_car_hides_the_wall_behind_it_but_not_itself() {
        let ego = EgoState {
            t: 0.0,
            p: [0.0, 0.0],
            yaw: 0.0,
            speed: 5.0,
        };
        // A wall at 30 m spanning y = -10..10, a car at 10 m spanning y = -1..1.
        let mut s = wall(30.0, 1, Kind::Building, -40..40);
        s.extend(wall(10.0, 2, Kind::ParkedCar, -4..5));
        let out = run(&quiet(), s, &ego);
        let (mut car, mut wall_hidden, mut wall_clear) = (0, 0, 0);
        for p in out.scan.points() {
            if p.x < 20.0 {
                car += 1;
            } else if p.y.abs() < 3.0 {
                wall_hidden += 1;
            } else if p.y.abs() > 6.5 {
                wall_clear += 1;
            }
        }
        assert_eq!(car, 9, "every car reflector is seen");
        assert_eq!(wall_hidden, 0, "the wall straight behind the car is hidden");
        // Beyond the car's shadow (its 1 m half-width plus the 0.7 m
        // footprint of each reflector, seen from 10 m, cast to 30 m) the
        // wall is seen whole: y in (6.5, 9.75] and [-10, -6.5), 13 + 14 points.
        assert_eq!(wall_clear, 27, "the wall outside the shadow is seen");
    }

    #[test]
    fn static_doppler_is_minus_u_dot_ego_velocity() {
        let ego = EgoState {
            t: 0.0,
            p: [3.0, -2.0],
            yaw: 0.4,
            speed: 8.0,
        };
        let s = vec![Scatterer {
            p: [
                3.0 + 20.0 * 0.4f64.cos() - 5.0 * 0.4f64.sin(),
                -2.0 + 20.0 * 0.4f64.sin() + 5.0 * 0.4f64.cos(),
                2.0,
            ],
            rcs_db: 20.0,
            normal: None,
            kind: Kind::Pole,
            object: 1,
        }];
        let out = run(&quiet(), s, &ego);
        let p = out.scan.point(0).expect("detected");
        assert!(
            (p.x - 20.0).abs() < 1e-3 && (p.y - 5.0).abs() < 1e-3,
            "{p:?}"
        );
        let r = f64::from(p.range_m());
        // Radar frame: v_e = (8, 0, 0), so v_r = -8 x / r.
        assert!((f64::from(p.v_r) + 8.0 * 20.0 / r).abs() < 1e-4, "{p:?}");
        assert_eq!(out.labels, vec![Label::Static as u8]);
    }
}
