//! `tdfa` for Python: a thin layer over the facade crate. Arrays come in as
//! numpy arrays (checked for dtype, shape and layout, then copied once into
//! the scan's columns) and go out as numpy arrays that own the Rust
//! vectors; every error is a Python exception with the Rust error's
//! message; long calls release the GIL. There is no logic here that the
//! Rust API lacks.

use std::path::{Path, PathBuf};

use numpy::{PyArray1, PyArray2, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods, ToPyArray};
use pyo3::exceptions::{PyException, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use tdfa::data::{Dataset as RustDataset, formats::vod};
use tdfa::radar::{
    EgoVelocity as RustEgoVelocity, EgoVelocityConfig, EgoVelocityEstimator as RustEstimator,
    EgoVelocityFilter as RustFilter, Observability, RadarScan, TrackConfig, TrackEvent,
    TrackedVelocity as RustTracked, scan_rng,
};

pyo3::create_exception!(
    tdfa,
    Error,
    PyException,
    "Every error of tdfa: the message is the Rust error's."
);
pyo3::create_exception!(
    tdfa,
    RadarError,
    Error,
    "The radar stage: too few points, no consensus, degenerate geometry, bad timestamps."
);
pyo3::create_exception!(
    tdfa,
    DataError,
    Error,
    "A dataset or file that cannot be read or written (the message names the file and offset)."
);
pyo3::create_exception!(
    tdfa,
    ModelError,
    Error,
    "The model: a checkpoint that does not load, inputs it cannot take."
);
pyo3::create_exception!(
    tdfa,
    ConfigError,
    Error,
    "A configuration value that cannot be used (the message names it)."
);

/// The error and its sources, one line (as the `tdfa` command prints them).
fn message(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(&format!(": {s}"));
        source = s.source();
    }
    text
}

fn radar_err(e: tdfa::radar::Error) -> PyErr {
    match e {
        tdfa::radar::Error::InvalidConfig { .. } => ConfigError::new_err(message(&e)),
        e => RadarError::new_err(message(&e)),
    }
}

fn data_err(e: tdfa::data::Error) -> PyErr {
    match e {
        tdfa::data::Error::Radar(r) => radar_err(r),
        e => DataError::new_err(message(&e)),
    }
}

fn tdfa_err(e: tdfa::Error) -> PyErr {
    match e {
        tdfa::Error::Radar(r) => radar_err(r),
        tdfa::Error::Data(d) => data_err(d),
        tdfa::Error::Timestamp { .. } => RadarError::new_err(message(&e)),
        tdfa::Error::Config(_) | tdfa::Error::Sim(_) => ConfigError::new_err(message(&e)),
        e => ModelError::new_err(message(&e)),
    }
}

/// A scan from an `(N, 5)` float32 or float64 array of x, y, z, v_r, rcs
/// (radar frame, metres, m/s; `v_r` positive moving away). `arg` names
/// the argument in errors.
fn scan_from(points: &Bound<'_, PyAny>, timestamp_secs: f64, arg: &str) -> PyResult<RadarScan> {
    if !timestamp_secs.is_finite() {
        return Err(PyValueError::new_err(format!(
            "timestamp must be finite, not {timestamp_secs}"
        )));
    }
    let Ok(untyped) = points.cast::<PyUntypedArray>() else {
        return Err(PyTypeError::new_err(format!(
            "{arg}: expected a numpy array of shape (N, 5), got {}",
            points.get_type().name()?
        )));
    };
    if untyped.ndim() != 2 || untyped.shape()[1] != 5 {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected shape (N, 5) (x, y, z, v_r, rcs), got ({})",
            untyped
                .shape()
                .iter()
                .map(usize::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        )));
    }
    if !untyped.is_c_contiguous() {
        return Err(PyValueError::new_err(format!(
            "{arg}: the array is not C-contiguous; pass np.ascontiguousarray({arg})"
        )));
    }
    // One pass a column over the row-major values: exact-size collects,
    // no per-value branching (this copy is most of the binding's cost).
    fn columns<T: Copy>(s: &[T], f: impl Fn(T) -> f32 + Copy) -> [Vec<f32>; 5] {
        std::array::from_fn(|c| s.iter().skip(c).step_by(5).map(|&v| f(v)).collect())
    }
    let cols = if let Ok(a) = points.cast::<PyArray2<f32>>() {
        let ro = a.readonly();
        let s = ro
            .as_slice()
            .map_err(|e| PyValueError::new_err(format!("{arg}: {e}")))?;
        columns(s, |v| v)
    } else if let Ok(a) = points.cast::<PyArray2<f64>>() {
        let ro = a.readonly();
        let s = ro
            .as_slice()
            .map_err(|e| PyValueError::new_err(format!("{arg}: {e}")))?;
        columns(s, |v| v as f32)
    } else {
        return Err(PyValueError::new_err(format!(
            "{arg}: expected dtype float32 or float64, got {}",
            untyped.dtype()
        )));
    };
    let [x, y, z, v_r, rcs] = cols;
    RadarScan::new(x, y, z, v_r, rcs, timestamp_secs).map_err(radar_err)
}

