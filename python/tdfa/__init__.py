"""tdfa: place recognition from sequential 4D radar scans (TDFANet), in Rust.

The radar front end (RANSAC ego-velocity, dynamic point removal, the
sequence filter and smoother), datasets, the trained model and the online
place recogniser, from numpy arrays. Points are ``(N, 5)`` float32 or
float64 arrays of x, y, z (radar frame: x forward, y left, z up, metres),
v_r (range rate, m/s, positive moving away) and RCS. Every error is a
:class:`tdfa.Error` (or a ``ValueError``/``TypeError`` for an array of the
wrong dtype, shape or layout, naming the argument); long calls release the
GIL.
"""

from ._tdfa import (
    ConfigError,
    DataError,
    Dataset,
    EgoVelocity,
    EgoVelocityEstimator,
    EgoVelocityFilter,
    Error,
    LoopCandidate,
    LoopClosure,
    Model,
    ModelError,
    PlaceRecognizer,
    RadarError,
    Recognition,
    TrackedVelocity,
    __version__,
    read_vod_bin,
    remove_dynamic_points,
    simulate,
    smooth_ego_velocities,
    synthetic_scan,
)

__all__ = [
    "ConfigError",
    "DataError",
    "Dataset",
    "EgoVelocity",
    "EgoVelocityEstimator",
    "EgoVelocityFilter",
    "Error",
    "LoopCandidate",
    "LoopClosure",
    "Model",
    "ModelError",
    "PlaceRecognizer",
    "RadarError",
    "Recognition",
    "TrackedVelocity",
    "__version__",
    "read_vod_bin",
    "remove_dynamic_points",
    "simulate",
    "smooth_ego_velocities",
    "synthetic_scan",
]
