//! Rigid transforms between the radar and the body frame, and the ego-velocity
//! taken from one to the other with the lever-arm term.

use crate::ego::{EgoVelocity, Observability};
use crate::error::{Error, Result};
use crate::linalg::{M3, V3, cross3, mat_mul3, mat_vec3, transpose3};

/// A rigid transform `target_from_source`: `p_target = rotation * p_source +
/// translation`. As `body_from_radar`, `translation` is the radar's position
/// in the body frame (metres) and `rotation`'s columns are the radar's axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RigidTransform {
    /// Row-major rotation matrix.
    pub rotation: [[f64; 3]; 3],
    /// Translation in metres.
    pub translation: [f64; 3],
}

impl Default for RigidTransform {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl RigidTransform {
    /// The identity.
    pub const IDENTITY: Self = Self {
        rotation: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        translation: [0.0; 3],
    };

    /// A transform from a rotation and a translation; the rotation must be
    /// orthonormal with determinant +1 to within `1e-3` (calibration files
    /// carry a few digits).
    pub fn new(rotation: [[f64; 3]; 3], translation: [f64; 3]) -> Result<Self> {
        let rrt = mat_mul3(&rotation, &transpose3(&rotation));
        let mut worst: f64 = 0.0;
        for (i, row) in rrt.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                let want = if i == j { 1.0 } else { 0.0 };
                worst = worst.max((v - want).abs());
            }
        }
        if !worst.is_finite() || worst > 1e-3 {
            return Err(Error::InvalidRotation {
                reason: format!("|R R^T - I| reaches {worst:.3e}"),
            });
        }
        let det = crate::linalg::dot3(rotation[0], cross3(rotation[1], rotation[2]));
        if det < 0.0 {
            return Err(Error::InvalidRotation {
                reason: format!("determinant {det:.4} is negative (a reflection)"),
            });
        }
        if translation.iter().any(|v| !v.is_finite()) {
            return Err(Error::InvalidRotation {
                reason: "translation is not finite".into(),
            });
        }
        Ok(Self {
            rotation,
            translation,
        })
    }

    /// From a row-major 4 x 4 homogeneous matrix (the last row is ignored).
    pub fn from_matrix4(m: &[[f64; 4]; 4]) -> Result<Self> {
        let rotation = [0, 1, 2].map(|i| [m[i][0], m[i][1], m[i][2]]);
        Self::new(rotation, [m[0][3], m[1][3], m[2][3]])
    }

    /// `source_from_target`.
    pub fn inverse(&self) -> Self {
        let rt = transpose3(&self.rotation);
        let t = mat_vec3(&rt, self.translation).map(|v| -v);
        Self {
            rotation: rt,
            translation: t,
        }
    }

    /// A point from the source frame into the target frame.
    pub fn transform_point(&self, p: [f64; 3]) -> [f64; 3] {
        let r = mat_vec3(&self.rotation, p);
        [
            r[0] + self.translation[0],
            r[1] + self.translation[1],
            r[2] + self.translation[2],
        ]
    }

    /// A free vector (a velocity) from the source frame into the target frame.
    pub fn rotate_vector(&self, v: [f64; 3]) -> [f64; 3] {
        mat_vec3(&self.rotation, v)
    }
}

fn yaw_omega(yaw_rate_rps: Option<f64>) -> V3 {
    [0.0, 0.0, yaw_rate_rps.unwrap_or(0.0)]
}

/// The body's velocity (body frame) from the radar's velocity (radar frame).
///
/// A radar at `t` on a body turning at `omega` moves with `v_body + omega x t`;
/// so `v_body = R v_radar - omega x t`, with `omega = (0, 0, yaw_rate)` when a
/// yaw rate is given and no lever-arm term otherwise.
pub fn body_velocity_from_radar(
    body_from_radar: &RigidTransform,
    v_radar: [f64; 3],
    yaw_rate_rps: Option<f64>,
) -> [f64; 3] {
    let v = body_from_radar.rotate_vector(v_radar);
    let lever = cross3(yaw_omega(yaw_rate_rps), body_from_radar.translation);
    [v[0] - lever[0], v[1] - lever[1], v[2] - lever[2]]
}

