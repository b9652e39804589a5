//! Synthetic 4D radar worlds: the built-in data that the demo, the tests and
//! the benchmarks run on, since no public 4D radar place-recognition dataset
//! can be had here.
//!
//! A scenario is a town ([`World`]): a street grid with bent streets and,
//! along them, building facades (strong corners and windows), parked cars,
//! poles and street lights, fences, trees. Parked cars and vegetation change
//! with the appearance epoch of a traversal. Each traversal drives the
//! town's route (forward, or backwards in the other lane) with its own speed
//! profile and stops, among its own cars, cyclists and pedestrians. The
//! radar model ([`SensorConfig`]) gives each reflector a detection
//! probability from RCS / r^4 and incidence, hides what solid objects
//! occlude, adds noise in range, angles, Doppler and RCS, multipath ghosts
//! behind walls, ground clutter and false alarms.
//!
//! [`simulate`] returns every sequence with ground truth: poses, the radar's
//! ego-velocity, per-point [`Label`]s. The same config gives the same bytes
//! on any number of threads.
//!
//! ```
//! let mut cfg = tdfa_sim::SimConfig::tiny();
//! cfg.scenarios[0].traversals.truncate(1);
//! let seqs = tdfa_sim::simulate(&cfg)?;
//! assert_eq!(seqs[0].name, "1-1");
//! assert!(seqs[0].scans.len() > 50);
//! # Ok::<(), tdfa_sim::Error>(())
//! ```

mod config;
pub mod motion;
mod sensor;
pub mod world;

use rayon::prelude::*;
use tdfa_radar::RadarScan;
use tdfa_radar::random::scan_rng;

pub use config::{
    ANGLE_NOISE_FACTOR_RANGE, Direction, DrivingConfig, LONG_INTERVAL_CHANGE, ScenarioSpec,
    SensorConfig, SimConfig, TRAIN_WORLD_TOWNS, TrafficConfig, TraversalSpec,
    VALIDATION_WORLD_TOWNS, WorldConfig,
};
pub use world::World;

/// What a simulated point is (the dataset format's label byte).
pub use tdfa_radar::PointLabel as Label;

/// Errors of the simulator.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Error {
    /// A configuration value out of range.
    #[error("invalid simulation config `{key}`: {reason}")]
    InvalidConfig {
        /// The key.
        key: &'static str,
        /// What is wrong.
        reason: String,
    },
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// The body pose at a scan (on the ground plane).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimPose {
    /// Time (s).
    pub timestamp_secs: f64,
    /// Position (m).
    pub x: f64,
    /// Position (m).
    pub y: f64,
    /// Heading (rad).
    pub yaw: f64,
}

/// One simulated traversal with its ground truth.
#[derive(Debug, Clone, PartialEq)]
pub struct SimSequence {
    /// `scenario-traversal`.
    pub name: String,
    /// The town.
    pub scenario: u32,
    /// The traversal (1 = earliest).
    pub traversal: u32,
    /// Whether its town only trains.
    pub train_only: bool,
    /// The scans (radar frame; the radar sits at the body origin, at the
    /// mounting height, looking forward).
    pub scans: Vec<RadarScan>,
    /// The body pose at each scan.
    pub poses: Vec<SimPose>,
    /// The radar's velocity in its own frame at each scan.
    pub ego_velocity: Vec<[f64; 3]>,
    /// A [`Label`] byte per point per scan.
    pub labels: Vec<Vec<u8>>,
}

fn stream_seed(seed: u64, scenario: u32, traversal: u32) -> u64 {
    world::mix(world::mix(seed ^ u64::from(scenario) << 32) ^ u64::from(traversal))
}

/// The town of `scenario`.
pub fn generate_world(cfg: &SimConfig, scenario: u32) -> World {
    World::generate(
        &cfg.world,
        &mut scan_rng(stream_seed(cfg.seed, scenario, 0), 0),
    )
}

/// Simulates one traversal of `world`.
pub fn simulate_traversal(
    cfg: &SimConfig,
    world: &World,
    scenario: &ScenarioSpec,
    spec: &TraversalSpec,
) -> SimSequence {
    let seed = stream_seed(cfg.seed, scenario.scenario, spec.traversal);
    let mut rng = scan_rng(seed, 0);
    let line = motion::lane_line(world, spec, &cfg.world, &cfg.driving, &mut rng);
    let stops: Vec<f64> = match spec.direction {
        Direction::Forward => world.route_nodes_s.clone(),
        Direction::Reverse => world
            .route_nodes_s
            .iter()
            .map(|s| world.route.length() - s)
            .rev()
            .collect(),
    };
    let track = motion::drive(&line, &stops, &cfg.driving, &mut rng, 0.02);
    let movers = motion::traffic(world, &cfg.traffic, &cfg.world, &mut rng);
    let scene = sensor::SceneIndex::new(world.static_scatterers(spec.epoch, spec.change), 10.0);
    let duration = track.last().map_or(0.0, |s| s.t);
    let period = 1.0 / cfg.sensor.frame_rate_hz;
    let count = (duration / period).floor() as usize;
    // Traversals happen at different times: offset the clock per traversal.
    let t0 = 10_000.0 * f64::from(scenario.scenario) + 1_000.0 * f64::from(spec.traversal);
    let scans: Vec<(sensor::SimScan, motion::EgoState)> = (0..count)
        .into_par_iter()
        .filter_map(|k| {
            let mut rng = scan_rng(seed, k + 1);
            // A little timing jitter, as real radars have.
            let t = k as f64 * period + 0.002 * (world::hash01(&[seed, k as u64]) - 0.5);
            let ego = motion::state_at(&track, t.max(0.0))?;
            let mut scratch = Vec::new();
            let view = sensor::Scene {
                index: &scene,
                facades: &world.facades,
                movers: &movers,
                ego_clearance_m: cfg.traffic.ego_clearance_m,
            };
            let s = sensor::scan(&cfg.sensor, &view, &ego, t0 + ego.t, &mut scratch, &mut rng);
            Some((s, ego))
        })
        .collect();
    let mut out = SimSequence {
        name: format!("{}-{}", scenario.scenario, spec.traversal),
        scenario: scenario.scenario,
        traversal: spec.traversal,
        train_only: scenario.train_only,
        scans: Vec::with_capacity(scans.len()),
        poses: Vec::with_capacity(scans.len()),
        ego_velocity: Vec::with_capacity(scans.len()),
        labels: Vec::with_capacity(scans.len()),
    };
    for (s, ego) in scans {
        out.poses.push(SimPose {
            timestamp_secs: s.scan.timestamp_secs(),
            x: ego.p[0],
            y: ego.p[1],
            yaw: ego.yaw,
        });
        // The radar sits at the body origin looking forward: its velocity
        // in its own frame is the forward speed.
        out.ego_velocity.push([ego.speed, 0.0, 0.0]);
        out.scans.push(s.scan);
        out.labels.push(s.labels);
    }
    out
}

/// Simulates every traversal of every scenario.
pub fn simulate(cfg: &SimConfig) -> Result<Vec<SimSequence>> {
    cfg.validate()?;
    let mut out = Vec::new();
    for scenario in &cfg.scenarios {
        let world = generate_world(cfg, scenario.scenario);
        for spec in &scenario.traversals {
            out.push(simulate_traversal(cfg, &world, scenario, spec));
        }
    }
    Ok(out)
}