/// A scan as an `(N, 5)` float32 array.
fn scan_to_array<'py>(py: Python<'py>, scan: &RadarScan) -> Bound<'py, PyArray2<f32>> {
    let n = scan.len();
    let mut flat = Vec::with_capacity(n * 5);
    let cols = [scan.x(), scan.y(), scan.z(), scan.v_r(), scan.rcs()];
    for i in 0..n {
        for c in &cols {
            flat.push(c[i]);
        }
    }
    // A vector of n * 5 values always reshapes to (n, 5).
    numpy::ndarray::Array2::from_shape_vec((n, 5), flat)
        .map(|a| numpy::PyArray2::from_owned_array(py, a))
        .unwrap_or_else(|_| numpy::PyArray2::zeros(py, (0, 5), false))
}

/// A bool array of `n` that is true at `indices`.
fn mask<'py>(py: Python<'py>, n: usize, indices: &[usize]) -> Bound<'py, PyArray1<bool>> {
    let mut m = vec![false; n];
    for &i in indices {
        if let Some(v) = m.get_mut(i) {
            *v = true;
        }
    }
    PyArray1::from_vec(py, m)
}

fn matrix<'py>(py: Python<'py>, m: &[[f64; 3]; 3]) -> Bound<'py, PyArray2<f64>> {
    numpy::ndarray::arr2(m).to_pyarray(py)
}

/// What dynamic point removal returns: the static points, the estimate,
/// a mask of the dynamic points.
type Dpr<'py> = (
    Bound<'py, PyArray2<f32>>,
    EgoVelocity,
    Bound<'py, PyArray1<bool>>,
);

/// A synthetic scan: its points, the true ego-velocity, a mask of the
/// points on moving objects.
type Synthetic<'py> = (
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<bool>>,
);

/// An ego-velocity estimate with the evidence for it.
#[pyclass(module = "tdfa", frozen)]
struct EgoVelocity {
    inner: RustEgoVelocity,
    points: usize,
}

#[pymethods]
impl EgoVelocity {
    /// The radar's velocity in its own frame, m/s: array of 3.
    #[getter]
    fn velocity<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.inner.velocity.to_pyarray(py)
    }
    /// Its 3 x 3 covariance, m^2/s^2 (zero along an unobservable axis).
    #[getter]
    fn covariance<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix(py, &self.inner.covariance)
    }
    /// Standard deviations of the components (the covariance's diagonal).
    #[getter]
    fn std<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        let c = &self.inner.covariance;
        [c[0][0].sqrt(), c[1][1].sqrt(), c[2][2].sqrt()].to_pyarray(py)
    }
    /// Indices of the static points (the inliers), ascending.
    #[getter]
    fn inliers<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<usize>> {
        self.inner.inliers.to_pyarray(py)
    }
    /// One bool a point of the scan: whether it is an inlier (static).
    #[getter]
    fn inlier_mask<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<bool>> {
        mask(py, self.points, &self.inner.inliers)
    }
    /// "full", or "planar" when one axis is not determined.
    #[getter]
    fn status(&self) -> &'static str {
        match self.inner.observability {
            Observability::Full => "full",
            Observability::Planar { .. } => "planar",
        }
    }
    /// The undetermined direction of a planar estimate (None when full).
    #[getter]
    fn unobservable_axis<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray1<f64>>> {
        match self.inner.observability {
            Observability::Full => None,
            Observability::Planar { unobservable_axis } => Some(unobservable_axis.to_pyarray(py)),
        }
    }
    /// Inliers over the usable points.
    #[getter]
    fn inlier_ratio(&self) -> f64 {
        self.inner.inlier_ratio
    }
    /// RMS Doppler residual of the inliers, m/s.
    #[getter]
    fn residual_rms_mps(&self) -> f64 {
        self.inner.residual_rms_mps
    }
    /// RANSAC iterations run.
    #[getter]
    fn iterations(&self) -> usize {
        self.inner.iterations
    }
    /// Condition number of the inliers' direction matrix.
    #[getter]
    fn condition_number(&self) -> f64 {
        self.inner.condition_number
    }
    /// Points skipped as non-finite (NaN, inf) or at zero range.
    #[getter]
    fn ignored_points(&self) -> usize {
        self.inner.ignored_points
    }
    /// Whether the refit corrected for angle noise.
    #[getter]
    fn angle_noise_compensated(&self) -> bool {
        self.inner.angle_noise_compensated
    }
    fn __repr__(&self) -> String {
        let v = self.inner.velocity;
        format!(
            "EgoVelocity(velocity=[{:.4}, {:.4}, {:.4}], status={:?}, inliers={} of {})",
            v[0],
            v[1],
            v[2],
            self.status(),
            self.inner.inliers.len(),
            self.points
        )
    }
}

