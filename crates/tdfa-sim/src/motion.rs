//! Motion: the ego vehicle's drive along the route, and other road users on
//! their own routes.

use rand_chacha::ChaCha8Rng;
use tdfa_radar::random::{uniform, uniform_index};

use crate::config::{Direction, DrivingConfig, TrafficConfig, TraversalSpec, WorldConfig};
use crate::world::{Polyline, World, left_normal};

/// The ego vehicle at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EgoState {
    /// Time (s) from the traversal's start.
    pub t: f64,
    /// Position on the ground (m).
    pub p: [f64; 2],
    /// Heading (rad).
    pub yaw: f64,
    /// Forward speed (m/s).
    pub speed: f64,
}

impl EgoState {
    /// Whether a road user centred at `p` is in the ego's lane (within 2 m
    /// sideways) from 3 m behind it to `clearance_m` ahead: one the ego
    /// would not let so close. Road users follow their own paths, not the
    /// ego, so the sensor leaves such a one out
    /// (`TrafficConfig::ego_clearance_m`; 0: never).
    pub(crate) fn crowded_by(&self, p: [f64; 2], clearance_m: f64) -> bool {
        let (dx, dy) = (p[0] - self.p[0], p[1] - self.p[1]);
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        let ahead = c * dx + s * dy;
        let side = -s * dx + c * dy;
        clearance_m > 0.0 && side.abs() < 2.0 && ahead > -3.0 && ahead < clearance_m
    }
}

/// The ego vehicle's lane line for a traversal: the route (reversed for a
/// `Reverse` traversal), shifted into the right-hand lane, plus a small
/// sideways wander per traversal.
pub fn lane_line(
    world: &World,
    spec: &TraversalSpec,
    world_cfg: &WorldConfig,
    drive: &DrivingConfig,
    rng: &mut ChaCha8Rng,
) -> Polyline {
    let base = match spec.direction {
        Direction::Forward => world.route.clone(),
        Direction::Reverse => world.route.reversed(),
    };
    let shift =
        world_cfg.lane_width_m / 2.0 + uniform(rng, -drive.lane_jitter_m, drive.lane_jitter_m);
    let n = base.points.len();
    let points = (0..n)
        .map(|i| {
            let a = base.points[i.saturating_sub(1)];
            let b = base.points[(i + 1).min(n - 1)];
            let len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2))
                .sqrt()
                .max(1e-9);
            let nrm = left_normal([(b[0] - a[0]) / len, (b[1] - a[1]) / len]);
            let p = base.points[i];
            [p[0] - shift * nrm[0], p[1] - shift * nrm[1]]
        })
        .collect();
    Polyline::new(points)
}

