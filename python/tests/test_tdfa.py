"""The Python package on the real View-of-Delft samples (skipped where
absent) and on a simulated tiny world: each function, its agreement with
the Rust code, and the typed errors of bad input."""

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import tdfa
from conftest import ROOT, tdfa_bin


def test_estimate_equals_the_rust_estimate_on_every_vod_scan(vod_files):
    est = tdfa.EgoVelocityEstimator()
    for path in vod_files:
        rust = json.loads(
            subprocess.run(
                [str(tdfa_bin()), "ego-velocity", "--format", "vod", "--json", str(path)],
                check=True, capture_output=True, text=True,
            ).stdout.splitlines()[0]
        )
        points = tdfa.read_vod_bin(path)
        assert points.shape == (rust["points"], 5) and points.dtype == np.float32
        # The same stream as the CLI's first file: seed 0, index 0.
        got = est.estimate(points, seed=0, index=0)
        assert np.abs(got.velocity - [rust["vx"], rust["vy"], rust["vz"]]).max() < 1e-9
        assert len(got.inliers) == rust["inliers"]
        # float64 input of the same values gives the same estimate.
        again = est.estimate(points.astype(np.float64))
        assert np.array_equal(again.velocity, got.velocity)


def test_vod_00549_as_the_readme_prints_it(vod_files):
    path = next(p for p in vod_files if p.name == "00549.bin")
    est = tdfa.EgoVelocityEstimator()
    static, e, dynamic = est.remove_dynamic_points(tdfa.read_vod_bin(path))
    assert e.status == "full" and e.unobservable_axis is None
    assert np.allclose(e.velocity, [1.920, 0.033, -0.028], atol=5e-4)
    assert np.allclose(e.std, [0.002, 0.005, 0.020], atol=5e-4)
    assert (len(static), int(dynamic.sum())) == (240, 82)
    assert int(e.inlier_mask.sum()) == 240
    assert e.covariance.shape == (3, 3)
    # The function form is the method.
    static2, _, _ = tdfa.remove_dynamic_points(tdfa.read_vod_bin(path), est)
    assert np.array_equal(static, static2)


def test_the_sequence_filter_and_smoother_beat_single_scans(tiny_world):
    est = tdfa.EgoVelocityEstimator()
    name = tiny_world.sequences[0]
    t = tiny_world.timestamps(name)
    truth = tiny_world.ego_velocities(name)
    estimates = []
    for k, scan in enumerate(tiny_world.scans(name)):
        try:
            estimates.append(est.estimate(scan, seed=1, index=k))
        except tdfa.RadarError:
            estimates.append(None)
    per_scan = [np.linalg.norm(e.velocity - v) for e, v in zip(estimates, truth) if e]
    smoothed = tdfa.smooth_ego_velocities(t, estimates)
    assert len(smoothed) == len(t)
    err = [np.linalg.norm(s.velocity - v) for s, v in zip(smoothed, truth) if s]
    rms = lambda e: float(np.sqrt(np.mean(np.square(e))))
    assert rms(err) < 0.8 * rms(per_scan), (rms(err), rms(per_scan))
    f = tdfa.EgoVelocityFilter(accel_std_mps2=[3.0, 1.0, 0.3])
    online = [f.update(tk, e) for tk, e in zip(t, estimates)]
    assert online[0].event == "started" and f.counts["started"] >= 1
    c = f.counts
    assert c["started"] + c["fused"] + c["rejected"] == sum(e is not None for e in estimates)
    # Time going backwards is the Rust filter's typed error.
    with pytest.raises(tdfa.RadarError, match="times must be finite and increasing"):
        f.update(t[0], estimates[0])


def test_a_simulated_dataset_reads_as_arrays(tiny_world):
    assert tiny_world.sequences == ["1-1", "1-2"]
    assert tiny_world.train == ["1-1"] and tiny_world.validation == []
    assert tiny_world.sensor["max_range_m"] == 70.0
    again = tdfa.Dataset.open(tiny_world.root)
    n = again.scan_count("1-2")
    scans = again.scans("1-2")
    poses = again.poses("1-2")
    assert len(scans) == n and poses.shape == (n, 8)
    assert np.all(np.diff(again.timestamps("1-2")) > 0)
    one, t = again.scan("1-2", 3)
    assert np.array_equal(one, scans[3]) and t == poses[3, 0]
    assert np.allclose(np.linalg.norm(poses[:, 4:], axis=1), 1.0)