/// RANSAC ego-velocity estimation with a least-squares refit; the
/// keywords set the fields of tdfa_radar's EgoVelocityConfig.
#[pyclass(module = "tdfa", frozen)]
struct EgoVelocityEstimator {
    inner: RustEstimator,
}

#[pymethods]
impl EgoVelocityEstimator {
    #[new]
    #[pyo3(signature = (*, inlier_threshold_mps=None, success_probability=None, assumed_outlier_ratio=None, min_iterations=None, max_iterations=None, min_inliers=None, min_inlier_ratio=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        inlier_threshold_mps: Option<f64>,
        success_probability: Option<f64>,
        assumed_outlier_ratio: Option<f64>,
        min_iterations: Option<usize>,
        max_iterations: Option<usize>,
        min_inliers: Option<usize>,
        min_inlier_ratio: Option<f64>,
    ) -> PyResult<Self> {
        let d = EgoVelocityConfig::default();
        let cfg = EgoVelocityConfig {
            inlier_threshold_mps: inlier_threshold_mps.unwrap_or(d.inlier_threshold_mps),
            success_probability: success_probability.unwrap_or(d.success_probability),
            assumed_outlier_ratio: assumed_outlier_ratio.unwrap_or(d.assumed_outlier_ratio),
            min_iterations: min_iterations.unwrap_or(d.min_iterations),
            max_iterations: max_iterations.unwrap_or(d.max_iterations),
            min_inliers: min_inliers.unwrap_or(d.min_inliers),
            min_inlier_ratio: min_inlier_ratio.unwrap_or(d.min_inlier_ratio),
            ..d
        };
        Ok(Self {
            inner: RustEstimator::new(cfg).map_err(radar_err)?,
        })
    }

    /// The ego-velocity of one scan, `points` an (N, 5) array of x, y, z,
    /// v_r, rcs. RANSAC draws from the stream (seed, index), as
    /// `tdfa_radar::scan_rng(seed, index)` in Rust.
    #[pyo3(signature = (points, *, seed=0, index=0))]
    fn estimate(
        &self,
        py: Python<'_>,
        points: &Bound<'_, PyAny>,
        seed: u64,
        index: usize,
    ) -> PyResult<EgoVelocity> {
        let scan = scan_from(points, 0.0, "points")?;
        let inner = py
            .detach(|| self.inner.estimate(&scan, &mut scan_rng(seed, index)))
            .map_err(radar_err)?;
        Ok(EgoVelocity {
            inner,
            points: scan.len(),
        })
    }

    /// Dynamic point removal: (the static points as an (M, 5) float32
    /// array, the estimate, a bool mask of the dynamic points).
    #[pyo3(signature = (points, *, seed=0, index=0))]
    fn remove_dynamic_points<'py>(
        &self,
        py: Python<'py>,
        points: &Bound<'py, PyAny>,
        seed: u64,
        index: usize,
    ) -> PyResult<Dpr<'py>> {
        let scan = scan_from(points, 0.0, "points")?;
        let dpr = py
            .detach(|| {
                tdfa::radar::remove_dynamic_points(&scan, &self.inner, &mut scan_rng(seed, index))
            })
            .map_err(radar_err)?;
        let dynamic = mask(py, scan.len(), &dpr.split.dynamic_indices);
        Ok((
            scan_to_array(py, &dpr.static_scan),
            EgoVelocity {
                inner: dpr.ego_velocity,
                points: scan.len(),
            },
            dynamic,
        ))
    }
}

/// `estimator.remove_dynamic_points(points)` as a function.
#[pyfunction]
#[pyo3(signature = (points, estimator, *, seed=0, index=0))]
fn remove_dynamic_points<'py>(
    py: Python<'py>,
    points: &Bound<'py, PyAny>,
    estimator: &EgoVelocityEstimator,
    seed: u64,
    index: usize,
) -> PyResult<Dpr<'py>> {
    estimator.remove_dynamic_points(py, points, seed, index)
}

/// The tracked velocity at one scan.
#[pyclass(module = "tdfa", frozen)]
struct TrackedVelocity {
    inner: RustTracked,
}