/// Drives the lane line: cruise speed drawn per traversal, slower through
/// turns (anticipated by the braking distance), stops at some
/// intersections. Returns the state every `dt` seconds until the end.
pub fn drive(
    line: &Polyline,
    stops_s: &[f64],
    cfg: &DrivingConfig,
    rng: &mut ChaCha8Rng,
    dt: f64,
) -> Vec<EgoState> {
    let len = line.length();
    let cruise = uniform(rng, cfg.cruise_speed_mps[0], cfg.cruise_speed_mps[1]);
    // Target speed every metre from the heading change over +-6 m.
    let metres = len.ceil() as usize + 1;
    let heading = |s: f64| {
        let (_, t) = line.at(s);
        t[1].atan2(t[0])
    };
    let raw: Vec<f64> = (0..metres)
        .map(|m| {
            let s = m as f64;
            let d = (heading((s + 6.0).min(len)) - heading((s - 6.0).max(0.0)))
                .rem_euclid(std::f64::consts::TAU);
            let turn = d.min(std::f64::consts::TAU - d);
            if turn > 0.35 {
                cfg.turn_speed_mps.min(cruise)
            } else {
                cruise
            }
        })
        .collect();
    let mut stops: Vec<f64> = stops_s
        .iter()
        .copied()
        .filter(|&s| s > 5.0 && s < len - 5.0 && uniform(rng, 0.0, 1.0) < cfg.stop_probability)
        .collect();
    let mut out = Vec::new();
    let (mut s, mut v, mut t, mut wait) = (0.0f64, cruise * 0.5, 0.0f64, 0.0f64);
    while s < len && out.len() < 1_000_000 {
        let (p, tan) = line.at(s);
        out.push(EgoState {
            t,
            p,
            yaw: tan[1].atan2(tan[0]),
            speed: v,
        });
        // The slowest target within braking distance ahead.
        let look = v * v / (2.0 * cfg.max_accel_mps2) + 2.0;
        let from = s.floor() as usize;
        let to = ((s + look).ceil() as usize).min(metres - 1);
        let mut target = raw[from.min(metres - 1)..=to.max(from.min(metres - 1))]
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min);
        if let Some(&next_stop) = stops.first() {
            let gap = next_stop - s;
            if gap < 0.5 {
                if wait == 0.0 {
                    wait = cfg.stop_secs;
                }
                target = 0.0;
            } else if gap < look {
                target = target.min((2.0 * cfg.max_accel_mps2 * (gap - 0.5).max(0.0)).sqrt());
            }
        }
        if wait > 0.0 {
            v = (v - cfg.max_accel_mps2 * 2.0 * dt).max(0.0);
            if v == 0.0 {
                wait -= dt;
                if wait <= 0.0 {
                    wait = 0.0;
                    stops.remove(0);
                }
            }
        } else {
            let a = ((target - v) / 0.8).clamp(-2.0 * cfg.max_accel_mps2, cfg.max_accel_mps2);
            v = (v + a * dt).max(0.0);
        }
        s += v * dt;
        t += dt;
    }
    out
}

/// The state at time `t`, interpolated between samples `dt` apart.
pub fn state_at(track: &[EgoState], t: f64) -> Option<EgoState> {
    let first = track.first()?;
    let dt = track.get(1).map_or(1.0, |b| b.t - first.t).max(1e-9);
    let f = (t - first.t) / dt;
    let i = f.floor();
    if i < 0.0 || i as usize + 1 >= track.len() {
        return None;
    }
    let (a, b) = (track[i as usize], track[i as usize + 1]);
    let w = f - i;
    let dyaw = (b.yaw - a.yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
        - std::f64::consts::PI;
    Some(EgoState {
        t,
        p: [
            a.p[0] + w * (b.p[0] - a.p[0]),
            a.p[1] + w * (b.p[1] - a.p[1]),
        ],
        yaw: a.yaw + w * dyaw,
        speed: a.speed + w * (b.speed - a.speed),
    })
}

/// A kind of road user.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MoverKind {
    /// A car in a lane.
    Car,
    /// A cyclist at the kerb.
    Cyclist,
    /// A pedestrian on the pavement.
    Pedestrian,
}

/// Another road user, going back and forth along its own path.
#[derive(Debug, Clone, PartialEq)]
pub struct Mover {
    /// What it is.
    pub kind: MoverKind,
    path: Polyline,
    speed: f64,
    phase_m: f64,
    /// Sideways offset from its path (m, left positive).
    lateral_m: f64,
}

/// Reflectors of a road user in its own frame (forward, left, up) with RCS.
fn body_points(kind: MoverKind) -> &'static [([f64; 3], f64)] {
    match kind {
        MoverKind::Car => &[
            ([2.2, 0.9, 0.5], 10.0),
            ([2.2, -0.9, 0.5], 10.0),
            ([-2.2, 0.9, 0.5], 8.0),
            ([-2.2, -0.9, 0.5], 8.0),
            ([0.0, 0.9, 0.9], 4.0),
            ([0.0, -0.9, 0.9], 4.0),
            ([0.5, 0.0, 1.4], 2.0),
        ],
        MoverKind::Cyclist => &[([0.0, 0.0, 0.6], 0.0), ([0.2, 0.0, 1.3], -3.0)],
        MoverKind::Pedestrian => &[([0.0, 0.0, 1.0], -4.0), ([0.0, 0.0, 1.5], -7.0)],
    }
}

