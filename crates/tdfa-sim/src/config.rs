//! What a simulation draws: the world, the sensor, the traversals, and the
//! `tiny`, `demo` and `paper` presets.

/// The town: a street grid and what stands along it.
#[derive(Debug, Clone, PartialEq)]
pub struct WorldConfig {
    /// Blocks of the street grid along x and y.
    pub blocks: [usize; 2],
    /// Side of a block (m).
    pub block_size_m: f64,
    /// Random displacement of each intersection (m).
    pub node_jitter_m: f64,
    /// Largest sideways bend of a street (m): streets are not straight.
    pub road_bend_m: f64,
    /// Width of one lane (m); streets have two.
    pub lane_width_m: f64,
    /// Probability that a stretch of street side has a building.
    pub building_probability: f64,
    /// Probability that a parking slot (7 m) holds a car in a given epoch.
    pub parked_car_probability: f64,
    /// Spacing of poles and street lights (m).
    pub pole_spacing_m: f64,
    /// Probability that a street side has a fence.
    pub fence_probability: f64,
    /// Trees per 100 m of street side.
    pub trees_per_100m: f64,
    /// Fraction of vegetation scatterers that change between epochs.
    pub vegetation_change: f64,
    /// Fraction of parked cars that move between epochs (beyond the
    /// probability of any slot being taken).
    pub parked_car_change: f64,
    /// Share of kerbside sites (one per parking slot, on the pavement)
    /// that hold a temporary object (a skip, a barrier, a sign) in a later
    /// epoch's scene; the database epoch (0) has none.
    pub temporary_objects: f64,
}

/// The radar and how it sees.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorConfig {
    /// Half field of view in azimuth (rad).
    pub azimuth_half_fov_rad: f64,
    /// Half field of view in elevation (rad).
    pub elevation_half_fov_rad: f64,
    /// Largest range (m).
    pub max_range_m: f64,
    /// Scans per second.
    pub frame_rate_hz: f64,
    /// Height of the radar above the ground (m).
    pub mount_height_m: f64,
    /// A 0 dBsm target at this range is detected half the time (SNR falls
    /// with r^4).
    pub reference_range_m: f64,
    /// Width of the detection probability's transition (dB).
    pub detection_softness_db: f64,
    /// Noise standard deviations: range (m), azimuth (rad), elevation (rad),
    /// Doppler (m/s), RCS (dB).
    pub range_noise_m: f64,
    /// Azimuth noise (rad).
    pub azimuth_noise_rad: f64,
    /// Elevation noise (rad).
    pub elevation_noise_rad: f64,
    /// The SNR (dB) at which the angle noise is as configured; it scales
    /// with `1 / sqrt(SNR)` around it (clamped to 0.3x-3x).
    pub angle_noise_snr_db: f64,
    /// Doppler noise (m/s).
    pub doppler_noise_mps: f64,
    /// RCS noise (dB).
    pub rcs_noise_db: f64,
    /// Probability that a strong or moving detection also shows a multipath
    /// ghost behind a nearby wall.
    pub ghost_probability: f64,
    /// Mean number of false alarms a scan.
    pub false_alarms_per_scan: f64,
    /// Mean number of ground-clutter returns a scan.
    pub ground_clutter_per_scan: f64,
    /// Azimuth and elevation bin of the occlusion buffer (rad).
    pub occlusion_bin_rad: [f64; 2],
    /// At most this many points a scan (a random subset beyond).
    pub max_points: usize,
}

/// The ego vehicle's driving.
#[derive(Debug, Clone, PartialEq)]
pub struct DrivingConfig {
    /// Cruise speed range (m/s), drawn per traversal.
    pub cruise_speed_mps: [f64; 2],
    /// Speed through turns (m/s).
    pub turn_speed_mps: f64,
    /// Probability of a stop at an intersection.
    pub stop_probability: f64,
    /// Length of a stop (s).
    pub stop_secs: f64,
    /// Largest acceleration and braking (m/s^2).
    pub max_accel_mps2: f64,
    /// Sideways wander of the lane position between traversals (m).
    pub lane_jitter_m: f64,
}