#[pymethods]
impl TrackedVelocity {
    /// The scan's time, s.
    #[getter]
    fn timestamp(&self) -> f64 {
        self.inner.timestamp_secs
    }
    /// The radar's velocity in its own frame, m/s.
    #[getter]
    fn velocity<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.inner.velocity.to_pyarray(py)
    }
    /// Its 3 x 3 covariance.
    #[getter]
    fn covariance<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        matrix(py, &self.inner.covariance)
    }
    /// "started", "fused", "rejected" or "predicted".
    #[getter]
    fn event(&self) -> &'static str {
        match self.inner.event {
            TrackEvent::Started { .. } => "started",
            TrackEvent::Fused { .. } => "fused",
            TrackEvent::Rejected { .. } => "rejected",
            TrackEvent::Predicted => "predicted",
        }
    }
    fn __repr__(&self) -> String {
        let v = self.inner.velocity;
        format!(
            "TrackedVelocity(t={}, velocity=[{:.4}, {:.4}, {:.4}], event={:?})",
            self.inner.timestamp_secs,
            v[0],
            v[1],
            v[2],
            self.event()
        )
    }
}

fn track_config(
    accel_std_mps2: Option<[f64; 3]>,
    max_gap_secs: Option<f64>,
) -> PyResult<TrackConfig> {
    let d = TrackConfig::default();
    let cfg = TrackConfig {
        accel_std_mps2: accel_std_mps2.unwrap_or(d.accel_std_mps2),
        max_gap_secs: max_gap_secs.unwrap_or(d.max_gap_secs),
        ..d
    };
    cfg.validate().map_err(radar_err)?;
    Ok(cfg)
}

/// The online ego-velocity Kalman filter: feed it each scan's time and
/// estimate (None where the estimator failed), in time order.
#[pyclass(module = "tdfa")]
struct EgoVelocityFilter {
    inner: RustFilter,
}

#[pymethods]
impl EgoVelocityFilter {
    #[new]
    #[pyo3(signature = (*, accel_std_mps2=None, max_gap_secs=None))]
    fn new(accel_std_mps2: Option<[f64; 3]>, max_gap_secs: Option<f64>) -> PyResult<Self> {
        Ok(Self {
            inner: RustFilter::new(track_config(accel_std_mps2, max_gap_secs)?)
                .map_err(radar_err)?,
        })
    }

    /// One step; None when there is neither an estimate nor a track.
    #[pyo3(signature = (timestamp, estimate))]
    fn update(
        &mut self,
        timestamp: f64,
        estimate: Option<PyRef<'_, EgoVelocity>>,
    ) -> PyResult<Option<TrackedVelocity>> {
        let e = estimate.as_ref().map(|e| &e.inner);
        let out = self.inner.update(timestamp, e).map_err(radar_err)?;
        Ok(out.map(|inner| TrackedVelocity { inner }))
    }

    /// How many steps of each kind it has seen.
    #[getter]
    fn counts<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        counts_dict(py, self.inner.counts())
    }
}

fn counts_dict<'py>(py: Python<'py>, c: tdfa::radar::TrackCounts) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("fused", c.fused)?;
    d.set_item("started", c.started)?;
    d.set_item("rejected", c.rejected)?;
    d.set_item("predicted", c.predicted)?;
    d.set_item("untracked", c.untracked)?;
    Ok(d)
}

/// Offline smoothing of a sequence (the filter forwards, then
/// Rauch-Tung-Striebel backwards): one entry a scan, None where untracked.
#[pyfunction]
#[pyo3(signature = (timestamps, estimates, *, accel_std_mps2=None, max_gap_secs=None))]
fn smooth_ego_velocities(
    py: Python<'_>,
    timestamps: Vec<f64>,
    estimates: Vec<Option<PyRef<'_, EgoVelocity>>>,
    accel_std_mps2: Option<[f64; 3]>,
    max_gap_secs: Option<f64>,
) -> PyResult<Vec<Option<TrackedVelocity>>> {
    if timestamps.len() != estimates.len() {
        return Err(PyValueError::new_err(format!(
            "{} timestamps for {} estimates",
            timestamps.len(),
            estimates.len()
        )));
    }
    let cfg = track_config(accel_std_mps2, max_gap_secs)?;
    let inner: Vec<Option<RustEgoVelocity>> = estimates
        .iter()
        .map(|e| e.as_ref().map(|e| e.inner.clone()))
        .collect();
    let track = py
        .detach(|| {
            tdfa::radar::smooth_ego_velocities(
                &cfg,
                timestamps
                    .iter()
                    .copied()
                    .zip(inner.iter().map(Option::as_ref)),
            )
        })
        .map_err(radar_err)?;
    Ok(track
        .steps
        .into_iter()
        .map(|s| s.map(|inner| TrackedVelocity { inner }))
        .collect())
}

/// A tdfa dataset folder (docs/dataset-format.md).
#[pyclass(module = "tdfa", frozen)]
struct Dataset {
    inner: RustDataset,
}

