"""Ingest: lower-envelope clock fit, gap-aware resampling, end to end against emulator truth."""

import json

import numpy as np
import pytest
from scipy import interpolate, optimize, spatial

from fusion import capture_log, clock_sync, emulator, ingest, resample, wire
from fusion.garment import load_garment
from fusion.samples import GarmentSamples
from gtcapture import cli
from gtcapture.camera import CameraIntrinsics
from gtcapture.errors import InputError
from gtcapture.layout import Session
from tests.synthetic import synthetic_samples

GARMENT = load_garment()
LAYOUTS = wire.cpu_layouts(GARMENT)
HOST_OFFSET_S = 1.7e9
FAULTS = emulator.Faults(loss=0.05, duplicate=0.02, reorder=0.05, corrupt=0.01, truncate=0.01,
                         reboot_cpu=8, reboot_at_s=1.2, reboot_downtime_s=0.3)


# -- clock fit ------------------------------------------------------------------------------------
def test_lower_hull_matches_qhull(rng):
    x = np.sort(rng.uniform(0, 10, 300))
    y = rng.normal(0, 1, 300)
    hull = clock_sync.lower_hull(x, y)
    qh = spatial.ConvexHull(np.column_stack([x, y]))
    # qhull's vertices on the lower chain: those with a facet whose outward normal points down
    lower = {int(v) for eq, simplex in zip(qh.equations, qh.simplices) if eq[1] < 0 for v in simplex}
    assert set(hull.tolist()) == lower


def test_envelope_fit_is_the_linear_program_optimum(rng):
    t = np.sort(rng.uniform(0, 30, 3000))
    cpu = 42.0 + (1 + 35e-6) * t
    host = HOST_OFFSET_S + t + 0.0004 + rng.exponential(0.003, len(t))
    fit = clock_sync.fit_lower_envelope(cpu, host)
    # the same LP solved by HiGHS: maximise Σ(a + b·x) s.t. a + b·x_i ≤ y_i (x, y centred)
    x, y = cpu - cpu[0], host - host[0]
    lp = optimize.linprog(c=[-len(x), -x.sum()], A_ub=np.column_stack([np.ones_like(x), x]), b_ub=y,
                          bounds=[(None, None), (None, None)], method="highs")
    a, b = lp.x
    np.testing.assert_allclose(fit.host_s(cpu) - host[0], a + b * x, atol=1e-6)  # float64 at 1.7e9 s: 0.24 µs
    assert fit.drift_ppm == pytest.approx(35.0, abs=2.0)
    err = fit.host_s(cpu) - (HOST_OFFSET_S + t)
    assert np.all(np.abs(err - 0.0004) < 2e-4)
    assert np.all(fit.residual_s >= -1e-9)


def test_envelope_rejects_impossible_points_and_flags_late_ones(rng):
    t = np.sort(rng.uniform(0, 20, 2000))
    cpu = 7.0 + t
    host = 100.0 + t + 0.001 + rng.exponential(0.002, len(t))
    host[[50, 900]] -= 0.3  # "arrived before it was sent": a wrong point, not a fast network
    host[[10, 1500]] += 0.5
    fit = clock_sync.fit_lower_envelope(cpu, host)
    assert set(np.flatnonzero(fit.early)) == {50, 900}
    assert {10, 1500} <= set(np.flatnonzero(fit.late))
    keep = ~fit.early
    assert np.abs(fit.host_s(cpu[keep]) - (100.0 + t[keep] + 0.001)).max() < 3e-4


def test_envelope_of_few_points_and_bad_input():
    fit = clock_sync.fit_lower_envelope(np.array([5.0]), np.array([9.0]))
    assert fit.host_s(np.array([6.0]))[0] == pytest.approx(10.0)
    fit = clock_sync.fit_lower_envelope(np.array([0.0, 0.1]), np.array([0.0, 0.2]))  # 10⁶ ppm: bounded
    assert abs(fit.drift_ppm) <= clock_sync.MAX_DRIFT_PPM * 1.001
    with pytest.raises(InputError):
        clock_sync.fit_lower_envelope(np.zeros(3), np.zeros(4))