/// The radar's velocity (radar frame) from the body's (body frame): the
/// inverse of [`body_velocity_from_radar`].
pub fn radar_velocity_from_body(
    body_from_radar: &RigidTransform,
    v_body: [f64; 3],
    yaw_rate_rps: Option<f64>,
) -> [f64; 3] {
    let lever = cross3(yaw_omega(yaw_rate_rps), body_from_radar.translation);
    let v = [
        v_body[0] + lever[0],
        v_body[1] + lever[1],
        v_body[2] + lever[2],
    ];
    mat_vec3(&transpose3(&body_from_radar.rotation), v)
}

/// An ego-velocity taken to the body frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyVelocity {
    /// The body's velocity in the body frame (m/s).
    pub velocity: [f64; 3],
    /// Its covariance `R C R^T` (the yaw rate is taken as exact).
    pub covariance: [[f64; 3]; 3],
    /// Observability, with the unobservable axis in the body frame.
    pub observability: Observability,
}

impl EgoVelocity {
    /// This estimate in the body frame, given where the radar sits.
    pub fn to_body(
        &self,
        body_from_radar: &RigidTransform,
        yaw_rate_rps: Option<f64>,
    ) -> BodyVelocity {
        let r: &M3 = &body_from_radar.rotation;
        let covariance = mat_mul3(&mat_mul3(r, &self.covariance), &transpose3(r));
        let observability = match self.observability {
            Observability::Full => Observability::Full,
            Observability::Planar { unobservable_axis } => Observability::Planar {
                unobservable_axis: body_from_radar.rotate_vector(unobservable_axis),
            },
        };
        BodyVelocity {
            velocity: body_velocity_from_radar(body_from_radar, self.velocity, yaw_rate_rps),
            covariance,
            observability,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn yawed(yaw: f64, t: [f64; 3]) -> RigidTransform {
        let (s, c) = yaw.sin_cos();
        RigidTransform::new([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], t).unwrap()
    }

    #[test]
    fn body_and_radar_velocities_round_trip() {
        let tf = yawed(0.7, [3.8, -0.4, 0.5]);
        let v_body = [12.0, 0.3, -0.1];
        for yaw_rate in [None, Some(0.4), Some(-1.2)] {
            let v_radar = radar_velocity_from_body(&tf, v_body, yaw_rate);
            let back = body_velocity_from_radar(&tf, v_radar, yaw_rate);
            for k in 0..3 {
                assert!((back[k] - v_body[k]).abs() < 1e-12, "{back:?}");
            }
        }
    }

    #[test]
    fn lever_arm_adds_omega_cross_t() {
        // A radar 4 m ahead of the body centre, turning left at 0.5 rad/s:
        // it moves 2 m/s to the left more than the body does.
        let tf = yawed(0.0, [4.0, 0.0, 0.0]);
        let v_radar = radar_velocity_from_body(&tf, [10.0, 0.0, 0.0], Some(0.5));
        assert!((v_radar[0] - 10.0).abs() < 1e-12);
        assert!((v_radar[1] - 2.0).abs() < 1e-12);
    }

    #[test]
    fn rejects_non_rotations() {
        let mut r = RigidTransform::IDENTITY.rotation;
        r[0][0] = 1.1;
        assert!(RigidTransform::new(r, [0.0; 3]).is_err());
        let mirror = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]];
        assert!(RigidTransform::new(mirror, [0.0; 3]).is_err());
    }

    #[test]
    fn inverse_undoes_transform() {
        let tf = yawed(-2.0, [1.0, 2.0, 3.0]);
        let p = [0.5, -7.0, 2.0];
        let q = tf.inverse().transform_point(tf.transform_point(p));
        for k in 0..3 {
            assert!((q[k] - p[k]).abs() < 1e-12);
        }
    }
}