#[pymethods]
impl Dataset {
    /// Opens the dataset at `path`.
    #[staticmethod]
    fn open(py: Python<'_>, path: PathBuf) -> PyResult<Self> {
        let inner = py.detach(|| RustDataset::open(&path)).map_err(data_err)?;
        Ok(Self { inner })
    }
    /// The folder.
    #[getter]
    fn root(&self) -> PathBuf {
        self.inner.root().to_path_buf()
    }
    /// Its name.
    #[getter]
    fn name(&self) -> String {
        self.inner.manifest().name.clone()
    }
    /// The sequence names, in manifest order.
    #[getter]
    fn sequences(&self) -> Vec<String> {
        self.inner
            .manifest()
            .sequences
            .iter()
            .map(|s| s.name.clone())
            .collect()
    }
    /// The training sequences.
    #[getter]
    fn train(&self) -> Vec<String> {
        self.inner.manifest().train.clone()
    }
    /// The validation split.
    #[getter]
    fn validation(&self) -> Vec<String> {
        self.inner.manifest().validation.clone()
    }
    /// Scenarios never queried.
    #[getter]
    fn train_only_scenarios(&self) -> Vec<u32> {
        self.inner.manifest().train_only_scenarios.clone()
    }
    /// The sensor: name, azimuth_fov_deg, elevation_fov_deg, max_range_m.
    #[getter]
    fn sensor<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = &self.inner.manifest().sensor;
        let d = PyDict::new(py);
        d.set_item("name", &s.name)?;
        d.set_item("azimuth_fov_deg", s.azimuth_fov_deg)?;
        d.set_item("elevation_fov_deg", s.elevation_fov_deg)?;
        d.set_item("max_range_m", s.max_range_m)?;
        Ok(d)
    }
    /// Scans in sequence `name`.
    fn scan_count(&self, name: &str) -> PyResult<usize> {
        Ok(self
            .inner
            .manifest()
            .sequence(name)
            .map_err(data_err)?
            .scans)
    }
    /// Scan `index` of sequence `name`: (an (N, 5) float32 array, its time).
    fn scan<'py>(
        &self,
        py: Python<'py>,
        name: &str,
        index: usize,
    ) -> PyResult<(Bound<'py, PyArray2<f32>>, f64)> {
        let stored = py
            .detach(|| {
                let mut file = self.inner.scan_file(name)?;
                file.read_scan(index)
            })
            .map_err(data_err)?;
        Ok((
            scan_to_array(py, &stored.scan),
            stored.scan.timestamp_secs(),
        ))
    }
    /// Every scan of sequence `name` as (N, 5) float32 arrays.
    fn scans<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Vec<Bound<'py, PyArray2<f32>>>> {
        let seq = py
            .detach(|| self.inner.read_sequence(name))
            .map_err(data_err)?;
        Ok(seq.scans.iter().map(|s| scan_to_array(py, s)).collect())
    }
    /// The times of sequence `name`'s poses (one a scan, at its time), s;
    /// its scans are not read.
    fn timestamps<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let poses = py.detach(|| self.inner.poses(name)).map_err(data_err)?;
        let t: Vec<f64> = poses.iter().map(|p| p.timestamp_secs).collect();
        Ok(PyArray1::from_vec(py, t))
    }
    /// The ground-truth ego-velocities of sequence `name` as an (N, 3)
    /// array (radar frame, m/s), or None where the dataset has none.
    fn ego_velocities<'py>(
        &self,
        py: Python<'py>,
        name: &str,
    ) -> PyResult<Option<Bound<'py, PyArray2<f64>>>> {
        let v = py
            .detach(|| self.inner.ego_velocities(name))
            .map_err(data_err)?;
        Ok(v.map(|v| numpy::ndarray::Array2::from(v).to_pyarray(py)))
    }
    /// The poses of sequence `name` as an (N, 8) array: t, x, y, z, qx,
    /// qy, qz, qw (world_from_body, metres).
    fn poses<'py>(&self, py: Python<'py>, name: &str) -> PyResult<Bound<'py, PyArray2<f64>>> {
        let poses = py.detach(|| self.inner.poses(name)).map_err(data_err)?;
        let rows: Vec<[f64; 8]> = poses
            .iter()
            .map(|p| {
                let [x, y, z] = p.position;
                let [qx, qy, qz, qw] = p.orientation;
                [p.timestamp_secs, x, y, z, qx, qy, qz, qw]
            })
            .collect();
        Ok(numpy::ndarray::Array2::from(rows).to_pyarray(py))
    }
    fn __repr__(&self) -> String {
        format!(
            "Dataset({:?}, {} sequences)",
            self.inner.root(),
            self.inner.manifest().sequences.len()
        )
    }
}

/// Simulates a preset world (tiny, demo, paper) into the folder `out`.
#[pyfunction]
#[pyo3(signature = (preset, out, *, seed=None))]
fn simulate(py: Python<'_>, preset: &str, out: PathBuf, seed: Option<u64>) -> PyResult<Dataset> {
    let Some(mut cfg) = tdfa::sim::SimConfig::preset(preset) else {
        return Err(ConfigError::new_err(format!(
            "unknown preset `{preset}` (tiny, demo, paper)"
        )));
    };
    if let Some(s) = seed {
        cfg.seed = s;
    }
    let inner = py
        .detach(|| tdfa::write_simulated_dataset(&cfg, &out))
        .map_err(tdfa_err)?;
    Ok(Dataset { inner })
}