/// Moving road users, per km of the ego route.
#[derive(Debug, Clone, PartialEq)]
pub struct TrafficConfig {
    /// Cars per km of street.
    pub cars_per_km: f64,
    /// Cyclists per km.
    pub cyclists_per_km: f64,
    /// Pedestrians per km.
    pub pedestrians_per_km: f64,
    /// The road users follow their own paths, not the ego vehicle, so
    /// without a rule one in the ego's lane could sit inside it or on its
    /// bumper for many scans and blind the radar (before this rule the
    /// `demo` world's database traversal 1-1 had a road user within 5 m ahead in
    /// 84 of its 406 scans). A road user whose centre lies in the ego's
    /// lane (within 2 m sideways) from 3 m behind the radar to this many
    /// metres ahead is not seen, as if it kept its distance; further ahead
    /// it is, and occludes what is behind it. 0: the rule is off.
    pub ego_clearance_m: f64,
}

/// Which way a traversal drives its scenario's route.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// The route as generated.
    Forward,
    /// The route backwards, in the other lane.
    Reverse,
}

/// One traversal of a scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct TraversalSpec {
    /// Its number within the scenario (1 = earliest: the database).
    pub traversal: u32,
    /// Which way it drives.
    pub direction: Direction,
    /// Appearance epoch: traversals with different epochs see parked cars
    /// moved and vegetation changed.
    pub epoch: u32,
    /// How much of the scene a later epoch changes, as a factor of the
    /// world's rates (`vegetation_change`, `parked_car_change`,
    /// `temporary_objects`, each clamped to 1): 1 for a drive at another
    /// time, 2 or more for a revisit after a long interval. Epoch 0 (the
    /// databases' scene) ignores it.
    pub change: f64,
}

/// One scenario (a town) and its traversals.
#[derive(Debug, Clone, PartialEq)]
pub struct ScenarioSpec {
    /// Its number (the `1` of sequence `1-2`).
    pub scenario: u32,
    /// Its traversals.
    pub traversals: Vec<TraversalSpec>,
    /// Whether it only trains and is never queried.
    pub train_only: bool,
}

/// A whole simulation.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// The preset's name.
    pub name: String,
    /// Everything random derives from this.
    pub seed: u64,
    /// The towns.
    pub world: WorldConfig,
    /// The radar.
    pub sensor: SensorConfig,
    /// The ego vehicle.
    pub driving: DrivingConfig,
    /// Other road users.
    pub traffic: TrafficConfig,
    /// Scenarios and their traversals.
    pub scenarios: Vec<ScenarioSpec>,
    /// Sequences that train (names `scenario-traversal`).
    pub train: Vec<String>,
    /// Sequences of the validation split (the dataset manifest's
    /// `validation`): they pick the best checkpoint and tuned settings,
    /// and are never a test set.
    pub validation: Vec<String>,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            blocks: [2, 2],
            block_size_m: 70.0,
            node_jitter_m: 6.0,
            road_bend_m: 4.0,
            lane_width_m: 3.5,
            building_probability: 0.85,
            parked_car_probability: 0.45,
            pole_spacing_m: 20.0,
            fence_probability: 0.3,
            trees_per_100m: 10.0,
            vegetation_change: 0.35,
            parked_car_change: 0.4,
            temporary_objects: 0.08,
        }
    }
}

/// The angle noise's factor at the SNRs far below and far above
/// [`SensorConfig::angle_noise_snr_db`].
pub const ANGLE_NOISE_FACTOR_RANGE: [f64; 2] = [0.3, 3.0];