# -- resampling -----------------------------------------------------------------------------------
@pytest.mark.parametrize("method, tol", [("linear", 3e-3), ("cubic", 1e-5)])  # linear: h²/8·|y″| = 2.8e-3 over the hole
def test_resample_accuracy_and_gaps(method, tol, rng):
    t = np.cumsum(rng.uniform(0.9, 1.1, 2000)) / 760.0
    y = np.column_stack([np.sin(2 * np.pi * 2 * t), np.cos(2 * np.pi * 3 * t)])
    ok = np.ones(len(t), bool)
    ok[400:405] = False  # a short hole: interpolated across
    ok[1000:1100] = False  # a long one: left invalid
    grid = resample.uniform_grid(t[0], t[-1], 500.0)
    out, valid = resample.resample(t, y, ok, grid, max_gap_s=0.05, method=method)
    truth = np.column_stack([np.sin(2 * np.pi * 2 * grid), np.cos(2 * np.pi * 3 * grid)])
    assert np.abs(out[valid] - truth[valid]).max() < tol
    hole = (grid > t[999]) & (grid < t[1100])
    assert not valid[hole].any() and np.isnan(out[hole]).all()
    assert valid[(grid > t[398]) & (grid < t[406])].all()
    assert valid.sum() == np.sum(~hole)


def test_resample_to_30hz_low_passes_first():
    t = np.arange(0, 4, 1 / 760.0)
    slow, fast = np.sin(2 * np.pi * 1.0 * t), 0.5 * np.sin(2 * np.pi * 100.0 * t)  # 100 Hz aliases at 30 Hz
    grid = resample.uniform_grid(0, 4, 30.0)
    out, valid = resample.resample(t, (slow + fast)[:, None], np.ones(len(t), bool), grid, max_gap_s=0.05,
                                   source_rate_hz=760.0)
    err = np.abs(out[valid, 0] - np.sin(2 * np.pi * grid[valid]))
    assert err[5:-5].max() < 0.01  # the 0.5-amplitude 100 Hz tone is gone
    naive, _ = resample.resample(t, (slow + fast)[:, None], np.ones(len(t), bool), grid, max_gap_s=0.05)
    assert np.abs(naive[valid, 0] - np.sin(2 * np.pi * grid[valid])).max() > 0.1


def test_resample_to_30hz_low_passes_runs_holding_nan_readings():
    """A NaN reading (IR: nothing in range) in one channel must not switch the anti-alias filter off
    for the run: the finite stretches on either side are filtered, the NaN stays NaN."""
    t = np.arange(0, 4, 1 / 760.0)
    y = np.sin(2 * np.pi * 1.0 * t) + 0.5 * np.sin(2 * np.pi * 100.0 * t)
    y = np.column_stack([y, y])
    y[1400:1500, 1] = np.nan  # 0.13 s of "nothing in range" in channel 1
    grid = resample.uniform_grid(0, 4, 30.0)
    out, valid = resample.resample(t, y, np.ones(len(t), bool), grid, max_gap_s=0.05, method="linear",
                                   source_rate_hz=760.0)
    want = np.sin(2 * np.pi * grid)
    inner = valid & (grid > 0.2) & (grid < 3.8)
    assert np.abs(out[inner, 0] - want[inner]).max() < 0.01
    away = inner & np.isfinite(out[:, 1]) & (np.abs(grid - 1.97) > 0.3)  # the stretches' own filter edges aside
    assert np.abs(out[away, 1] - want[away]).max() < 0.01
    assert np.isnan(out[(grid > t[1401]) & (grid < t[1498]), 1]).all()


