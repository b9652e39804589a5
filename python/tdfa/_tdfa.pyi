"""Type stubs of the compiled module (python/src/lib.rs)."""

from os import PathLike
from typing import Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str

_Path = Union[str, PathLike]
# (N, 5): x, y, z, v_r, rcs; float32 or float64, C-contiguous.
_Points = npt.NDArray[Union[np.float32, np.float64]]

class Error(Exception): ...
class RadarError(Error): ...
class DataError(Error): ...
class ModelError(Error): ...
class ConfigError(Error): ...

class EgoVelocity:
    @property
    def velocity(self) -> npt.NDArray[np.float64]: ...
    @property
    def covariance(self) -> npt.NDArray[np.float64]: ...
    @property
    def std(self) -> npt.NDArray[np.float64]: ...
    @property
    def inliers(self) -> npt.NDArray[np.uintp]: ...
    @property
    def inlier_mask(self) -> npt.NDArray[np.bool_]: ...
    @property
    def status(self) -> str: ...
    @property
    def unobservable_axis(self) -> Optional[npt.NDArray[np.float64]]: ...
    @property
    def inlier_ratio(self) -> float: ...
    @property
    def residual_rms_mps(self) -> float: ...
    @property
    def iterations(self) -> int: ...
    @property
    def condition_number(self) -> float: ...
    @property
    def ignored_points(self) -> int: ...
    @property
    def angle_noise_compensated(self) -> bool: ...

class EgoVelocityEstimator:
    def __init__(
        self,
        *,
        inlier_threshold_mps: Optional[float] = None,
        success_probability: Optional[float] = None,
        assumed_outlier_ratio: Optional[float] = None,
        min_iterations: Optional[int] = None,
        max_iterations: Optional[int] = None,
        min_inliers: Optional[int] = None,
        min_inlier_ratio: Optional[float] = None,
    ) -> None: ...
    def estimate(self, points: _Points, *, seed: int = 0, index: int = 0) -> EgoVelocity: ...
    def remove_dynamic_points(
        self, points: _Points, *, seed: int = 0, index: int = 0
    ) -> Tuple[npt.NDArray[np.float32], EgoVelocity, npt.NDArray[np.bool_]]: ...

def remove_dynamic_points(
    points: _Points, estimator: EgoVelocityEstimator, *, seed: int = 0, index: int = 0
) -> Tuple[npt.NDArray[np.float32], EgoVelocity, npt.NDArray[np.bool_]]: ...

class TrackedVelocity:
    @property
    def timestamp(self) -> float: ...
    @property
    def velocity(self) -> npt.NDArray[np.float64]: ...
    @property
    def covariance(self) -> npt.NDArray[np.float64]: ...
    @property
    def event(self) -> str: ...

class EgoVelocityFilter:
    def __init__(
        self,
        *,
        accel_std_mps2: Optional[Sequence[float]] = None,  # (3.0, 1.0, 0.3)
        max_gap_secs: Optional[float] = None,
    ) -> None: ...
    def update(
        self, timestamp: float, estimate: Optional[EgoVelocity]
    ) -> Optional[TrackedVelocity]: ...
    @property
    def counts(self) -> dict[str, int]: ...

def smooth_ego_velocities(
    timestamps: Sequence[float],
    estimates: Sequence[Optional[EgoVelocity]],
    *,
    accel_std_mps2: Optional[Sequence[float]] = None,  # (3.0, 1.0, 0.3)
    max_gap_secs: Optional[float] = None,
) -> list[Optional[TrackedVelocity]]: ...

class Dataset:
    @staticmethod
    def open(path: _Path) -> Dataset: ...
    @property
    def root(self) -> str: ...
    @property
    def name(self) -> str: ...
    @property
    def sequences(self) -> list[str]: ...
    @property
    def train(self) -> list[str]: ...
    @property
    def validation(self) -> list[str]: ...
    @property
    def train_only_scenarios(self) -> list[int]: ...
    @property
    def sensor(self) -> dict[str, Union[str, float]]: ...
    def scan_count(self, name: str) -> int: ...
    def scan(self, name: str, index: int) -> Tuple[npt.NDArray[np.float32], float]: ...
    def scans(self, name: str) -> list[npt.NDArray[np.float32]]: ...
    def timestamps(self, name: str) -> npt.NDArray[np.float64]: ...
    def poses(self, name: str) -> npt.NDArray[np.float64]: ...
    def ego_velocities(self, name: str) -> Optional[npt.NDArray[np.float64]]: ...

def simulate(preset: str, out: _Path, *, seed: Optional[int] = None) -> Dataset: ...
def read_vod_bin(path: _Path) -> npt.NDArray[np.float32]: ...
def synthetic_scan(
    *,
    points: int = 500,
    dynamic_fraction: float = 0.3,
    ego_velocity: Sequence[float] = (10.0, 0.0, 0.0),
    seed: int = 0,
    index: int = 0,
) -> Tuple[npt.NDArray[np.float32], npt.NDArray[np.float64], npt.NDArray[np.bool_]]: ...

class Model:
    @staticmethod
    def load(path: _Path, checkpoint: str = "best") -> Model: ...
    @property
    def frames(self) -> int: ...
    @property
    def descriptor_dim(self) -> int: ...
    def describe(
        self, windows: Sequence[Sequence[Tuple[_Points, float]]], *, seed: int = 0
    ) -> npt.NDArray[np.float32]: ...

class LoopCandidate:
    entry: int
    distance_sq: float
    timestamp: float
    position: Optional[Tuple[float, float, float]]

class LoopClosure:
    entry: int
    distance_sq: float
    relative_pose: Tuple[float, float, float]  # x, y (m), yaw (rad)
    information: list[list[float]]  # 3 x 3, of (x, y, yaw)
    inlier_ratio: float
    candidate_inlier_ratio: float
    rmse_m: float
    score: float
    accepted: bool
    rejection: Optional[str]

class Recognition:
    entry: int
    candidates: list[LoopCandidate]
    front_end_fallbacks: int
    closures: list[LoopClosure]

class PlaceRecognizer:
    def __init__(
        self,
        model: Model,
        *,
        top_k: Optional[int] = None,  # 5
        exclude_recent_secs: Optional[float] = None,  # 30.0
        max_distance_sq: Optional[float] = None,
        cached_pyramid: Optional[bool] = None,  # False
        max_gap_secs: Optional[float] = None,  # 0.5
        verify: bool = False,
        min_score: Optional[float] = None,  # 0.0
        consistency: Optional[int] = None,
        inlier_distance_m: Optional[float] = None,  # 0.35, with verify=True
        max_rmse_m: Optional[float] = None,  # 0.2, with verify=True
        seed: int = 0,
    ) -> None: ...
    def add_scan(
        self,
        points: _Points,
        timestamp: float,
        position: Optional[Sequence[float]] = None,
    ) -> Optional[Recognition]: ...
    def __len__(self) -> int: ...
    @property
    def window_resets(self) -> int: ...
