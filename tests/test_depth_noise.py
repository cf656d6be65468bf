"""The Kinect noise model (gtcapture.depth_model, gtcapture.sim.depth_noise): published formulas, noise statistics, dropouts."""

import numpy as np
import pytest

from gtcapture.depth_model import (
    NOISE_MODELS,
    axial_sigma_m,
    fankhauser_axial_sigma_m,
    lateral_sigma_px,
    nguyen_axial_sigma_m,
    noise_model,
)
from gtcapture.errors import InputError
from gtcapture.sim.depth_noise import (
    apply_depth_noise,
    depth_edges,
    dropout_probability,
    gaussian_sigma_m,
    measure_plane_noise,
    out_of_range,
    quantisation_step_m,
    v1_depth_from_disparity,
    v1_disparity_from_depth,
)


def test_nguyen_axial_sigma_published_values():
    # Nguyen et al. 2012: 1.2 mm at 0.4 m (the vertex of the parabola), 0.0012 + 0.0019·(z−0.4)².
    assert nguyen_axial_sigma_m(0.4, 0.0) == pytest.approx(0.0012)
    assert nguyen_axial_sigma_m(2.4, np.deg2rad(30)) == pytest.approx(0.0012 + 0.0019 * 4.0)
    # The angle term only beyond 60°, then growing without bound towards 90°.
    assert nguyen_axial_sigma_m(2.0, np.deg2rad(59)) == nguyen_axial_sigma_m(2.0, 0.0)
    t = np.deg2rad([61, 70, 80, 85])
    s = nguyen_axial_sigma_m(np.full(4, 2.0), t)
    assert np.all(np.diff(s) > 0) and s[0] > nguyen_axial_sigma_m(2.0, 0.0)
    theta = np.deg2rad(70)
    extra = 0.0001 * (theta / (np.pi / 2 - theta)) ** 2 / np.sqrt(2.0)
    assert nguyen_axial_sigma_m(2.0, theta) == pytest.approx(nguyen_axial_sigma_m(2.0, 0.0) + extra)


def test_fankhauser_axial_sigma_is_millimetres_and_grows():
    # Fankhauser et al. 2015 indoor model: 1.3 mm at 1 m and 2.7 mm at 3 m, frontal.
    assert fankhauser_axial_sigma_m(1.0, 0.0) == pytest.approx(1.3e-3)
    assert fankhauser_axial_sigma_m(3.0, 0.0) == pytest.approx(2.7e-3)
    s = fankhauser_axial_sigma_m(np.full(4, 2.0), np.deg2rad([0, 30, 60, 80]))
    assert np.all(np.diff(s) > 0)


def test_lateral_sigma_nguyen():
    m = noise_model("v1")
    assert lateral_sigma_px(m, 0.0) == pytest.approx(0.8)
    assert lateral_sigma_px(m, np.deg2rad(45)) == pytest.approx(0.8 + 0.035)


def test_v1_disparity_round_trip_and_resolution():
    z = np.linspace(0.5, 4.5, 50)
    assert np.allclose(v1_depth_from_disparity(v1_disparity_from_depth(z)), z)
    # One raw step at 1 m ≈ 2.85 mm and ≈ 7 cm at 5 m (Khoshelham & Oude Elberink 2012).
    d1 = v1_disparity_from_depth(1.0)
    assert v1_depth_from_disparity(d1 + 1) - 1.0 == pytest.approx(quantisation_step_m(noise_model("v1"), 1.0), rel=0.01)
    assert quantisation_step_m(noise_model("v1"), 5.0) == pytest.approx(0.071, abs=0.002)


@pytest.mark.parametrize("model", ["v1", "v2"])
@pytest.mark.parametrize("z_m, theta_deg", [(1.0, 0.0), (2.0, 30.0), (3.0, 50.0), (2.5, 70.0)])
def test_noise_std_matches_published_sigma(model, z_m, theta_deg):
    """Gaussian + quantisation + 1 mm rounding together have the published σ_z."""
    m = noise_model(model)
    rng = np.random.default_rng(7)
    shape = (400, 400)
    # Spread the true depth over a few quantisation steps so rounding is not phase-locked.
    z = z_m + rng.uniform(-0.5, 0.5, shape) * 4 * quantisation_step_m(m, z_m)
    theta = np.full(shape, np.deg2rad(theta_deg))
    noisy = apply_depth_noise(z, theta, m, rng)
    ok = noisy > 0
    assert ok.mean() > 0.9
    measured = np.std((noisy - z)[ok])
    assert measured == pytest.approx(float(axial_sigma_m(m, z_m, np.deg2rad(theta_deg))), rel=0.05)


def test_gaussian_part_is_reduced_by_the_quantisation():
    m = noise_model("v1")
    z, theta = 3.0, 0.0
    g = gaussian_sigma_m(m, z, theta)
    q = quantisation_step_m(m, z)
    assert g ** 2 + q ** 2 / 12 + 1e-6 / 12 == pytest.approx(axial_sigma_m(m, z, theta) ** 2)