# -- end to end (emulator → capture log → ingest) ----------------------------------------------------
def _host_true_s(seg, cpu_s):
    clk = emulator.CpuClock(seg["offset_s"], seg["drift_ppm"], seg["t_ref_s"])
    return clk.true_s(cpu_s) + HOST_OFFSET_S


def _fitted(fit, cpu_s):
    return fit["host_ref_s"] + (cpu_s - fit["cpu_ref_s"]) / (1 + fit["drift_ppm"] * 1e-6)


def _fresh_points(t, values):
    """Update points of a held signal: (times, values) where it changes (and the first)."""
    change = np.r_[True, np.any(values[1:] != values[:-1], axis=-1)]
    return t[change], values[change]


def _run(tmp_path, samples, faults=None, delay=(0.0003, 0.001), seed=1, **kw):
    path = tmp_path / "packets.bin"
    truth = emulator.write_capture(samples, GARMENT, path, rng=np.random.default_rng(seed),
                                   host_offset_s=HOST_OFFSET_S, network_delay_s=delay, faults=faults)
    return truth, ingest.ingest(capture_log.read_capture_log(path), GARMENT, **kw)


def test_end_to_end_matches_truth_and_recovers_clocks(tmp_path):
    s = synthetic_samples(3.0)
    truth, res = _run(tmp_path, s)
    out, rep = res.samples, res.report
    assert rep["datagrams"]["ok"] == rep["capture"]["records"]
    for cpu, layout in LAYOUTS.items():
        seg = truth["cpus"][str(cpu)][0]
        (fit,) = rep["cpus"][str(cpu)]["clock_fits"]
        cpu_s = seg["offset_s"] + np.linspace(0, 3.0, 50)
        # clock offset recovered to < 1 ms (the constant part of the delay, ~0.5 ms, is unobservable)
        assert np.abs(_fitted(fit, cpu_s) - _host_true_s(seg, cpu_s)).max() < 1e-3
        # samples against truth at the true time of each grid point (via the fitted clock)
        ids = list(layout.imu_ids)
        v = out.valid[:, ids].all(axis=1)
        assert v.mean() > 0.99
        cpu_at_grid = fit["cpu_ref_s"] + (out.t_s[v] - fit["host_ref_s"]) * (1 + fit["drift_ppm"] * 1e-6)
        t_true = emulator.CpuClock(seg["offset_s"], seg["drift_ppm"], seg["t_ref_s"]).true_s(cpu_at_grid)
        for got, ref in ((out.acc_mps2, s.acc_mps2), (out.gyr_radps, s.gyr_radps)):
            want = interpolate.CubicSpline(s.t_s, ref[:, ids], axis=0)(t_true)
            assert np.abs(got[v][:, ids] - want).max() < 1e-3
            # and on the host clock directly: off by at most the signal's change in 1 ms of latency
            direct = interpolate.CubicSpline(s.t_s, ref[:, ids], axis=0)(out.t_s[v] - HOST_OFFSET_S)
            max_rate = np.abs(np.diff(ref[:, ids], axis=0)).max() / np.diff(s.t_s).min()
            assert np.abs(got[v][:, ids] - direct).max() < 1e-3 * max_rate
        for k in ids:  # magnetometer: interpolated between its 100 Hz updates, not the holds
            tu, mu = _fresh_points(s.t_s, s.mag_uT[:, k])
            want = interpolate.CubicSpline(tu, mu, axis=0)(t_true)
            inside = (t_true >= tu[0]) & (t_true <= tu[-1])
            assert np.abs(out.mag_uT[v][inside, k] - want[inside]).max() < 1e-3
    # IR: linear between its 250 Hz readings, NaN ("nothing in range") kept as NaN
    for cpu in (5, 8):
        seg = truth["cpus"][str(cpu)][0]
        (fit,) = rep["cpus"][str(cpu)]["clock_fits"]
        for r in LAYOUTS[cpu].ir_ids:
            ok = out.ir_valid[:, r]
            assert ok.mean() > 0.99
            cpu_at_grid = fit["cpu_ref_s"] + (out.ir_t_s[ok] - fit["host_ref_s"]) * (1 + fit["drift_ppm"] * 1e-6)
            t_true = emulator.CpuClock(seg["offset_s"], seg["drift_ppm"], seg["t_ref_s"]).true_s(cpu_at_grid)
            poll = s.t_s[np.searchsorted(s.t_s, s.ir_t_s)]  # readings are stamped at the next poll
            want = np.interp(t_true, poll, s.ir_mm[:, r])
            np.testing.assert_array_equal(np.isnan(out.ir_mm[ok, r]), np.isnan(want))
            both = np.isfinite(want)
            assert np.abs(out.ir_mm[ok, r][both] - want[both]).max() < 1e-3
    assert np.isnan(out.ir_mm[out.ir_valid[:, 0], 0]).any()  # the NaN readings of IR 0 arrived as NaN


