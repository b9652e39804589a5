//! A town: a street grid with bent streets, and the static reflectors along
//! them. Changeable things (parked cars, vegetation, temporary objects on
//! the pavement) depend on an appearance epoch and a change factor
//! through hashes of their ids, so every traversal of one epoch and
//! factor sees the same scene, another epoch sees it changed, and a
//! larger factor changes more of it (the objects changed at factor 1 are
//! among those changed at factor 2).

use rand_chacha::ChaCha8Rng;
use tdfa_radar::random::uniform;

use crate::config::WorldConfig;

/// What a scatterer belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// A building facade (solid: it occludes).
    Building,
    /// A parked car (solid).
    ParkedCar,
    /// A pole or street light.
    Pole,
    /// A fence.
    Fence,
    /// A tree or hedge (weak; changes between epochs).
    Vegetation,
    /// A skip, barrier or sign on the pavement: never in the databases'
    /// epoch 0, drawn anew (shape, place) in each later epoch.
    Temporary,
}

/// A point reflector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scatterer {
    /// World position (m).
    pub p: [f64; 3],
    /// Radar cross section (dBsm).
    pub rcs_db: f64,
    /// Unit normal on the ground plane of a surface (facades): the return
    /// weakens as the ray leaves the normal.
    pub normal: Option<[f64; 2]>,
    /// What it belongs to.
    pub kind: Kind,
    /// Which object (building, car, ...) it is part of: an object does not
    /// occlude itself.
    pub object: u32,
}

impl Scatterer {
    /// Whether it hides what lies behind it.
    pub fn solid(&self) -> bool {
        matches!(self.kind, Kind::Building | Kind::ParkedCar)
    }
}

/// A polyline on the ground with its arclength.
#[derive(Debug, Clone, PartialEq)]
pub struct Polyline {
    /// Points (m).
    pub points: Vec<[f64; 2]>,
    /// Arclength at each point (m).
    pub s: Vec<f64>,
}

impl Polyline {
    /// From points.
    pub fn new(points: Vec<[f64; 2]>) -> Self {
        let mut s = Vec::with_capacity(points.len());
        let mut acc = 0.0;
        for (i, p) in points.iter().enumerate() {
            if i > 0 {
                let q = points[i - 1];
                acc += ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt();
            }
            s.push(acc);
        }
        Self { points, s }
    }

    /// Total length.
    pub fn length(&self) -> f64 {
        self.s.last().copied().unwrap_or(0.0)
    }

    /// Position and unit tangent at arclength `at` (clamped to the ends).
    pub fn at(&self, at: f64) -> ([f64; 2], [f64; 2]) {
        let n = self.points.len();
        if n < 2 {
            return (self.points.first().copied().unwrap_or([0.0; 2]), [1.0, 0.0]);
        }
        let at = at.clamp(0.0, self.length());
        let i = match self.s.binary_search_by(|v| v.total_cmp(&at)) {
            Ok(i) => i.min(n - 2),
            Err(i) => i.saturating_sub(1).min(n - 2),
        };
        let (a, b) = (self.points[i], self.points[i + 1]);
        let seg = (self.s[i + 1] - self.s[i]).max(1e-9);
        let f = ((at - self.s[i]) / seg).clamp(0.0, 1.0);
        let t = [(b[0] - a[0]) / seg, (b[1] - a[1]) / seg];
        ([a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])], t)
    }

    /// The same line reversed.
    pub fn reversed(&self) -> Self {
        let mut p = self.points.clone();
        p.reverse();
        Self::new(p)
    }
}

/// A street between two intersections.
#[derive(Debug, Clone, PartialEq)]
pub struct Street {
    /// Intersection indices.
    pub ends: [usize; 2],
    /// Its centre line, from `ends[0]` to `ends[1]`.
    pub line: Polyline,
}

/// A parking slot: where a car may stand, by epoch.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Slot {
    id: u64,
    centre: [f64; 2],
    along: [f64; 2],
    /// Away from the street, on the ground.
    outward: [f64; 2],
}

