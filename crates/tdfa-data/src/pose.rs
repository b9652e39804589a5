//! Poses: a timestamp, a position and an orientation quaternion.

/// The pose of the body in the world frame at one scan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Time in seconds.
    pub timestamp_secs: f64,
    /// Position in metres (world frame: x east/forward, y left, z up).
    pub position: [f64; 3],
    /// Orientation as a unit quaternion `[qx, qy, qz, qw]` (`world_from_body`).
    pub orientation: [f64; 4],
}

impl Pose {
    /// A pose on the ground plane with a heading (yaw, radians,
    /// counter-clockwise from x).
    pub fn planar(timestamp_secs: f64, x: f64, y: f64, z: f64, yaw: f64) -> Self {
        let (s, c) = (0.5 * yaw).sin_cos();
        Self {
            timestamp_secs,
            position: [x, y, z],
            orientation: [0.0, 0.0, s, c],
        }
    }

    /// The heading: the yaw of the body's x axis in the world frame.
    pub fn yaw(&self) -> f64 {
        let [qx, qy, qz, qw] = self.orientation;
        (2.0 * (qw * qz + qx * qy)).atan2(1.0 - 2.0 * (qy * qy + qz * qz))
    }

    /// Whether every field is finite and the quaternion has unit length
    /// (to 1e-3).
    pub fn is_valid(&self) -> bool {
        let q = self.orientation;
        let n2 = q.iter().map(|v| v * v).sum::<f64>();
        self.timestamp_secs.is_finite()
            && self.position.iter().all(|v| v.is_finite())
            && q.iter().all(|v| v.is_finite())
            && (n2 - 1.0).abs() < 2e-3
    }

    /// Distance between the positions projected on the ground (m).
    pub fn planar_distance(&self, other: &Pose) -> f64 {
        let dx = self.position[0] - other.position[0];
        let dy = self.position[1] - other.position[1];
        (dx * dx + dy * dy).sqrt()
    }
}

/// The absolute difference of two headings, in `[0, pi]`.
pub fn heading_difference(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn planar_pose_round_trips_its_yaw() {
        for yaw in [-3.0, -1.0, 0.0, 0.5, 2.9] {
            let p = Pose::planar(0.0, 1.0, 2.0, 0.0, yaw);
            assert!((p.yaw() - yaw).abs() < 1e-12);
            assert!(p.is_valid());
        }
    }

    #[test]
    fn heading_difference_wraps() {
        assert!((heading_difference(3.1, -3.1) - (std::f64::consts::TAU - 6.2)).abs() < 1e-12);
        assert!(
            (heading_difference(0.0, std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12
        );
    }
}