def test_faults_are_counted_exactly_and_every_valid_sample_recovered(tmp_path):
    s = synthetic_samples(3.0)
    truth, res = _run(tmp_path, s, faults=FAULTS, delay=0.0005)
    rep = res.report
    assert rep["datagrams"]["crc"] == sum(len(g["corrupted_seqs"]) for c in truth["cpus"].values() for g in c)
    assert rep["datagrams"]["truncated"] == sum(len(g["truncated_seqs"]) for c in truth["cpus"].values() for g in c)
    for cpu in LAYOUTS:
        segs, got = truth["cpus"][str(cpu)], rep["cpus"][str(cpu)]
        missing = 0
        for g, (lo, hi) in zip(segs, got["seq_ranges"]):
            gone = set(g["lost_seqs"]) | set(g["corrupted_seqs"]) | set(g["truncated_seqs"])
            missing += sum(lo <= q <= hi for q in gone)
        assert got["lost"] == missing
        assert got["duplicates"] == sum(g["duplicated"] for g in segs)
        assert got["reordered"] == sum(g["reordered"] for g in segs)
        assert got["crc_failures"] == sum(len(g["corrupted_seqs"]) for g in segs)
        assert got["truncated"] == sum(len(g["truncated_seqs"]) for g in segs)
        assert got["samples_recovered"] == sum(g["samples_delivered"] for g in segs)
        assert got["boots"] == len(segs) == (2 if cpu == 8 else 1)
        assert got["outliers_rejected"] == 0
    # the reboot's 0.3 s without samples is a gap: left invalid, not invented
    gaps = rep["cpus"]["8"]["gaps"]["invalid_spans"]
    assert len(gaps) == 1 and gaps[0][1] - gaps[0][0] == pytest.approx(0.3, abs=0.01)
    t = res.samples.t_s
    in_gap = (t > gaps[0][0]) & (t < gaps[0][1])
    ids8 = list(LAYOUTS[8].imu_ids)
    assert not res.samples.valid[in_gap][:, ids8].any()
    assert np.isnan(res.samples.acc_mps2[in_gap][:, ids8]).all()
    assert res.samples.valid[in_gap][:, list(LAYOUTS[0].imu_ids)].all()
    # both boots are clock-fitted to < 1 ms
    for g, fit in zip(truth["cpus"]["8"], rep["cpus"]["8"]["clock_fits"]):
        cpu_s = g["offset_s"] + (np.linspace(g["t_start_s"], g["t_end_s"], 20) - g["t_ref_s"])
        assert np.abs(_fitted(fit, cpu_s) - _host_true_s(g, cpu_s)).max() < 1e-3


