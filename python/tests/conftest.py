"""Shared fixtures: the repository's paths, the real samples, a simulated
tiny world and a run trained on it one step by the `tdfa` binary."""

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
REAL = Path(os.environ.get("TDFA_REAL_DATA", ROOT.parent / "shared" / "data" / "real"))
VOD = REAL / "vod-example" / "radar" / "training" / "velodyne"


def tdfa_bin() -> Path:
    """The `tdfa` binary of this checkout (built when missing)."""
    exe = Path(os.environ.get("TDFA_BIN", ROOT / "target" / "release" / "tdfa"))
    if not exe.is_file():
        subprocess.run(
            ["cargo", "build", "--release", "--locked", "-p", "tdfa-cli"], cwd=ROOT, check=True
        )
    return exe


@pytest.fixture(scope="session")
def vod_files():
    if not VOD.is_dir():
        pytest.skip(f"real radar sample {VOD} not found")
    return sorted(VOD.glob("*.bin"))


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory):
    import tdfa

    return tdfa.simulate("tiny", tmp_path_factory.mktemp("world") / "tiny")


@pytest.fixture(scope="session")
def tiny_run(tiny_world, tmp_path_factory):
    run = tmp_path_factory.mktemp("run") / "run"
    subprocess.run(
        [
            str(tdfa_bin()), "train", "--dataset", str(tiny_world.root), "--config", "tiny",
            "--out", str(run), "--epochs", "1", "--steps-per-epoch", "1", "--no-validate",
        ],
        check=True,
        capture_output=True,
    )
    return run
