"""The Python binding's cost on top of the Rust estimator.

Times `EgoVelocityEstimator.estimate` from Python on the 256 scans of
`cargo bench -p tdfa-radar --bench ego_velocity` (`one_scan/qr`: 500
points, 30 % moving, the same generator, seeds and RANSAC streams, drawn
here through `tdfa.synthetic_scan`) and prints its median beside
criterion's median for the same work, read from
target/criterion/ego_velocity/one_scan/qr/new/estimates.json (run that
bench first, on the same machine, nothing else running):

    cargo bench -p tdfa-radar --bench ego_velocity -- one_scan/qr
    python bench/python_estimate.py

The difference is the binding's overhead: the array's checks and its copy
into the scan's columns, the GIL released and taken again, the result
object.
"""

import json
import math
import statistics
import time
from pathlib import Path

import numpy as np

import tdfa

SCANS = 256
ROOT = Path(__file__).resolve().parents[1]


def scans():
    out = []
    for i in range(SCANS):
        t = float(i)
        v = [3.0 + 12.0 * (0.5 + 0.5 * math.sin(1.3 * t)), math.cos(0.7 * t), 0.2 * math.sin(t)]
        points, _, _ = tdfa.synthetic_scan(points=500, dynamic_fraction=0.3, ego_velocity=v,
                                           seed=2024, index=i)
        out.append(points)
    return out


def main():
    est = tdfa.EgoVelocityEstimator()
    data = scans()
    assert all(p.shape == (500, 5) for p in data)
    per_scan = []
    for _ in range(40):
        start = time.perf_counter()
        for i, p in enumerate(data):
            est.estimate(p, seed=7, index=i)
        per_scan.append((time.perf_counter() - start) / SCANS)
    py = statistics.median(per_scan) * 1e6
    print(f"python estimate, 500 points: median {py:.2f} us a scan over 40 rounds of {SCANS}")
    # The bare call: an empty scan fails at once in Rust, so this is the
    # binding's path (checks, conversion, GIL, an exception) alone.
    empty = np.zeros((0, 5), np.float32)
    calls = []
    for _ in range(20):
        start = time.perf_counter()
        for _ in range(2000):
            try:
                est.estimate(empty)
            except tdfa.RadarError:
                pass
        calls.append((time.perf_counter() - start) / 2000)
    print(f"python call that fails at once (empty scan): median {statistics.median(calls) * 1e6:.2f} us")
    crit = ROOT / "target/criterion/ego_velocity/one_scan/qr/new/estimates.json"
    if crit.is_file():
        rust = json.loads(crit.read_text())["median"]["point_estimate"] / 1e3
        print(f"criterion one_scan/qr: median {rust:.2f} us; binding overhead {py - rust:.2f} us "
              f"({py / rust:.3f}x)")
    else:
        print(f"no {crit}: run `cargo bench -p tdfa-radar --bench ego_velocity -- one_scan/qr` first")


if __name__ == "__main__":
    main()