impl SensorConfig {
    /// This sensor's angle noise as tdfa-radar's estimator takes it
    /// ([`tdfa_radar::EgoVelocityConfig::angle_noise`]): the SNR of a point
    /// follows from its reported RCS and range as the sensor model draws it.
    pub fn angle_noise(&self) -> tdfa_radar::AngleNoise {
        tdfa_radar::AngleNoise {
            azimuth_rad: self.azimuth_noise_rad,
            elevation_rad: self.elevation_noise_rad,
            snr: Some(tdfa_radar::SnrScaling {
                snr_at_1m_db: 40.0 * self.reference_range_m.log10(),
                reference_snr_db: self.angle_noise_snr_db,
                factor_range: ANGLE_NOISE_FACTOR_RANGE,
            }),
            doppler_mps: self.doppler_noise_mps,
        }
    }
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            azimuth_half_fov_rad: 56f64.to_radians(),
            elevation_half_fov_rad: 15f64.to_radians(),
            max_range_m: 70.0,
            frame_rate_hz: 10.0,
            mount_height_m: 0.6,
            reference_range_m: 55.0,
            detection_softness_db: 3.0,
            range_noise_m: 0.15,
            azimuth_noise_rad: 1f64.to_radians(),
            elevation_noise_rad: 2f64.to_radians(),
            angle_noise_snr_db: 10.0,
            doppler_noise_mps: 0.05,
            rcs_noise_db: 2.0,
            ghost_probability: 0.03,
            false_alarms_per_scan: 6.0,
            ground_clutter_per_scan: 50.0,
            occlusion_bin_rad: [1f64.to_radians(), 2f64.to_radians()],
            max_points: 1000,
        }
    }
}

impl Default for DrivingConfig {
    fn default() -> Self {
        Self {
            cruise_speed_mps: [9.0, 13.0],
            turn_speed_mps: 5.0,
            stop_probability: 0.15,
            stop_secs: 1.5,
            max_accel_mps2: 2.0,
            lane_jitter_m: 0.4,
        }
    }
}

impl Default for TrafficConfig {
    fn default() -> Self {
        Self {
            cars_per_km: 35.0,
            cyclists_per_km: 12.0,
            pedestrians_per_km: 40.0,
            ego_clearance_m: 8.0,
        }
    }
}

/// Towns of the `train` preset by default.
pub const TRAIN_WORLD_TOWNS: u32 = 12;

/// Towns of the `validation` preset by default.
pub const VALIDATION_WORLD_TOWNS: u32 = 4;

/// The change of a revisit after a long interval (the `paper` world's
/// 3-3): twice a drive at another time's.
pub const LONG_INTERVAL_CHANGE: f64 = 2.0;

/// Traversals numbered from 1, each `(direction, epoch, change)`.
fn traversals(specs: &[(Direction, u32, f64)]) -> Vec<TraversalSpec> {
    specs
        .iter()
        .enumerate()
        .map(|(i, &(direction, epoch, change))| TraversalSpec {
            traversal: i as u32 + 1,
            direction,
            epoch,
            change,
        })
        .collect()
}

impl SimConfig {
    /// `scenario-traversal` of every traversal that drives
    /// [`Direction::Reverse`]: the dataset manifest's `reverse`, a stress
    /// set scored in its own column and never in "All".
    pub fn reverse(&self) -> Vec<String> {
        self.scenarios
            .iter()
            .flat_map(|s| {
                s.traversals
                    .iter()
                    .filter(|t| t.direction == Direction::Reverse)
                    .map(move |t| format!("{}-{}", s.scenario, t.traversal))
            })
            .collect()
    }

