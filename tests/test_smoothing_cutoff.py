"""Winter's residual analysis picks the smoothing pass's cutoff per signal: low for a slow motion,
higher for a fast one, and smoothing at it removes more of a slow signal's noise than 6 Hz."""

import numpy as np
import pytest

from gtcapture.errors import InputError
from gtcapture.fit.smoothing import lowpass, residual_cutoff_hz, smooth_rotvec_parameters, smoothing_cutoffs_hz

RATE_HZ = 30.0


def _signals(seed=0):
    t = np.arange(300) / RATE_HZ
    noise = np.random.default_rng(seed).normal(0.0, 0.01, (len(t), 3))
    slow = np.column_stack([np.sin(2 * np.pi * 0.4 * t + k) for k in range(3)]) * 0.3
    fast = np.column_stack([np.sin(2 * np.pi * 3.0 * t + k) + 0.5 * np.sin(2 * np.pi * 5.0 * t) for k in range(3)]) * 0.3
    return slow, fast, noise


def test_the_cutoff_follows_the_motion():
    slow, fast, noise = _signals()
    fc_slow = residual_cutoff_hz(slow + noise, RATE_HZ)
    fc_fast = residual_cutoff_hz(fast + noise, RATE_HZ)
    assert fc_slow <= 3.0 and fc_fast >= 5.0, (fc_slow, fc_fast)
    # at its cutoff the slow signal keeps less of the noise than at Winter's fixed 6 Hz
    err_residual = np.std(lowpass(slow + noise, RATE_HZ, fc_slow) - slow)
    err_fixed = np.std(lowpass(slow + noise, RATE_HZ, 6.0) - slow)
    assert err_residual < 0.8 * err_fixed, (err_residual, err_fixed)
    # the fast one would be cut into at the slow one's cutoff, far less at its own
    err_own = np.std(lowpass(fast + noise, RATE_HZ, fc_fast) - fast)
    err_slow = np.std(lowpass(fast + noise, RATE_HZ, fc_slow) - fast)
    assert err_own < 0.2 * err_slow, (err_own, err_slow)


def test_parameters_get_a_cutoff_per_signal():
    slow, fast, noise = _signals(1)
    # root position slow, joint 0 slow, joint 1 fast (rotation vectors of 0.3 rad amplitude)
    x = np.concatenate([slow + noise, slow + noise, fast + noise], axis=1)
    fc_pos, fc_joints = smoothing_cutoffs_hz(x, RATE_HZ)
    assert fc_pos <= 3.0 and fc_joints[0] <= 3.0 and fc_joints[1] >= 5.0, (fc_pos, fc_joints)
    out = smooth_rotvec_parameters(x, RATE_HZ, "residual")
    assert out.shape == x.shape
    assert np.std(out[:, 3:6] - slow) < np.std(smooth_rotvec_parameters(x, RATE_HZ, 6.0)[:, 3:6] - slow)
    with pytest.raises(InputError, match="residual"):
        smooth_rotvec_parameters(x, RATE_HZ, "auto")


def test_the_cli_option_takes_a_frequency_or_residual():
    from gtcapture.cli.fit import parse_smooth_cutoff
    assert parse_smooth_cutoff("residual") == "residual" and parse_smooth_cutoff("4.5") == 4.5
    for bad in ("0", "-3", "auto"):
        with pytest.raises(InputError, match="smooth-cutoff"):
            parse_smooth_cutoff(bad)