def test_dropouts_range_and_grazing():
    m = noise_model("v2")
    assert out_of_range(m, np.array([0.3, 5.0, np.nan])).all() and not out_of_range(m, 2.0)
    assert dropout_probability(m, 0.0) == pytest.approx(m.random_dropout)
    assert dropout_probability(m, np.deg2rad(88)) == 1.0
    assert dropout_probability(m, 0.0, extra_dropout=0.5) == pytest.approx(1.0 - 0.5 * (1.0 - m.random_dropout))
    p = dropout_probability(m, np.deg2rad([60, 72, 76, 80, 84]))
    assert np.all(np.diff(p) > 0)
    rng = np.random.default_rng(0)
    z = np.array([[0.3, 2.0, 6.0, np.nan]])
    out = apply_depth_noise(np.repeat(z, 1000, 0), np.zeros((1000, 4)), m, rng)
    assert np.all(out[:, [0, 2, 3]] == 0) and (out[:, 1] > 0).mean() > 0.99


def test_flying_pixels_lie_between_foreground_and_background():
    m = noise_model("v2")
    z = np.full((50, 60), 3.0)
    z[:, :30] = 1.5  # a foreground slab on the left
    behind = depth_edges(z)
    assert np.all(np.isfinite(behind[:, 29])) and np.all(np.isnan(behind[:, :29])) and np.all(np.isnan(behind[:, 30:]))
    assert np.allclose(behind[:, 29], 3.0)
    out = apply_depth_noise(z, np.zeros_like(z), m, np.random.default_rng(1), behind_edge_m=behind)
    edge = out[:, 29]
    mixed = edge[(edge > 1.6) & (edge < 2.9)]
    assert len(mixed) > 0.2 * len(edge)  # flying_pixel_prob = 0.5, minus the dropouts
    assert np.all((edge == 0) | ((edge > 1.45) & (edge < 3.05)))


def test_same_seed_same_noise():
    m = noise_model("v1")
    z = np.full((30, 30), 2.0)
    a = apply_depth_noise(z, np.zeros_like(z), m, np.random.default_rng(3))
    b = apply_depth_noise(z, np.zeros_like(z), m, np.random.default_rng(3))
    assert np.array_equal(a, b)


def test_v1_output_lies_on_disparity_levels():
    m = noise_model("v1")
    out = apply_depth_noise(np.full((20, 20), 3.0), np.zeros((20, 20)), m, np.random.default_rng(0))
    levels = v1_depth_from_disparity(np.rint(v1_disparity_from_depth(out[out > 0])))
    assert np.allclose(out[out > 0], levels, atol=0.0006)  # up to the 1 mm output rounding


def test_measure_plane_noise_recovers_plane_and_sigma():
    rng = np.random.default_rng(5)
    n = np.array([0.0, -np.sin(0.5), -np.cos(0.5)])  # tilted 0.5 rad, facing the camera
    d = 2.0
    u, v = np.meshgrid(np.linspace(-0.3, 0.3, 80), np.linspace(-0.2, 0.2, 60))
    rays = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=1)
    z = -d / (rays @ n)
    z_noisy = z + rng.normal(0, 0.004, z.shape)
    pn = measure_plane_noise(rays * z_noisy[:, None])
    assert pn.sigma_m == pytest.approx(0.004, rel=0.08)
    # calibration.planes' convention: the normal points away from the camera, offset = distance.
    assert np.allclose(pn.plane_cam.normal, -n, atol=0.01) and pn.plane_cam.offset_m == pytest.approx(d, abs=0.01)
    with pytest.raises(InputError):
        measure_plane_noise(np.zeros((10, 3)))


def test_unknown_model_is_rejected():
    with pytest.raises(InputError, match="v3"):
        noise_model("v3")
    assert set(NOISE_MODELS) == {"v1", "v2"}


def test_flying_pixel_rate_counts_mixed_pixels_on_steps_not_ramps():
    from gtcapture.sim.depth_noise import flying_pixel_rate

    step = np.full((40, 40), 3.0)
    step[:, :20] = 1.0
    clean = flying_pixel_rate(step, 365.0)
    assert clean["edge_m"] > 0 and clean["flying"] == 0 and clean["missing_per_edge_m"] == 0
    mixed = step.copy()
    mixed[::2, 20] = 2.0  # every other row reads between the two surfaces
    mixed[1::4, 20] = 0.0  # and some read nothing
    r = flying_pixel_rate(mixed, 365.0)
    assert r["per_edge_m"] > 0 and r["missing_per_edge_m"] > 0
    ramp = np.tile(np.linspace(1.0, 5.0, 40), (40, 1))  # a floor at a grazing angle: no step
    assert flying_pixel_rate(ramp, 365.0)["edge_m"] == 0


def test_temporal_sigma_by_radius_recovers_a_radial_gain():
    from gtcapture.sim.depth_noise import temporal_sigma_by_radius

    rng = np.random.default_rng(0)
    rho = np.tile(np.linspace(0.0, 1.4, 60), (50, 1))
    sigma = np.full(rho.shape, 0.002)
    frames = 2.0 + rng.standard_normal((40,) + rho.shape) * sigma * (1.0 + rho)
    ratios = temporal_sigma_by_radius(frames, sigma, rho, ((0.0, 0.2), (0.8, 1.0), (1.3, 1.5)))
    assert ratios == pytest.approx([1.1, 1.9, 2.35], rel=0.06)
    with pytest.raises(InputError):
        temporal_sigma_by_radius(frames[:2], sigma, rho, ((0.0, 1.0),))
