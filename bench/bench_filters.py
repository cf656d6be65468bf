"""Orientation-filter throughput on one core for a full trial: 38 IMUs, 75 s at 760 Hz.

Our numba Madgwick kernel runs the whole trial; imufusion (a Python loop over samples), VQF
(C++ batch, one call per IMU) and ahrs (pure Python) are measured in the same run, ahrs and
imufusion on a subset of IMUs/samples since they are slow.  Prints JSON with IMU-samples/s,
the full-trial time and the ratios to imufusion.

    .venv/bin/python bench/bench_filters.py
"""

from __future__ import annotations

import json
import os
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from fusion.filters import estimate_orientations  # noqa: E402

N_IMUS, SECONDS, RATE_HZ = 38, 75.0, 760.0


def trial_like_data(rng: np.random.Generator):
    """Readings of 38 sensors tumbling at ~1 rad/s with sensor noise (values only matter for
    realism of branches; the speed does not depend on them)."""
    n = int(SECONDS * RATE_HZ)
    t = np.arange(n) / RATE_HZ
    gyr = np.sin(t[:, None, None] * rng.uniform(0.5, 3, (1, N_IMUS, 3)) + rng.uniform(0, 6, (1, N_IMUS, 3)))
    R = Rotation.random(N_IMUS, random_state=1)
    acc = np.broadcast_to(R.inv().apply([0, 0, 9.81]), (n, N_IMUS, 3)) + rng.normal(0, 0.1, (n, N_IMUS, 3))
    mag = np.broadcast_to(R.inv().apply([0, 19.0, -45.0]), (n, N_IMUS, 3)) + rng.normal(0, 0.5, (n, N_IMUS, 3))
    return np.ascontiguousarray(acc), np.ascontiguousarray(gyr), np.ascontiguousarray(mag)


def best_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    acc, gyr, mag = trial_like_data(np.random.default_rng(0))
    n = acc.shape[0]
    full = n * N_IMUS
    estimate_orientations(acc[:100], gyr[:100], mag[:100], RATE_HZ)  # compile / load the numba cache
    t_madgwick = best_time(lambda: estimate_orientations(acc, gyr, mag, RATE_HZ, filter="madgwick"), 7)
    t_madgwick_6d = best_time(lambda: estimate_orientations(acc, gyr, None, RATE_HZ, filter="madgwick"), 3)
    sub_imus = 4
    t_vqf = best_time(lambda: estimate_orientations(acc[:, :sub_imus], gyr[:, :sub_imus], mag[:, :sub_imus],
                                                    RATE_HZ, filter="vqf"), 3)
    sub_n = 20000
    t_fusion = best_time(lambda: estimate_orientations(acc[:sub_n, :2], gyr[:sub_n, :2], mag[:sub_n, :2],
                                                       RATE_HZ, filter="fusion"), 3)
    from ahrs.filters import Madgwick as AhrsMadgwick

    ahrs_n = 3000

    def run_ahrs():
        f = AhrsMadgwick(frequency=RATE_HZ, gain=0.12)
        q = np.array([1.0, 0, 0, 0])
        for k in range(ahrs_n):
            q = f.updateMARG(q, gyr[k, 0], acc[k, 0], mag[k, 0])

    t_ahrs = best_time(run_ahrs, 1)
    rate = {
        "madgwick_numba": full / t_madgwick,
        "madgwick_numba_imu_only": full / t_madgwick_6d,
        "vqf": n * sub_imus / t_vqf,
        "imufusion": sub_n * 2 / t_fusion,
        "ahrs_madgwick": ahrs_n / t_ahrs,
    }
    print(json.dumps({
        "trial": {"imus": N_IMUS, "seconds": SECONDS, "rate_hz": RATE_HZ, "imu_samples": full},
        "imu_samples_per_s": {k: round(v) for k, v in rate.items()},
        "full_trial_s": {k: round(full / v, 4) for k, v in rate.items()},
        "ratio_to_imufusion": {k: round(v / rate["imufusion"], 2) for k, v in rate.items()},
        "goal": {"ratio_to_imufusion_min": 20, "full_trial_s_max": 0.15},
        # the machine is shared: absolute times scale with the load, ratios much less
        "load_average_1min": round(os.getloadavg()[0], 2), "cpu_count": os.cpu_count(),
        "measured_on": {"imufusion": f"{sub_n} samples x 2 IMUs", "vqf": f"{n} samples x {sub_imus} IMUs",
                        "ahrs": f"{ahrs_n} samples x 1 IMU"},
    }, indent=1))


if __name__ == "__main__":
    main()