/// A View-of-Delft radar `.bin` (N x 7 float32) as an (N, 5) float32
/// array of x, y, z, v_r, rcs.
#[pyfunction]
fn read_vod_bin<'py>(py: Python<'py>, path: PathBuf) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let scan = py
        .detach(|| vod::read_radar_bin(&path, 0.0))
        .map_err(data_err)?;
    Ok(scan_to_array(py, &scan.scan))
}

/// A synthetic scan (tdfa_radar::synthetic, the scans of the Rust
/// benchmarks): (an (N, 5) float32 array, the true ego-velocity, a bool
/// mask of the points on moving objects), drawn from the stream (seed,
/// index).
#[pyfunction]
#[pyo3(signature = (*, points=500, dynamic_fraction=0.3, ego_velocity=[10.0, 0.0, 0.0], seed=0, index=0))]
fn synthetic_scan<'py>(
    py: Python<'py>,
    points: usize,
    dynamic_fraction: f64,
    ego_velocity: [f64; 3],
    seed: u64,
    index: usize,
) -> Synthetic<'py> {
    let cfg = tdfa::radar::synthetic::SyntheticScanConfig {
        points,
        dynamic_fraction,
        ego_velocity,
        ..Default::default()
    };
    let s = tdfa::radar::synthetic::synthetic_scan(&cfg, &mut scan_rng(seed, index));
    (
        scan_to_array(py, &s.scan),
        s.ego_velocity.to_pyarray(py),
        PyArray1::from_vec(py, s.is_dynamic),
    )
}

/// A trained TDFANet from a run folder's checkpoint.
#[pyclass(module = "tdfa", frozen)]
struct Model {
    inner: tdfa::Describer,
}

/// The run folder and checkpoint name of `path`: a run folder (with
/// `checkpoint`), or one of a checkpoint's files (`run/best.json`).
fn checkpoint_of(path: &Path, checkpoint: &str) -> (PathBuf, String) {
    if path.is_file() {
        let stem = path
            .file_stem()
            .map_or(checkpoint.to_string(), |s| s.to_string_lossy().into_owned());
        let dir = path.parent().unwrap_or(Path::new(".")).to_path_buf();
        return (dir, stem);
    }
    (path.to_path_buf(), checkpoint.to_string())
}

#[pymethods]
impl Model {
    /// Loads `path`: a run folder (its `checkpoint`, default best) or a
    /// checkpoint's file.
    #[staticmethod]
    #[pyo3(signature = (path, checkpoint="best"))]
    fn load(py: Python<'_>, path: PathBuf, checkpoint: &str) -> PyResult<Self> {
        let (dir, name) = checkpoint_of(&path, checkpoint);
        let inner = py
            .detach(|| tdfa::Describer::from_checkpoint(&dir, &name))
            .map_err(tdfa_err)?;
        Ok(Self { inner })
    }
    /// Scans a window takes (K).
    #[getter]
    fn frames(&self) -> usize {
        self.inner.net().config().frames
    }
    /// The descriptor's length.
    #[getter]
    fn descriptor_dim(&self) -> usize {
        self.inner.net().config().descriptor_dim()
    }
    /// The descriptors (B, dim) of B windows, each a list of K (points,
    /// timestamp) pairs, oldest first; each scan goes through the front
    /// end (ego-velocity, dynamic point removal) with RANSAC drawn from
    /// (seed, its place in the window).
    #[pyo3(signature = (windows, *, seed=0))]
    fn describe<'py>(
        &self,
        py: Python<'py>,
        windows: Vec<Vec<(Bound<'py, PyAny>, f64)>>,
        seed: u64,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        let mut scans: Vec<Vec<RadarScan>> = Vec::with_capacity(windows.len());
        for (w, window) in windows.iter().enumerate() {
            let mut s = Vec::with_capacity(window.len());
            for (k, (points, t)) in window.iter().enumerate() {
                s.push(scan_from(points, *t, &format!("windows[{w}][{k}]"))?);
            }
            scans.push(s);
        }
        let net = self.inner.net();
        let dim = self.descriptor_dim();
        let d = py
            .detach(|| -> tdfa::Result<Vec<f32>> {
                let fronts: Vec<Vec<tdfa::FrontEnd>> = scans
                    .iter()
                    .map(|w| {
                        w.iter()
                            .enumerate()
                            .map(|(k, s)| net.front_end(s, &mut scan_rng(seed, k)))
                            .collect()
                    })
                    .collect();
                Ok(net
                    .describe(&fronts, None)?
                    .flatten_all()?
                    .to_vec1::<f32>()?)
            })
            .map_err(tdfa_err)?;
        let rows = d.len() / dim.max(1);
        numpy::ndarray::Array2::from_shape_vec((rows, dim), d)
            .map(|a| PyArray2::from_owned_array(py, a))
            .map_err(|e| ModelError::new_err(e.to_string()))
    }
}