def test_the_model_describes_windows_and_the_recogniser_finds_the_revisit(tiny_world, tiny_run):
    model = tdfa.Model.load(tiny_run / "latest.json")
    assert model.frames == 3 and model.descriptor_dim == 256
    scans, t = tiny_world.scans("1-1"), tiny_world.timestamps("1-1")
    windows = [[(scans[k], t[k]) for k in range(i, i + 3)] for i in (0, 10)]
    d = model.describe(windows)
    assert d.shape == (2, 256) and d.dtype == np.float32
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-4)
    assert np.array_equal(model.describe(windows), d)

    rec = tdfa.PlaceRecognizer(model, top_k=5)
    for seq in ("1-1", "1-2"):
        poses = tiny_world.poses(seq)
        hits = queried = 0
        for k, scan in enumerate(tiny_world.scans(seq)[::2]):
            pose = poses[2 * k]
            r = rec.add_scan(scan, pose[0], pose[1:4].tolist())
            if seq == "1-2" and r is not None and r.candidates:
                queried += 1
                near = [np.linalg.norm(np.subtract(c.position, pose[1:4])) for c in r.candidates]
                hits += min(near) < 5.0
    assert len(rec) > 0
    # 1-2's clock starts 1000 s after 1-1's: the window started over once.
    assert rec.window_resets == 1
    # Every 1-2 window is a query against 1-1 (1000 s earlier), and most
    # find the place again within their top 5.
    assert queried > 50 and hits / queried > 0.5, (hits, queried)


def test_the_recogniser_verifies_its_candidates_into_closures(tiny_world, tiny_run):
    model = tdfa.Model.load(tiny_run / "latest.json")
    rec = tdfa.PlaceRecognizer(model, top_k=3, verify=True, consistency=2)
    accepted = 0
    for seq in ("1-1", "1-2"):
        poses = tiny_world.poses(seq)
        for k, scan in enumerate(tiny_world.scans(seq)[::2]):
            pose = poses[2 * k]
            r = rec.add_scan(scan, pose[0], pose[1:4].tolist())
            if r is None:
                continue
            assert len(r.closures) == len(r.candidates)
            for c in r.closures:
                assert isinstance(c, tdfa.LoopClosure)
                assert len(c.relative_pose) == 3 and len(c.information) == 3
                assert (c.rejection is None) == c.accepted
                accepted += c.accepted
            # Accepted first.
            flags = [c.accepted for c in r.closures]
            assert flags == sorted(flags, reverse=True)
    assert accepted > 0
    # Without verification there are none.
    plain = tdfa.PlaceRecognizer(model)
    scans, t = tiny_world.scans("1-1"), tiny_world.timestamps("1-1")
    outs = [plain.add_scan(scans[k], t[k]) for k in range(3)]
    assert outs[-1].closures == []
    with pytest.raises(tdfa.ConfigError):
        tdfa.PlaceRecognizer(model, verify=True, min_score=2.0)
    # The registration's bounds: a tighter RMS bound than any fit reaches
    # accepts nothing; a bad one, or one without verify=True, is refused.
    strict = tdfa.PlaceRecognizer(
        model, top_k=3, verify=True, inlier_distance_m=0.35, max_rmse_m=1e-6
    )
    rejections = []
    for seq in ("1-1", "1-2"):
        poses = tiny_world.poses(seq)
        for k, scan in enumerate(tiny_world.scans(seq)[::2]):
            pose = poses[2 * k]
            r = strict.add_scan(scan, pose[0], pose[1:4].tolist())
            if r is not None:
                rejections += [c.rejection for c in r.closures]
    assert "large_residual" in rejections, rejections
    assert None not in rejections
    for bad in ({"inlier_distance_m": -1.0}, {"max_rmse_m": 0.0}):
        with pytest.raises(tdfa.ConfigError, match="must be positive"):
            tdfa.PlaceRecognizer(model, verify=True, **bad)
    with pytest.raises(tdfa.ConfigError, match="pass verify=True"):
        tdfa.PlaceRecognizer(model, max_rmse_m=0.3)