def test_30hz_grid(tmp_path):
    s = synthetic_samples(3.0)
    _, res = _run(tmp_path, s, rate_hz=30.0)
    out = res.samples
    assert np.allclose(np.diff(out.t_s), 1 / 30.0, rtol=0, atol=1e-6) and res.report["grid"]["rate_hz"] == 30.0
    assert out.valid.mean() > 0.95
    v = out.valid[:, 0]
    want = interpolate.CubicSpline(s.t_s, s.acc_mps2[:, 0], axis=0)(out.t_s[v] - HOST_OFFSET_S)
    assert np.abs(out.acc_mps2[v, 0] - want)[2:-2].max() < 0.1


def test_capture_without_garment_packets_is_refused(tmp_path):
    path = capture_log.write_capture_log(tmp_path / "p.bin", [1.0, 2.0], [b"junk", b""])
    with pytest.raises(InputError, match="no valid packet"):
        ingest.ingest(capture_log.read_capture_log(path), GARMENT)


def test_cli_ingest_writes_samples_and_report(tmp_path):
    session = Session.create(tmp_path / "s", {"cam0": CameraIntrinsics(512, 424, 365.0, 365.0, 256.0, 212.0)})
    trial = session.create_trial("t1")
    emulator.write_capture(synthetic_samples(1.0), GARMENT, trial.packets_path, rng=np.random.default_rng(0),
                           host_offset_s=HOST_OFFSET_S, faults=emulator.Faults(loss=0.05))
    assert cli.main(["ingest", str(trial.path), "--rate", "100", "--max-gap-s", "0.02"]) == 0
    out = GarmentSamples.load(trial.imu_path)
    assert np.allclose(np.diff(out.t_s), 0.01, rtol=0, atol=1e-6)  # epoch seconds: 0.24 µs resolution
    rep = json.loads((trial.wearable_dir / "ingest_report.json").read_text())
    assert rep["format"] == ingest.REPORT_FORMAT and rep["grid"]["max_gap_s"] == 0.02
    assert sum(c["lost"] for c in rep["cpus"].values()) > 0
    assert cli.main(["ingest", str(tmp_path / "s" / "trials" / "nope")]) == 2


def test_a_packet_delayed_by_seconds_is_an_outlier_not_a_reboot(tmp_path):
    s = synthetic_samples(2.0)
    events, _ = emulator.cpu_packets(s, GARMENT, rng=np.random.default_rng(4))
    dec = wire.decode_datagrams([d for _, d in events])
    victim = int(np.flatnonzero((dec.cpu == 1) & (dec.seq == 50))[0])
    times = np.array([t for t, _ in events]) + HOST_OFFSET_S + 0.0005
    times[victim] += 2.5  # stuck in a queue for 2.5 s
    order = np.argsort(times, kind="stable")
    path = capture_log.write_capture_log(tmp_path / "p.bin", times[order], [events[i][1] for i in order])
    res = ingest.ingest(capture_log.read_capture_log(path), GARMENT)
    got = res.report["cpus"]["1"]
    # it cannot be told from a reboot by its offset alone; as a one-packet "boot" it is rejected,
    # so its own boot shows the hole
    assert got["boots"] == 2 and got["outliers_rejected"] == 1 and got["lost"] == 1
    assert got["clock_fits"][1] == {"packets": 1, "fitted": False}
    assert got["samples_recovered"] == len(s.t_s) - LAYOUTS[1].samples_per_packet
    assert got["gaps"]["count"] == 1 and not got["gaps"]["invalid_spans"]  # 7 samples: interpolated over


def test_a_magnetometer_outage_leaves_accelerometer_and_gyroscope_valid(tmp_path):
    s = synthetic_samples(3.0)
    k = 3  # one IMU's magnetometer reads nothing for 1 s
    out_of = (s.t_s > s.t_s[0] + 1.0) & (s.t_s < s.t_s[0] + 2.0)
    s.mag_valid[out_of, k] = False
    _, res = _run(tmp_path, s)
    got, t = res.samples, res.samples.t_s - HOST_OFFSET_S
    during = (t > s.t_s[0] + 1.1) & (t < s.t_s[0] + 1.9)
    assert got.valid[during, k].all() and not got.mag_valid[during, k].any()
    assert np.isnan(got.mag_uT[during, k]).all() and np.isfinite(got.acc_mps2[during, k]).all()
    assert got.mag_valid[during][:, [i for i in range(got.n_imus) if i != k]].all()
    assert res.report["mag_valid_fraction"] < res.report["valid_fraction"]
    # and the file round trip keeps the two apart
    back = GarmentSamples.load(got.save(tmp_path / "imu.npz"))
    np.testing.assert_array_equal(back.mag_valid, got.mag_valid)