/// A loop-closure candidate: an earlier place that looks like this one.
#[pyclass(module = "tdfa", frozen, get_all)]
struct LoopCandidate {
    /// Its entry in the recogniser's database.
    entry: usize,
    /// Squared descriptor distance.
    distance_sq: f32,
    /// Its scan's time, s.
    timestamp: f64,
    /// Its position, if one was given with its scan.
    position: Option<[f64; 3]>,
}

#[pymethods]
impl LoopCandidate {
    fn __repr__(&self) -> String {
        format!(
            "LoopCandidate(entry={}, distance_sq={:.4}, timestamp={}, position={:?})",
            self.entry, self.distance_sq, self.timestamp, self.position
        )
    }
}

/// A verified candidate: the query's newest scan in the candidate's frame
/// and whether it is a closure.
#[pyclass(module = "tdfa", frozen, get_all)]
struct LoopClosure {
    /// The candidate's entry.
    entry: usize,
    /// Squared descriptor distance.
    distance_sq: f32,
    /// (x, y, yaw): metres and radians; z, roll and pitch are zero.
    relative_pose: (f64, f64, f64),
    /// Information matrix of (x, y, yaw), 3 x 3 rows.
    information: [[f64; 3]; 3],
    /// The query's and the candidate's inlier shares.
    inlier_ratio: f64,
    candidate_inlier_ratio: f64,
    /// RMS residual of the inliers, m.
    rmse_m: f64,
    /// The score it was ranked and accepted by.
    score: f64,
    /// Whether it is a closure.
    accepted: bool,
    /// Why not, when not ("low_overlap", "low_score", "inconsistent", ...).
    rejection: Option<String>,
}

#[pymethods]
impl LoopClosure {
    fn __repr__(&self) -> String {
        let (x, y, yaw) = self.relative_pose;
        format!(
            "LoopClosure(entry={}, accepted={}, score={:.3}, relative_pose=({x:.3}, {y:.3}, {yaw:.4}), rejection={:?})",
            self.entry, self.accepted, self.score, self.rejection
        )
    }
}

impl LoopClosure {
    fn of(c: &tdfa::closure::LoopClosure) -> Self {
        let r = c.relative_pose;
        Self {
            entry: c.entry,
            distance_sq: c.distance_sq,
            relative_pose: (r.x, r.y, r.yaw),
            information: c.information,
            inlier_ratio: c.inlier_ratio,
            candidate_inlier_ratio: c.candidate_inlier_ratio,
            rmse_m: c.rmse_m,
            score: c.score,
            accepted: c.accepted,
            rejection: c.rejection.map(|r| r.name().to_string()),
        }
    }
}

/// What one scan gave: its new entry and the candidates, nearest first.
#[pyclass(module = "tdfa", frozen, get_all)]
struct Recognition {
    /// The entry this scan's window was inserted as.
    entry: usize,
    /// The candidates, nearest first.
    candidates: Vec<Py<LoopCandidate>>,
    /// Scans of the window whose front end fell back (no ego-velocity):
    /// a caller may skip such windows.
    front_end_fallbacks: usize,
    /// With `verify=True`: the verified candidates, accepted first.
    closures: Vec<Py<LoopClosure>>,
}

/// Online loop-closure detection, one scan at a time.
#[pyclass(module = "tdfa")]
struct PlaceRecognizer {
    inner: tdfa::PlaceRecognizer,
}