def test_bad_arrays_and_inputs_raise_typed_errors(tiny_world, tiny_run, tmp_path):
    est = tdfa.EgoVelocityEstimator()
    good, _, _ = tdfa.synthetic_scan(points=100, seed=1)
    with pytest.raises(ValueError, match=r"points: expected shape \(N, 5\).*\(100, 4\)"):
        est.estimate(good[:, :4].copy())
    with pytest.raises(ValueError, match="points: expected shape"):
        est.estimate(good.ravel())
    with pytest.raises(ValueError, match="dtype float32 or float64, got int64"):
        est.estimate(good.astype(np.int64))
    with pytest.raises(ValueError, match="not C-contiguous"):
        est.estimate(np.asfortranarray(good))
    with pytest.raises(TypeError, match="numpy array"):
        est.estimate(good.tolist())
    with pytest.raises(tdfa.RadarError, match="too few usable points"):
        est.estimate(np.zeros((0, 5), np.float32))
    with pytest.raises(tdfa.RadarError, match="too few usable points"):
        est.estimate(np.full((50, 5), np.nan))
    # NaN points are skipped and counted, as in Rust.
    some_nan = good.copy()
    some_nan[:7, 0] = np.nan
    assert est.estimate(some_nan).ignored_points == 7
    rec = tdfa.PlaceRecognizer(tdfa.Model.load(tiny_run / "latest.json"))
    with pytest.raises(ValueError, match="timestamp must be finite"):
        rec.add_scan(good, float("nan"))
    for t in (1.0, 1.1):
        assert rec.add_scan(good, t) is None
    with pytest.raises(tdfa.RadarError, match="times must be finite and increasing"):
        rec.add_scan(good, 1.1)
    r = rec.add_scan(np.zeros((0, 5), np.float32), 1.2)
    assert len(rec) == 1 and r.front_end_fallbacks == 1
    with pytest.raises(tdfa.ConfigError, match="inlier"):
        tdfa.EgoVelocityEstimator(inlier_threshold_mps=-1.0)
    with pytest.raises(tdfa.ConfigError, match="unknown preset"):
        tdfa.simulate("huge", tmp_path / "x")
    with pytest.raises(tdfa.DataError, match="no manifest.toml"):
        tdfa.Dataset.open(tmp_path)
    with pytest.raises(tdfa.DataError):
        tiny_world.scan("9-9", 0)
    with pytest.raises(tdfa.DataError, match="not a VoD|byte|bytes"):
        bad = tmp_path / "bad.bin"
        bad.write_bytes(b"\x00" * 27)
        tdfa.read_vod_bin(bad)
    with pytest.raises(tdfa.DataError, match="best.json: No such file"):
        tdfa.Model.load(tmp_path)
    assert issubclass(tdfa.RadarError, tdfa.Error) and issubclass(tdfa.Error, Exception)


def test_long_calls_release_the_gil(tmp_path):
    ticks = []
    done = threading.Event()

    def count():
        while not done.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    ticker = threading.Thread(target=count)
    ticker.start()
    try:
        start = time.perf_counter()
        tdfa.simulate("demo", tmp_path / "demo")
        end = time.perf_counter()
    finally:
        done.set()
        ticker.join()
    during = [t for t in ticks if start < t < end]
    # The other thread ran all along (a held GIL would stop it).
    assert end - start > 0.2 and len(during) > 50, (end - start, len(during))


def test_the_readme_example_runs(tmp_path):
    readme = (ROOT / "README.md").read_text()
    marker = "<!-- The Python example below is run by python/tests/test_tdfa.py. -->\n```python\n"
    start = readme.index(marker) + len(marker)
    code = readme[start : readme.index("```", start)]
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    assert "static" in out.stdout and "smoothed" in out.stdout, out.stdout


def test_the_ros2_style_example_node(tiny_world, tiny_run):
    sys.path.insert(0, str(ROOT / "python" / "examples"))
    from ros2_node import RadarPlaceNode

    node = RadarPlaceNode(str(tiny_run / "latest.json"))
    for seq in ("1-1", "1-2"):
        poses = tiny_world.poses(seq)
        for k, scan in enumerate(tiny_world.scans(seq)[::3]):
            fields = {f: scan[:, i].copy() for i, f in enumerate(node.fields)}
            node.on_point_cloud(fields, float(poses[3 * k, 0]), poses[3 * k, 1:4].tolist())
    assert len(node.closures) > 20
    # A stamp that goes back is skipped, not a crash.
    assert node.on_point_cloud(fields, 0.0) is None and node.skipped == 1
