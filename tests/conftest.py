"""Shared fixtures.  Real reference data lives beside the repository in ../shared/data and is
never copied into it; tests that need it skip with a reason when it is absent."""

from pathlib import Path

import numpy as np
import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real reference data not found at {SHARED_DATA} (a fresh clone has no ../shared)")
    return SHARED_DATA


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


IMU_SESSION_SECONDS = 12.0
IMU_SESSION_SEED = 4


@pytest.fixture(scope="session")
def imu_session(tmp_path_factory):
    """One simulated IMU-only session for the whole run (lower-arms, 12 s, 2 trials, seed 4, no
    depth).  Read-only: a test that writes into a session takes `imu_session_copy`."""
    from gtcapture.sim.session import SimulationConfig, simulate_session

    out = tmp_path_factory.mktemp("imu_session") / "s"
    return simulate_session(out, SimulationConfig(motion="lower-arms", seconds=IMU_SESSION_SECONDS, trials=2,
                                                  seed=IMU_SESSION_SEED, depth=False), progress=False)


@pytest.fixture
def imu_session_copy(imu_session, tmp_path):
    """A private copy of `imu_session` that the test may write into; returns the opened Session."""
    import shutil

    from gtcapture.layout import Session

    return Session.open(shutil.copytree(imu_session.path, tmp_path / "s"))
