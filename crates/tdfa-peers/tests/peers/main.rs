//! Integration tests of tdfa-peers: AutoPlace*'s images, gradients and an
//! overfitting run; the RCS-histogram re-ranking.

#![allow(clippy::unwrap_used)]

mod autoplace;
mod rcs;

use tdfa_radar::{RadarPoint, RadarScan};

/// A xorshift stream of values in [0, 1).
pub struct Stream(u64);

impl Stream {
    /// The stream from `seed`.
    pub fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    /// The next value.
    pub fn draw(&mut self) -> f32 {
        let s = &mut self.0;
        *s ^= *s << 13;
        *s ^= *s >> 7;
        *s ^= *s << 17;
        ((*s >> 11) as f64 / (1u64 << 53) as f64) as f32
    }
}

/// A static scene of `n` scatterers `(x, y, rcs)` ahead of the radar.
pub fn scene(n: usize, seed: u64) -> Vec<[f32; 3]> {
    let mut s = Stream::new(seed);
    (0..n)
        .map(|_| {
            [
                2.0 + 58.0 * s.draw(),
                -30.0 + 60.0 * s.draw(),
                -10.0 + 40.0 * s.draw(),
            ]
        })
        .collect()
}

/// The scan of `scene` from `ahead_m` further forward, each point kept
/// with probability `keep` and moved by up to `jitter_m`.
pub fn scan_of(scene: &[[f32; 3]], ahead_m: f32, keep: f32, jitter_m: f32, seed: u64) -> RadarScan {
    let mut s = Stream::new(seed);
    let points: Vec<RadarPoint> = scene
        .iter()
        .filter_map(|&[x, y, rcs]| {
            let (dx, dy, k) = (s.draw() - 0.5, s.draw() - 0.5, s.draw());
            (k < keep).then_some(RadarPoint {
                x: x - ahead_m + 2.0 * jitter_m * dx,
                y: y + 2.0 * jitter_m * dy,
                z: 0.5,
                v_r: 0.0,
                rcs,
            })
        })
        .collect();
    RadarScan::from_points(&points, f64::from(ahead_m))
}