#[pymethods]
impl PlaceRecognizer {
    #[new]
    /// Unset keywords take `tdfa::RecognizerConfig`'s defaults (top 5,
    /// 30 s excluded as recent, no distance bound, the exact pyramid, a
    /// 0.5 s gap, no verification). `verify=True` registers each scan's
    /// candidates (tdfa-verify's defaults) and returns their closures,
    /// accepted at `min_score` (0: whatever the fit accepts; calibrate it
    /// with `tdfa map build --verify` or `tdfa eval --verify`), held to
    /// sequence consistency over the last `consistency` scans if given.
    /// `inlier_distance_m` and `max_rmse_m` set the registration's inlier
    /// distance and its bound on the inliers' RMS residual (tdfa-verify's
    /// defaults otherwise, as `tdfa eval --inlier-distance-m
    /// --max-rmse-m` takes them); either without `verify=True` is a
    /// `ConfigError`, not a setting silently ignored.
    #[pyo3(signature = (model, *, top_k=None, exclude_recent_secs=None, max_distance_sq=None, cached_pyramid=None, max_gap_secs=None, verify=false, min_score=None, consistency=None, inlier_distance_m=None, max_rmse_m=None, seed=0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        model: &Model,
        top_k: Option<usize>,
        exclude_recent_secs: Option<f64>,
        max_distance_sq: Option<f32>,
        cached_pyramid: Option<bool>,
        max_gap_secs: Option<f64>,
        verify: bool,
        min_score: Option<f64>,
        consistency: Option<usize>,
        inlier_distance_m: Option<f64>,
        max_rmse_m: Option<f64>,
        seed: u64,
    ) -> PyResult<Self> {
        if !verify && (inlier_distance_m.is_some() || max_rmse_m.is_some()) {
            return Err(ConfigError::new_err(
                "inlier_distance_m and max_rmse_m set the verification: pass verify=True with them",
            ));
        }
        let d = tdfa::RecognizerConfig::default();
        let v = tdfa::verify::VerifyConfig::default();
        let verify_cfg = tdfa::verify::VerifyConfig {
            inlier_distance_m: inlier_distance_m.unwrap_or(v.inlier_distance_m),
            max_rmse_m: max_rmse_m.unwrap_or(v.max_rmse_m),
            ..v
        };
        let cfg = tdfa::RecognizerConfig {
            top_k: top_k.unwrap_or(d.top_k),
            exclude_recent_secs: exclude_recent_secs.unwrap_or(d.exclude_recent_secs),
            max_distance_sq: max_distance_sq.or(d.max_distance_sq),
            cached_pyramid: cached_pyramid.unwrap_or(d.cached_pyramid),
            max_gap_secs: max_gap_secs.unwrap_or(d.max_gap_secs),
            verify: verify.then_some(verify_cfg),
            closures: tdfa::closure::ClosureConfig {
                min_score: min_score.unwrap_or(d.closures.min_score),
                ..d.closures
            },
            consistency,
            ..d
        };
        let inner = tdfa::PlaceRecognizer::new(model.inner.net().clone(), cfg, scan_rng(seed, 0))
            .map_err(tdfa_err)?;
        Ok(Self { inner })
    }

    /// Feeds one scan (an (N, 5) array) at `timestamp` (s), with its
    /// position if known: None until K scans have arrived, then the
    /// window's new entry and candidates.
    #[pyo3(signature = (points, timestamp, position=None))]
    fn add_scan(
        &mut self,
        py: Python<'_>,
        points: &Bound<'_, PyAny>,
        timestamp: f64,
        position: Option<[f64; 3]>,
    ) -> PyResult<Option<Recognition>> {
        let scan = scan_from(points, timestamp, "points")?;
        let inner = &mut self.inner;
        let got = py
            .detach(|| inner.push(&scan, position))
            .map_err(tdfa_err)?;
        let Some(r) = got else { return Ok(None) };
        let candidates = r
            .candidates
            .iter()
            .map(|c| {
                Py::new(
                    py,
                    LoopCandidate {
                        entry: c.entry,
                        distance_sq: c.distance_sq,
                        timestamp: c.timestamp_secs,
                        position: c.position,
                    },
                )
            })
            .collect::<PyResult<Vec<_>>>()?;
        let closures = r
            .closures
            .iter()
            .map(|c| Py::new(py, LoopClosure::of(c)))
            .collect::<PyResult<Vec<_>>>()?;
        Ok(Some(Recognition {
            entry: r.entry,
            candidates,
            front_end_fallbacks: r.front_end_fallbacks,
            closures,
        }))
    }

    fn __len__(&self) -> usize {
        self.inner.len()
    }

    /// How many times a gap in the scans' times started the window over.
    #[getter]
    fn window_resets(&self) -> usize {
        self.inner.window_resets()
    }
}

#[pymodule]
fn _tdfa(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("Error", py.get_type::<Error>())?;
    m.add("RadarError", py.get_type::<RadarError>())?;
    m.add("DataError", py.get_type::<DataError>())?;
    m.add("ModelError", py.get_type::<ModelError>())?;
    m.add("ConfigError", py.get_type::<ConfigError>())?;
    m.add_class::<EgoVelocity>()?;
    m.add_class::<EgoVelocityEstimator>()?;
    m.add_class::<TrackedVelocity>()?;
    m.add_class::<EgoVelocityFilter>()?;
    m.add_class::<Dataset>()?;
    m.add_class::<Model>()?;
    m.add_class::<LoopCandidate>()?;
    m.add_class::<LoopClosure>()?;
    m.add_class::<Recognition>()?;
    m.add_class::<PlaceRecognizer>()?;
    m.add_function(wrap_pyfunction!(remove_dynamic_points, m)?)?;
    m.add_function(wrap_pyfunction!(smooth_ego_velocities, m)?)?;
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    m.add_function(wrap_pyfunction!(read_vod_bin, m)?)?;
    m.add_function(wrap_pyfunction!(synthetic_scan, m)?)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
