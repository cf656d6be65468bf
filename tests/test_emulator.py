"""Garment emulator: CPU clocks, freshness bits, fault injection, write_capture."""

import numpy as np
import pytest

from fusion import capture_log, emulator, wire
from fusion.garment import load_garment
from gtcapture.errors import InputError
from tests.synthetic import synthetic_samples

GARMENT = load_garment()


def _decode(events):
    return wire.decode_datagrams([d for _, d in events], wire.cpu_layouts(GARMENT))


def test_clean_stream_carries_every_sample_on_each_cpu_clock():
    s = synthetic_samples(1.0)
    clocks = emulator.random_clocks(range(len(GARMENT.cpus)), np.random.default_rng(3), t_ref_s=s.t_s[0])
    events, truth = emulator.cpu_packets(s, GARMENT, cpu_clocks=clocks, rng=np.random.default_rng(1))
    dec = _decode(events)
    assert np.all(dec.status == wire.STATUS_OK)
    assert [t for t, _ in events] == sorted(t for t, _ in events)
    for cpu, layout in wire.cpu_layouts(GARMENT).items():
        got = dec.samples[cpu]
        order = np.argsort(got["t_cpu_us"])
        expect_us = np.floor(clocks[cpu].cpu_s(s.t_s) * 1e6).astype(np.int64)
        np.testing.assert_array_equal(got["t_cpu_us"][order], expect_us)
        ids = list(layout.imu_ids)
        np.testing.assert_array_equal(got["imu"][order][:, :, 0], s.acc_mps2[:, ids].astype(np.float32))
        np.testing.assert_array_equal(got["imu"][order][:, :, 1], s.mag_uT[:, ids].astype(np.float32))
        np.testing.assert_array_equal(got["imu"][order][:, :, 2], s.gyr_radps[:, ids].astype(np.float32))
        seg = truth["cpus"][str(cpu)]
        assert len(seg) == 1 and seg[0]["samples_delivered"] == len(s.t_s)
        assert seg[0]["drift_ppm"] == clocks[cpu].drift_ppm
    # each packet leaves SEND_LATENCY_S after the true time of one of the samples (its last)
    t_read = np.array([t for t, _ in events]) - emulator.SEND_LATENCY_S
    nearest = np.abs(s.t_s[np.clip(np.searchsorted(s.t_s, t_read), 0, len(s.t_s) - 1)] - t_read)
    nearest = np.minimum(nearest, np.abs(s.t_s[np.clip(np.searchsorted(s.t_s, t_read) - 1, 0, None)] - t_read))
    assert nearest.max() < 1e-9
    assert t_read.max() == pytest.approx(s.t_s[-1], abs=1e-9)  # the last packet carries the last sample


def test_fresh_bits_mark_magnetometer_and_ir_updates():
    s = synthetic_samples(1.0)
    layout = wire.cpu_layouts(GARMENT)[5]
    imu, ir, fresh = emulator.wire_fields(s, layout, GARMENT.rates_hz["mag"])
    mag_updates = np.flatnonzero(np.r_[True, np.any(s.mag_uT[1:, 0] != s.mag_uT[:-1, 0], axis=1)])
    np.testing.assert_array_equal(np.flatnonzero(fresh & 1), mag_updates)
    assert abs(len(mag_updates) - GARMENT.rates_hz["mag"] * 1.0) <= 1
    ir_fresh = np.flatnonzero(fresh >> wire.IR_FRESH_BIT)
    assert len(ir_fresh) == len(s.ir_t_s)
    # each flagged poll is the first at or after its IR sample and carries that reading
    first_poll = np.searchsorted(s.t_s, s.ir_t_s, side="left")
    np.testing.assert_array_equal(ir_fresh, first_poll)
    np.testing.assert_array_equal(ir[ir_fresh], s.ir_mm[:, list(layout.ir_ids)].astype(np.float32))


def test_unchanging_magnetometer_still_reports_once_per_period():
    s = synthetic_samples(1.0, constant_mag=True)
    layout = wire.cpu_layouts(GARMENT)[0]
    _, _, fresh = emulator.wire_fields(s, layout, GARMENT.rates_hz["mag"])
    gaps = np.diff(s.t_s[np.flatnonzero(fresh & 1)])
    assert gaps.max() <= 1.0 / GARMENT.rates_hz["mag"] + 1.0 / GARMENT.rates_hz["gyr"]


def test_faults_are_applied_as_reported():
    s = synthetic_samples(2.0)
    faults = emulator.Faults(loss=0.05, duplicate=0.02, reorder=0.05, corrupt=0.01, truncate=0.01,
                             reboot_cpu=8, reboot_at_s=1.0, reboot_downtime_s=0.3)
    events, truth = emulator.cpu_packets(s, GARMENT, rng=np.random.default_rng(7), faults=faults)
    dec = _decode(events)
    tot = {k: 0 for k in ("packets", "lost", "corrupt", "trunc", "dup")}
    for segs in truth["cpus"].values():
        for seg in segs:
            tot["packets"] += seg["packets"]
            tot["lost"] += len(seg["lost_seqs"])
            tot["corrupt"] += len(seg["corrupted_seqs"])
            tot["trunc"] += len(seg["truncated_seqs"])
            tot["dup"] += seg["duplicated"]
    assert len(events) == tot["packets"] - tot["lost"] + tot["dup"]
    assert (dec.status == wire.STATUS_CRC).sum() == tot["corrupt"] > 0
    assert (dec.status == wire.STATUS_TRUNCATED).sum() == tot["trunc"] > 0
    assert tot["lost"] > 0 and tot["dup"] > 0
    # the reboot: two clock segments, the second restarting at cpu time 0 and seq 0
    segs = truth["cpus"]["8"]
    assert len(segs) == 2 and segs[1]["offset_s"] == 0.0
    assert segs[1]["t_start_s"] - segs[0]["t_end_s"] == pytest.approx(0.3, abs=2 / GARMENT.rates_hz["gyr"])
    ok8 = (dec.status == wire.STATUS_OK) & (dec.cpu == 8)
    late = dec.t0_cpu_us[ok8] < 1_000_000
    assert late.any() and dec.seq[ok8][late].min() == 0


def test_write_capture_logs_arrivals_in_order(tmp_path):
    s = synthetic_samples(1.0)
    path = tmp_path / "packets.bin"
    truth = emulator.write_capture(s, GARMENT, path, rng=np.random.default_rng(2), host_offset_s=1.7e9,
                                   network_delay_s=(0.0003, 0.001))
    log = capture_log.read_capture_log(path)
    assert log.torn_tail_bytes == 0 and len(log) == sum(seg[0]["packets"] for seg in truth["cpus"].values())
    assert np.all(np.diff(log.t_host_s) >= 0)
    assert log.t_host_s[0] >= 1.7e9 + s.t_s[0] + 0.0003
    assert truth["host_offset_s"] == 1.7e9
    with pytest.raises(FileExistsError):
        emulator.write_capture(s, GARMENT, path, rng=np.random.default_rng(2), host_offset_s=0.0)


def test_bad_inputs_are_refused():
    s = synthetic_samples(0.2)
    with pytest.raises(InputError):
        emulator.Faults(loss=1.5)
    with pytest.raises(InputError):
        emulator.cpu_packets(s, GARMENT, rng=np.random.default_rng(0), faults=emulator.Faults(reboot_cpu=42))