def _capture_with_host_step(tmp_path, samples, step_s, at_s, seed=2):
    """A capture whose host clock steps by step_s at true time at_s (s after the first sample)."""
    rng = np.random.default_rng(seed)
    events, truth = emulator.cpu_packets(samples, GARMENT, rng=rng)
    arrive = emulator.network_arrivals(np.array([e[0] for e in events]), (0.0002, 0.001), rng)
    order = np.argsort(arrive, kind="stable")  # arrival order: the log's order, whatever the clock says
    arrive = arrive[order]
    stamped = arrive + HOST_OFFSET_S + np.where(arrive >= samples.t_s[0] + at_s, step_s, 0.0)
    path = capture_log.write_capture_log(tmp_path / "p.bin", stamped, [events[i][1] for i in order])
    return truth, ingest.ingest(capture_log.read_capture_log(path), GARMENT)


@pytest.mark.parametrize("step_s", [0.3, -0.3, 4.0, -4.0])
def test_a_host_clock_step_is_found_reported_and_kept_out_of_the_clock_fit(tmp_path, step_s):
    s = synthetic_samples(8.0)
    truth, res = _capture_with_host_step(tmp_path, s, step_s, at_s=4.0)
    rep = res.report
    assert len(rep["host_clock_steps"]) == len(LAYOUTS)  # every CPU sees it
    for st in rep["host_clock_steps"]:
        assert st["step_s"] == pytest.approx(step_s, abs=2e-3)
        assert st["host_s"] - HOST_OFFSET_S == pytest.approx(s.t_s[0] + 4.0, abs=0.05)  # within a packet
    for cpu in LAYOUTS:
        got = rep["cpus"][str(cpu)]
        assert got["boots"] == 1 and got["outliers_rejected"] == 0 and got["lost"] == 0
        assert [f["residual_ms"]["max"] < 20 for f in got["clock_fits"]] == [True, True]
        assert got["samples_recovered"] == truth["cpus"][str(cpu)][0]["samples_delivered"]
    # the samples stay on the clock as it ran at the start: continuous, and true to < 2 ms
    out = res.samples
    assert out.valid.mean() > 0.99
    ids = list(LAYOUTS[0].imu_ids)
    v = out.valid[:, ids].all(axis=1)
    want = interpolate.CubicSpline(s.t_s, s.gyr_radps[:, ids], axis=0)(out.t_s[v] - HOST_OFFSET_S)
    max_rate = np.abs(np.diff(s.gyr_radps[:, ids], axis=0)).max() / np.diff(s.t_s).min()
    assert np.abs(out.gyr_radps[v][:, ids] - want).max() < 2e-3 * max_rate


def test_no_step_is_found_in_a_steady_or_merely_congested_link(rng):
    t = np.arange(20000) / 108.0
    offset = 5.0 + 30e-6 * t + 0.0003 + rng.exponential(0.002, len(t))
    offset[8000:8300] += rng.uniform(0.0, 0.2, 300)  # 3 s of congestion: delays up to 200 ms
    assert len(clock_sync.find_clock_steps(offset, step_min_s=ingest.STEP_MIN_S)) == 0
    offset[12345:] -= 0.08
    np.testing.assert_array_equal(clock_sync.find_clock_steps(offset, step_min_s=ingest.STEP_MIN_S), [12345])