/// A town.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    /// Intersections, `(blocks[0] + 1) * (blocks[1] + 1)`, row-major in y.
    pub nodes: Vec<[f64; 2]>,
    /// Intersections per row.
    pub columns: usize,
    /// Streets.
    pub streets: Vec<Street>,
    /// Building facades as ground-plane segments (for multipath).
    pub facades: Vec<[[f64; 2]; 2]>,
    /// The ego route's centre line: a serpentine over every row of streets.
    pub route: Polyline,
    /// Intersections on the route, as arclengths along it.
    pub route_nodes_s: Vec<f64>,
    persistent: Vec<Scatterer>,
    slots: Vec<Slot>,
    vegetation: Vec<(u64, Scatterer)>,
    parked_car_probability: f64,
    parked_car_change: f64,
    vegetation_change: f64,
    temporary_objects: f64,
}

/// splitmix64: a fixed mixing of ids into well-spread bits.
pub(crate) fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A deterministic uniform in `[0, 1)` from ids.
pub(crate) fn hash01(parts: &[u64]) -> f64 {
    let h = parts
        .iter()
        .fold(0x1234_5678_9ABC_DEF0u64, |acc, &p| mix(acc ^ p));
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// The unit normal to the left of a unit tangent.
pub(crate) fn left_normal(t: [f64; 2]) -> [f64; 2] {
    [-t[1], t[0]]
}

fn offset(p: [f64; 2], n: [f64; 2], d: f64) -> [f64; 2] {
    [p[0] + d * n[0], p[1] + d * n[1]]
}

impl World {
    /// Generates a town.
    pub fn generate(cfg: &WorldConfig, rng: &mut ChaCha8Rng) -> Self {
        let [bx, by] = cfg.blocks;
        let columns = bx + 1;
        let mut nodes = Vec::with_capacity(columns * (by + 1));
        for j in 0..=by {
            for i in 0..=bx {
                nodes.push([
                    i as f64 * cfg.block_size_m
                        + uniform(rng, -cfg.node_jitter_m, cfg.node_jitter_m),
                    j as f64 * cfg.block_size_m
                        + uniform(rng, -cfg.node_jitter_m, cfg.node_jitter_m),
                ]);
            }
        }
        let node = |i: usize, j: usize| j * columns + i;
        let mut streets = Vec::new();
        let mut street_between = std::collections::HashMap::new();
        let mut add = |a: usize, b: usize, rng: &mut ChaCha8Rng, streets: &mut Vec<Street>| {
            let (pa, pb) = (nodes[a], nodes[b]);
            let len = ((pb[0] - pa[0]).powi(2) + (pb[1] - pa[1]).powi(2)).sqrt();
            let t = [(pb[0] - pa[0]) / len, (pb[1] - pa[1]) / len];
            let n = left_normal(t);
            let bend = uniform(rng, -cfg.road_bend_m, cfg.road_bend_m);
            let steps = (len / 2.0).ceil().max(2.0) as usize;
            let points = (0..=steps)
                .map(|k| {
                    let f = k as f64 / steps as f64;
                    let b = bend * (std::f64::consts::PI * f).sin();
                    [
                        pa[0] + f * (pb[0] - pa[0]) + b * n[0],
                        pa[1] + f * (pb[1] - pa[1]) + b * n[1],
                    ]
                })
                .collect();
            street_between.insert((a, b), streets.len());
            streets.push(Street {
                ends: [a, b],
                line: Polyline::new(points),
            });
        };
        for j in 0..=by {
            for i in 0..=bx {
                if i < bx {
                    add(node(i, j), node(i + 1, j), rng, &mut streets);
                }
                if j < by {
                    add(node(i, j), node(i, j + 1), rng, &mut streets);
                }
            }
        }

        // The route: row 0 left to right, up, row 1 right to left, ...
        let mut route_nodes = Vec::new();
        for j in 0..=by {
            let row: Vec<usize> = if j % 2 == 0 {
                (0..=bx).map(|i| node(i, j)).collect()
            } else {
                (0..=bx).rev().map(|i| node(i, j)).collect()
            };
            route_nodes.extend(row);
        }
        let mut route_points: Vec<[f64; 2]> = Vec::new();
        let mut route_nodes_s = Vec::new();
        for w in route_nodes.windows(2) {
            let (a, b) = (w[0], w[1]);
            let line = match (street_between.get(&(a, b)), street_between.get(&(b, a))) {
                (Some(&k), _) => streets[k].line.clone(),
                (None, Some(&k)) => streets[k].line.reversed(),
                (None, None) => Polyline::new(vec![nodes[a], nodes[b]]),
            };
            let start = usize::from(!route_points.is_empty());
            route_points.extend_from_slice(&line.points[start..]);
        }
        let route = Polyline::new(route_points);
        for &n in &route_nodes {
            let p = nodes[n];
            // The arclength of the route point nearest to the node.
            let best = route
                .points
                .iter()
                .enumerate()
                .min_by(|(_, a), (_, b)| {
                    let da = (a[0] - p[0]).powi(2) + (a[1] - p[1]).powi(2);
                    let db = (b[0] - p[0]).powi(2) + (b[1] - p[1]).powi(2);
                    da.total_cmp(&db)
                })
                .map(|(i, _)| route.s[i])
                .unwrap_or(0.0);
            route_nodes_s.push(best);
        }

        let mut world = Self {
            nodes,
            columns,
            streets,
            facades: Vec::new(),
            route,
            route_nodes_s,
            persistent: Vec::new(),
            slots: Vec::new(),
            vegetation: Vec::new(),
            parked_car_probability: cfg.parked_car_probability,
            parked_car_change: cfg.parked_car_change,
            vegetation_change: cfg.vegetation_change,
            temporary_objects: cfg.temporary_objects,
        };
        let streets = world.streets.clone();
        let mut next_id = 0u64;
        for street in &streets {
            for side in [1.0, -1.0] {
                world.furnish(&street.line, side, cfg, rng, &mut next_id);
            }
        }
        world
    }

    /// Buildings, parking slots, poles, fences and trees along one side of a street.
    fn furnish(
        &mut self,
        line: &Polyline,
        side: f64,
        cfg: &WorldConfig,
        rng: &mut ChaCha8Rng,
        id: &mut u64,
    ) {
        let len = line.length();
        let margin = 9.0;
        let frame = |s: f64| {
            let (p, t) = line.at(s);
            (p, t, left_normal(t))
        };
        // Buildings: facades of 12-30 m with gaps.
        let mut s = margin;
        while s < len - margin - 6.0 {
            if uniform(rng, 0.0, 1.0) < cfg.building_probability {
                let width = uniform(rng, 12.0, 30.0).min(len - margin - s);
                let setback = uniform(rng, 9.0, 14.0);
                let height = uniform(rng, 6.0, 15.0);
                let (a, _, na) = frame(s);
                let (b, _, nb) = frame(s + width);
                self.facades
                    .push([offset(a, na, side * setback), offset(b, nb, side * setback)]);
                *id += 1;
                let object = *id as u32;
                let columns = (width / 0.6).floor() as usize;
                for k in 0..=columns {
                    let at = s + k as f64 * width / columns.max(1) as f64;
                    let (p, _, n) = frame(at);
                    let q = offset(p, n, side * setback);
                    let normal = [-side * n[0], -side * n[1]];
                    let corner = k == 0 || k == columns;
                    let mut z = 0.5;
                    let mut row = 0;
                    while z < height {
                        let window = k % 5 == 2 && row % 2 == 1;
                        let rcs = if corner {
                            14.0
                        } else if window {
                            4.0
                        } else {
                            -3.0
                        };
                        self.persistent.push(Scatterer {
                            p: [q[0], q[1], z],
                            rcs_db: rcs + uniform(rng, -2.0, 2.0),
                            normal: (!corner).then_some(normal),
                            kind: Kind::Building,
                            object,
                        });
                        z += 1.5;
                        row += 1;
                    }
                }
                s += width + uniform(rng, 3.0, 10.0);
            } else {
                s += uniform(rng, 8.0, 18.0);
            }
        }
        // Parking slots every 7 m along the kerb.
        let mut s = margin + 1.0;
        while s < len - margin - 1.0 {
            let (p, t, n) = frame(s);
            *id += 1;
            self.slots.push(Slot {
                id: *id,
                centre: offset(p, n, side * (cfg.lane_width_m + 1.2)),
                along: t,
                outward: [side * n[0], side * n[1]],
            });
            s += 7.0;
        }
        // Poles and street lights.
        let mut s = uniform(rng, 3.0, cfg.pole_spacing_m);
        while s < len - 3.0 {
            let (p, _, n) = frame(s);
            let q = offset(p, n, side * 6.5);
            *id += 1;
            for (z, rcs) in [(0.5, 6.0), (2.0, 3.0), (4.0, 3.0), (5.5, 9.0)] {
                self.persistent.push(Scatterer {
                    p: [q[0], q[1], z],
                    rcs_db: rcs,
                    normal: None,
                    kind: Kind::Pole,
                    object: *id as u32,
                });
            }
            s += cfg.pole_spacing_m * uniform(rng, 0.8, 1.2);
        }
        // A fence along part of the side.
        if uniform(rng, 0.0, 1.0) < cfg.fence_probability {
            *id += 1;
            let object = *id as u32;
            let start = uniform(rng, margin, (len * 0.5).max(margin + 1.0));
            let end = (start + uniform(rng, 15.0, 40.0)).min(len - margin);
            let mut s = start;
            while s < end {
                let (p, _, n) = frame(s);
                let q = offset(p, n, side * 6.0);
                self.persistent.push(Scatterer {
                    p: [q[0], q[1], 0.8],
                    rcs_db: -8.0 + uniform(rng, -2.0, 2.0),
                    normal: None,
                    kind: Kind::Fence,
                    object,
                });
                s += 0.7;
            }
        }
        // Trees: a trunk and a canopy of weak scatterers.
        let trees = (cfg.trees_per_100m * len / 100.0).round() as usize;
        for _ in 0..trees {
            let (p, _, n) = frame(uniform(rng, 3.0, (len - 3.0).max(3.5)));
            let c = offset(p, n, side * uniform(rng, 6.8, 8.5));
            *id += 1;
            let object = *id as u32;
            self.vegetation.push((
                *id,
                Scatterer {
                    p: [c[0], c[1], 1.0],
                    rcs_db: -2.0,
                    normal: None,
                    kind: Kind::Vegetation,
                    object,
                },
            ));
            let (cz, r) = (uniform(rng, 3.0, 5.0), uniform(rng, 1.5, 2.5));
            let leaves = uniform(rng, 10.0, 18.0) as usize;
            for _ in 0..leaves {
                *id += 1;
                let a = uniform(rng, 0.0, std::f64::consts::TAU);
                let e = uniform(rng, -1.0, 1.0);
                let rr = r * uniform(rng, 0.5, 1.0);
                let h = (1.0 - e * e).max(0.0).sqrt();
                self.vegetation.push((
                    *id,
                    Scatterer {
                        p: [
                            c[0] + rr * h * a.cos(),
                            c[1] + rr * h * a.sin(),
                            cz + rr * e,
                        ],
                        rcs_db: uniform(rng, -13.0, -5.0),
                        normal: None,
                        kind: Kind::Vegetation,
                        object,
                    },
                ));
            }
        }
    }

    /// The static scene as seen in appearance epoch `epoch` with change
    /// factor `change` (see [`crate::TraversalSpec::change`]): epoch 0 is
    /// the base scene whatever the factor; a later epoch moves a share
    /// `min(1, rate * change)` of the parked cars and the vegetation, and
    /// puts a temporary object on that share of the kerbside sites.
    pub fn static_scatterers(&self, epoch: u32, change: f64) -> Vec<Scatterer> {
        let e = u64::from(epoch);
        let changed = |id: u64, salt: u64, rate: f64| {
            e != 0 && hash01(&[id, salt]) < (rate * change).min(1.0)
        };
        let mut out = self.persistent.clone();
        for slot in &self.slots {
            let key = if changed(slot.id, 1, self.parked_car_change) {
                e
            } else {
                0
            };
            if changed(slot.id, 7, self.temporary_objects) {
                self.push_temporary(slot, e, &mut out);
            }
            if hash01(&[slot.id, 2, key]) >= self.parked_car_probability {
                continue;
            }
            // A car stands in the slot, a little off centre.
            let shift = (hash01(&[slot.id, 3, key]) - 0.5) * 2.0;
            let t = slot.along;
            let n = left_normal(t);
            let c = [slot.centre[0] + shift * t[0], slot.centre[1] + shift * t[1]];
            let (hl, hw) = (2.2, 0.9);
            for (a, b, z, rcs) in [
                (hl, hw, 0.5, 9.0),
                (hl, -hw, 0.5, 9.0),
                (-hl, hw, 0.5, 9.0),
                (-hl, -hw, 0.5, 9.0),
                (1.3, hw, 0.4, 4.0),
                (-1.3, -hw, 0.4, 4.0),
                (0.3, hw * 0.8, 1.4, 1.0),
                (-0.5, -hw * 0.8, 1.4, 1.0),
            ] {
                out.push(Scatterer {
                    p: [c[0] + a * t[0] + b * n[0], c[1] + a * t[1] + b * n[1], z],
                    rcs_db: rcs,
                    normal: None,
                    kind: Kind::ParkedCar,
                    object: slot.id as u32,
                });
            }
        }
        for &(id, s) in &self.vegetation {
            if changed(id, 4, self.vegetation_change) {
                if hash01(&[id, 5, e]) < 0.4 {
                    continue;
                }
                let j = |k: u64| (hash01(&[id, 6 + k, e]) - 0.5) * 0.6;
                out.push(Scatterer {
                    p: [s.p[0] + j(0), s.p[1] + j(1), s.p[2] + j(2)],
                    ..s
                });
            } else {
                out.push(s);
            }
        }
        out
    }

    /// A temporary object of epoch `e` at the pavement behind `slot`: a
    /// skip, a barrier or a sign (by hash), strong and metal.
    fn push_temporary(&self, slot: &Slot, e: u64, out: &mut Vec<Scatterer>) {
        let t = slot.along;
        let n = left_normal(t);
        // 2.2 m further from the street than the car's slot, before the
        // poles (6.5 m from the centre line).
        let along = (hash01(&[slot.id, 8, e]) - 0.5) * 4.0;
        let c = [
            slot.centre[0] + 2.2 * slot.outward[0] + along * t[0],
            slot.centre[1] + 2.2 * slot.outward[1] + along * t[1],
        ];
        let shape: &[(f64, f64, f64, f64)] = match (hash01(&[slot.id, 9, e]) * 3.0) as u32 {
            // A skip: four strong corners and a rim.
            0 => &[
                (1.5, 0.8, 0.6, 12.0),
                (-1.5, 0.8, 0.6, 12.0),
                (1.5, -0.8, 0.6, 12.0),
                (-1.5, -0.8, 0.6, 12.0),
                (0.0, 0.8, 1.1, 6.0),
            ],
            // A barrier along the kerb.
            1 => &[
                (-1.5, 0.0, 0.8, 5.0),
                (-0.5, 0.0, 0.8, 5.0),
                (0.5, 0.0, 0.8, 5.0),
                (1.5, 0.0, 0.8, 5.0),
            ],
            // A sign on a post.
            _ => &[(0.0, 0.0, 0.6, 3.0), (0.0, 0.0, 2.0, 10.0)],
        };
        for &(a, b, z, rcs) in shape {
            out.push(Scatterer {
                p: [c[0] + a * t[0] + b * n[0], c[1] + a * t[1] + b * n[1], z],
                rcs_db: rcs,
                normal: None,
                kind: Kind::Temporary,
                object: (slot.id as u32) ^ 0x8000_0000,
            });
        }
    }

    /// How much scene `b` differs from scene `a` (each an `(epoch,
    /// change)` of [`Self::static_scatterers`]): the scatterers of either
    /// that the other lacks, over `a`'s count.
    pub fn appearance_change(&self, a: (u32, f64), b: (u32, f64)) -> f64 {
        let key = |s: &Scatterer| {
            (
                s.p.map(f64::to_bits),
                s.rcs_db.to_bits(),
                s.kind as u8,
                s.object,
            )
        };
        let set = |(epoch, change): (u32, f64)| {
            self.static_scatterers(epoch, change)
                .iter()
                .map(key)
                .collect::<std::collections::HashSet<_>>()
        };
        let (sa, sb) = (set(a), set(b));
        let differ = sa.symmetric_difference(&sb).count();
        differ as f64 / sa.len().max(1) as f64
    }
}
