"""A ROS 2-style radar place-recognition node, without ROS.

In a real node, ``RadarPlaceNode.on_point_cloud`` is the subscription
callback of a ``sensor_msgs/PointCloud2`` topic: read its fields as arrays
(``sensor_msgs_py.point_cloud2.read_points(msg, field_names=(...))``) and
pass them with the header stamp. Here the callback takes the arrays
directly, so the class runs (and is tested) anywhere:

    python examples/ros2_node.py RUN_DIR DATASET_DIR

feeds the dataset's scans to the node and prints the loop closures.
"""

import sys
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

import tdfa


class RadarPlaceNode:
    """Ego-velocity (filtered over time) and loop-closure candidates per scan."""

    def __init__(self, run_dir: str, doppler_field: str = "velocity", rcs_field: str = "rcs"):
        self.model = tdfa.Model.load(run_dir)
        self.recognizer = tdfa.PlaceRecognizer(self.model, top_k=5, exclude_recent_secs=30.0)
        self.estimator = tdfa.EgoVelocityEstimator()
        self.filter = tdfa.EgoVelocityFilter()
        self.fields = ("x", "y", "z", doppler_field, rcs_field)
        self.closures: List[Tuple[float, tdfa.LoopCandidate]] = []
        self.skipped = 0

    def on_point_cloud(
        self,
        fields: Dict[str, np.ndarray],
        stamp: float,
        position: Optional[Sequence[float]] = None,
    ) -> Optional[tdfa.Recognition]:
        """The subscription callback: a PointCloud2's fields as 1-D arrays."""
        points = np.ascontiguousarray(
            np.stack([np.asarray(fields[f], dtype=np.float32) for f in self.fields], axis=1)
        )
        try:
            estimate = self.estimator.estimate(points)
        except tdfa.RadarError:
            estimate = None  # too few points or no consensus: the filter predicts
        try:
            self.filter.update(stamp, estimate)
            recognition = self.recognizer.add_scan(points, stamp, position)
        except (tdfa.Error, ValueError):
            self.skipped += 1  # a bad stamp: skip the message, keep the node alive
            return None
        if recognition is not None and recognition.candidates:
            self.closures.append((stamp, recognition.candidates[0]))
        return recognition


def main(run_dir: str, dataset_dir: str) -> None:
    node = RadarPlaceNode(run_dir)
    ds = tdfa.Dataset.open(dataset_dir)
    for name in ds.sequences:
        poses = ds.poses(name)
        for k, scan in enumerate(ds.scans(name)):
            fields = {f: scan[:, i] for i, f in enumerate(node.fields)}
            node.on_point_cloud(fields, float(poses[k, 0]), poses[k, 1:4].tolist())
    for stamp, c in node.closures[:10]:
        print(f"{stamp:.2f} s -> entry {c.entry} at {c.position} (distance^2 {c.distance_sq:.3f})")
    print(f"{len(node.closures)} closures, {node.skipped} messages skipped")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