    /// A preset by name: `tiny`, `demo`, `paper`, `train` (its
    /// [`TRAIN_WORLD_TOWNS`] towns; [`SimConfig::train_world`] for
    /// another count) or `validation` ([`VALIDATION_WORLD_TOWNS`];
    /// [`SimConfig::validation_world`]).
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "tiny" => Some(Self::tiny()),
            "demo" => Some(Self::demo()),
            "paper" => Some(Self::paper()),
            "train" => Some(Self::train_world(TRAIN_WORLD_TOWNS)),
            "validation" => Some(Self::validation_world(VALIDATION_WORLD_TOWNS)),
            _ => None,
        }
    }

    /// A world to train on, never to score: `towns` training-only towns
    /// of the demo's streets and sensor, each driven three times forward
    /// at three appearance epochs, from another seed than every other
    /// preset (so none of its towns is a demo or paper town). Merge it
    /// beside an evaluation world (`tdfa dataset merge OUT EVAL TRAIN
    /// --renumber-scenarios`) to train on many towns while that world's
    /// test towns stay unseen.
    pub fn train_world(towns: u32) -> Self {
        let cfg = Self::towns_world(
            "train",
            9001,
            towns,
            &[
                (Direction::Forward, 0, 1.0),
                (Direction::Forward, 1, 1.0),
                (Direction::Forward, 2, LONG_INTERVAL_CHANGE),
            ],
            true,
        );
        let train = cfg
            .scenarios
            .iter()
            .flat_map(|s| {
                s.traversals
                    .iter()
                    .map(move |t| format!("{}-{}", s.scenario, t.traversal))
            })
            .collect();
        Self { train, ..cfg }
    }

    /// A world to pick checkpoints on, never to train or score on:
    /// `towns` towns of the demo's streets and sensor, each driven twice
    /// forward (x-2 a revisit at another time against the database x-1,
    /// as the demo's test sets are), every x-2 in the validation split,
    /// from a seed of its own (none of its towns is a demo, paper or
    /// train town). Merged beside an evaluation and a training world, its
    /// towns join the validation split (the demo's one town, 5-2, ranks
    /// checkpoints by 202 queries at the shipped model's stride 2), so
    /// that `best` is chosen
    /// on several unseen towns.
    pub fn validation_world(towns: u32) -> Self {
        let cfg = Self::towns_world(
            "validation",
            9002,
            towns,
            &[(Direction::Forward, 0, 1.0), (Direction::Forward, 1, 1.0)],
            false,
        );
        let validation = cfg
            .scenarios
            .iter()
            .map(|s| format!("{}-2", s.scenario))
            .collect();
        Self { validation, ..cfg }
    }

    /// `towns` towns numbered from 1 with the demo's streets, sensor,
    /// driving and traffic, each driven by `specs`; no split yet.
    fn towns_world(
        name: &str,
        seed: u64,
        towns: u32,
        specs: &[(Direction, u32, f64)],
        train_only: bool,
    ) -> Self {
        let each = traversals(specs);
        let scenarios = (1..=towns)
            .map(|s| ScenarioSpec {
                scenario: s,
                traversals: each.clone(),
                train_only,
            })
            .collect();
        Self {
            name: name.into(),
            seed,
            scenarios,
            train: vec![],
            validation: vec![],
            ..Self::demo()
        }
    }

    /// For unit tests: one small town (1 x 1 block), two traversals,
    /// about 200 scans; generated in well under a second.
    pub fn tiny() -> Self {
        Self {
            name: "tiny".into(),
            seed: 7,
            world: WorldConfig {
                blocks: [1, 1],
                block_size_m: 50.0,
                ..WorldConfig::default()
            },
            sensor: SensorConfig::default(),
            driving: DrivingConfig::default(),
            traffic: TrafficConfig::default(),
            scenarios: vec![ScenarioSpec {
                scenario: 1,
                traversals: traversals(&[
                    (Direction::Forward, 0, 1.0),
                    (Direction::Forward, 1, 1.0),
                ]),
                train_only: false,
            }],
            train: vec!["1-1".into()],
            validation: vec![],
        }
    }

    /// The demo: three test towns with three traversals each (the second
    /// forward at another time: the test set; the third the other way
    /// round: the reverse stress set), a training town (4) whose
    /// traversals are never queried, and a validation town (5: 5-2
    /// against 5-1) that picks the best checkpoint, so that recall
    /// measures places the model has never seen and nothing is tuned on
    /// them.
    pub fn demo() -> Self {
        let three = traversals(&[
            (Direction::Forward, 0, 1.0),
            (Direction::Forward, 1, 1.0),
            (Direction::Reverse, 2, 1.0),
        ]);
        let two = traversals(&[(Direction::Forward, 0, 1.0), (Direction::Forward, 1, 1.0)]);
        let mut scenarios: Vec<ScenarioSpec> = (1..=3)
            .map(|s| ScenarioSpec {
                scenario: s,
                traversals: three.clone(),
                train_only: false,
            })
            .collect();
        scenarios.push(ScenarioSpec {
            scenario: 4,
            traversals: three,
            train_only: true,
        });
        scenarios.push(ScenarioSpec {
            scenario: 5,
            traversals: two,
            train_only: false,
        });
        Self {
            name: "demo".into(),
            seed: 2024,
            world: WorldConfig {
                blocks: [2, 1],
                block_size_m: 60.0,
                ..WorldConfig::default()
            },
            sensor: SensorConfig::default(),
            driving: DrivingConfig::default(),
            traffic: TrafficConfig::default(),
            scenarios,
            train: vec!["4-1".into(), "4-2".into(), "4-3".into()],
            validation: vec!["5-2".into()],
        }
    }

    /// The paper's split structure: seven sequences over three scenarios
    /// (1-1, 1-2, 2-1, 2-2, 3-1, 3-2, 3-3); 1-1 trains and is scenario 1's
    /// database; 1-2, 2-2, 3-2 and 3-3 are the test queries, all driven
    /// the database's way; 3-3 revisits after a long interval
    /// ([`LONG_INTERVAL_CHANGE`] times 3-2's change). Beside them a
    /// validation town (4: 4-2 against 4-1) that picks the best
    /// checkpoint and is never scored.
    pub fn paper() -> Self {
        let two = traversals(&[(Direction::Forward, 0, 1.0), (Direction::Forward, 1, 1.0)]);
        let three = traversals(&[
            (Direction::Forward, 0, 1.0),
            (Direction::Forward, 1, 1.0),
            (Direction::Forward, 2, LONG_INTERVAL_CHANGE),
        ]);
        let scenario = |scenario: u32, traversals: &[TraversalSpec]| ScenarioSpec {
            scenario,
            traversals: traversals.to_vec(),
            train_only: false,
        };
        Self {
            name: "paper".into(),
            seed: 1234,
            world: WorldConfig {
                blocks: [3, 2],
                ..WorldConfig::default()
            },
            sensor: SensorConfig::default(),
            driving: DrivingConfig::default(),
            traffic: TrafficConfig::default(),
            scenarios: vec![
                scenario(1, &two),
                scenario(2, &two),
                scenario(3, &three),
                scenario(4, &two),
            ],
            train: vec!["1-1".into()],
            validation: vec!["4-2".into()],
        }
    }

    /// Checks ranges.
    pub fn validate(&self) -> crate::Result<()> {
        let bad = |key: &'static str, reason: &str| {
            Err(crate::Error::InvalidConfig {
                key,
                reason: reason.into(),
            })
        };
        let w = &self.world;
        if w.blocks[0] == 0 || w.blocks[1] == 0 {
            return bad("world.blocks", "must be at least 1 x 1");
        }
        if !(w.block_size_m.is_finite() && w.block_size_m >= 20.0) {
            return bad("world.block_size_m", "must be at least 20 m");
        }
        let s = &self.sensor;
        if !(s.frame_rate_hz.is_finite() && s.frame_rate_hz > 0.0) {
            return bad("sensor.frame_rate_hz", "must be positive");
        }
        if !(s.max_range_m.is_finite() && s.max_range_m > 1.0) {
            return bad("sensor.max_range_m", "must exceed 1 m");
        }
        if !(s.occlusion_bin_rad[0] > 0.0 && s.occlusion_bin_rad[1] > 0.0) {
            return bad("sensor.occlusion_bin_rad", "must be positive");
        }
        let t = &self.traffic;
        if !(t.ego_clearance_m.is_finite() && t.ego_clearance_m >= 0.0) {
            return bad("traffic.ego_clearance_m", "must be finite and not negative");
        }
        let d = &self.driving;
        if !(d.cruise_speed_mps[0] > 0.0 && d.cruise_speed_mps[1] >= d.cruise_speed_mps[0]) {
            return bad(
                "driving.cruise_speed_mps",
                "must be an increasing positive range",
            );
        }
        if !(d.max_accel_mps2 > 0.0 && d.turn_speed_mps > 0.0) {
            return bad(
                "driving.max_accel_mps2",
                "accelerations and turn speed must be positive",
            );
        }
        if self.scenarios.is_empty() {
            return bad("scenarios", "at least one scenario");
        }
        if w.temporary_objects.is_nan() || !(0.0..=1.0).contains(&w.temporary_objects) {
            return bad("world.temporary_objects", "must be a share in [0, 1]");
        }
        let traversals = || self.scenarios.iter().flat_map(|s| &s.traversals);
        if traversals().any(|t| !(t.change.is_finite() && t.change >= 0.0)) {
            return bad(
                "scenarios.traversals.change",
                "must be finite and not negative",
            );
        }
        Ok(())
    }
}