impl Mover {
    /// Where it is at time `t` (its centre on the ground, m) and which way
    /// it faces (a unit vector).
    pub fn pose(&self, t: f64) -> ([f64; 2], [f64; 2]) {
        let len = self.path.length().max(1e-6);
        // Back and forth: a triangle wave over the path.
        let u = (self.phase_m + self.speed * t).rem_euclid(2.0 * len);
        let (s, dir) = if u < len {
            (u, 1.0)
        } else {
            (2.0 * len - u, -1.0)
        };
        let (p, tan) = self.path.at(s);
        let fwd = [dir * tan[0], dir * tan[1]];
        let left = left_normal(fwd);
        let base = [
            p[0] + self.lateral_m * left[0],
            p[1] + self.lateral_m * left[1],
        ];
        (base, fwd)
    }

    /// Each reflector's world position and velocity, with RCS, at
    /// `(base, fwd)`, its [`Self::pose`] of the moment.
    pub fn reflectors(
        &self,
        (base, fwd): ([f64; 2], [f64; 2]),
    ) -> impl Iterator<Item = ([f64; 3], [f64; 3], f64)> + '_ {
        let left = left_normal(fwd);
        let v = [self.speed * fwd[0], self.speed * fwd[1], 0.0];
        body_points(self.kind).iter().map(move |&(q, rcs)| {
            (
                [
                    base[0] + q[0] * fwd[0] + q[1] * left[0],
                    base[1] + q[0] * fwd[1] + q[1] * left[1],
                    q[2],
                ],
                v,
                rcs,
            )
        })
    }
}

/// A random walk over the street grid from a random intersection.
fn random_path(world: &World, rng: &mut ChaCha8Rng, streets: usize) -> Polyline {
    let mut at = uniform_index(rng, world.nodes.len());
    let mut points: Vec<[f64; 2]> = Vec::new();
    for _ in 0..streets {
        let options: Vec<(usize, bool)> = world
            .streets
            .iter()
            .enumerate()
            .filter_map(|(k, s)| {
                if s.ends[0] == at {
                    Some((k, true))
                } else if s.ends[1] == at {
                    Some((k, false))
                } else {
                    None
                }
            })
            .collect();
        if options.is_empty() {
            break;
        }
        let (k, forward) = options[uniform_index(rng, options.len())];
        let line = if forward {
            world.streets[k].line.clone()
        } else {
            world.streets[k].line.reversed()
        };
        let start = usize::from(!points.is_empty());
        points.extend_from_slice(&line.points[start.min(line.points.len())..]);
        at = world.streets[k].ends[usize::from(forward)];
    }
    Polyline::new(points)
}

/// The road users of one traversal (different in every traversal).
pub fn traffic(
    world: &World,
    cfg: &TrafficConfig,
    world_cfg: &WorldConfig,
    rng: &mut ChaCha8Rng,
) -> Vec<Mover> {
    let km: f64 = world.streets.iter().map(|s| s.line.length()).sum::<f64>() / 1000.0;
    let mut out = Vec::new();
    for (kind, per_km) in [
        (MoverKind::Car, cfg.cars_per_km),
        (MoverKind::Cyclist, cfg.cyclists_per_km),
        (MoverKind::Pedestrian, cfg.pedestrians_per_km),
    ] {
        let n = (per_km * km).round() as usize;
        for _ in 0..n {
            let path = random_path(world, rng, 4);
            let (speed, lateral) = match kind {
                MoverKind::Car => (uniform(rng, 5.0, 12.0), -world_cfg.lane_width_m / 2.0),
                MoverKind::Cyclist => (uniform(rng, 3.0, 6.0), -(world_cfg.lane_width_m - 0.6)),
                MoverKind::Pedestrian => {
                    let side = if uniform(rng, 0.0, 1.0) < 0.5 {
                        1.0
                    } else {
                        -1.0
                    };
                    (uniform(rng, 0.9, 1.8), side * 5.8)
                }
            };
            let len = path.length();
            out.push(Mover {
                kind,
                phase_m: uniform(rng, 0.0, 2.0 * len.max(1.0)),
                path,
                speed,
                lateral_m: lateral,
            });
        }
    }
    out
}
