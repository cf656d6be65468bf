"""Validation on real data: BROAD (Laidig et al. 2021) trials against the authors' published
Madgwick RMSE, and every filter adapter in the right earth frame."""

from __future__ import annotations

import numpy as np
import pytest

from bench.bench_broad import BROAD_DIR, CHECK_BETAS, METRICS, broad_trials, load_trial, published_madgwick, run_filter

pytest.importorskip("h5py")
if not broad_trials():
    pytest.skip(f"BROAD data not found under {BROAD_DIR} (../shared/data/imu/broad)", allow_module_level=True)


@pytest.fixture(scope="module")
def trials():
    return [load_trial(p) for p in broad_trials()]


@pytest.fixture(scope="module")
def published():
    return published_madgwick()


def test_published_grid_holds_the_checked_gains(published):
    betas, per_trial = published
    for beta in CHECK_BETAS:
        assert np.min(np.abs(betas - beta)) < 1e-9
    assert all(len(v) == len(betas) for t in per_trial.values() for v in t.values())


@pytest.mark.parametrize("beta", CHECK_BETAS)
def test_madgwick_reproduces_published_rmse(trials, published, beta):
    """BROAD's results were computed with MadgwickAHRS.c (half-length reference field): with that
    field our kernel reproduces every trial's total/heading/inclination RMSE to ≤ 0.01°."""
    betas, per_trial = published
    g = int(np.argmin(np.abs(betas - beta)))
    for trial in trials:
        ours = run_filter(trial, "madgwick", beta, "madgwick_ahrs_c")
        for k in METRICS:
            # the issue asks ≤ 0.01°; we measure ≤ 2.3e-4°, so guard that with margin
            assert abs(ours[k] - per_trial[trial["name"]][k][g]) <= 5e-4, (trial["name"], k, ours[k])


def test_paper_field_is_a_different_filter(trials, published):
    """The paper's reference field (eq. 46) changes the published numbers by more than rounding."""
    betas, per_trial = published
    g = int(np.argmin(np.abs(betas - 0.12)))
    diffs = [abs(run_filter(t, "madgwick", 0.12, "paper")["total_rmse_deg"] - per_trial[t["name"]]["total_rmse_deg"][g])
             for t in trials]
    assert max(diffs) > 0.1


@pytest.mark.parametrize("filter", ["madgwick", "vqf", "fusion"])
def test_every_filter_reports_enu(trials, filter):
    """A frame or quaternion-order slip in an adapter costs tens of degrees; all filters stay
    within a few degrees on the undisturbed slow rotation trial."""
    trial = next(t for t in trials if t["name"].startswith("02_"))
    rmse = run_filter(trial, filter, 0.12)
    assert rmse["total_rmse_deg"] < 3.0, rmse
