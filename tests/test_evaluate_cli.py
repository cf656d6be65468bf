import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from gtcapture.bvh import Bvh, write_bvh
from gtcapture.bvh_parse import read_bvh
from gtcapture.cli import main
from gtcapture.errors import FormatError
from gtcapture.stage_files import read_joint_angles_csv, write_confidence_csv, write_joint_angles_csv


def test_joint_angles_csv_round_trip(tmp_path):
    t = 1.0e4 + np.arange(50) / 760.0
    q = Rotation.random(50 * 12, random_state=2).as_quat().reshape(50, 12, 4)
    q[10, 3] = np.nan
    path = tmp_path / "joint_angles.csv"
    write_joint_angles_csv(path, t, q)
    t2, q2 = read_joint_angles_csv(path)
    np.testing.assert_allclose(t2, t, atol=1e-9)
    np.testing.assert_allclose(q2, q, atol=1e-8)
    assert np.all(np.isnan(q2[10, 3]))
    path.write_text("time,a\n0,1\n")
    with pytest.raises(FormatError, match="joint_angles.csv:1"):
        read_joint_angles_csv(path)


@pytest.mark.slow
def test_simulated_trial_end_to_end(imu_session_copy, capsys):
    """ingest → fuse → evaluate on a simulated trial (no depth): the pipeline's numbers."""
    out = imu_session_copy.path
    trial = out / "trials" / "lower-arms-01"
    for argv in (["ingest", str(trial)], ["fuse", str(trial)], ["evaluate", str(trial), "--no-rrd"]):
        assert main(argv) == 0
    rows = (trial / "eval" / "per_joint.csv").read_text().splitlines()[1:]
    mean = {r.split(",")[0]: float(r.split(",")[1]) for r in rows}
    assert len(mean) == 12
    # legs barely move in lower-arms: their errors stay small; the garment-borne arms err more
    assert max(mean[j] for j in ("Left shin", "Right shin", "Left thigh", "Right thigh")) < 15.0
    assert max(mean["Left forearm"], mean["Right forearm"]) > min(mean["Left shin"], mean["Right shin"])
    provenance = json.loads((trial / "trial.json").read_text())["provenance"]
    lag_truth_s = provenance["eval/report.md"]["settings"]["lag_s"]
    # the sleeves' backlash (docs/simulator.md, fabric lag) makes the garment trail the limbs: a
    # positive lag of tens of milliseconds (72 ms on this trial); a sign error or a clock offset breaks it
    assert 0.02 < lag_truth_s < 0.15
    assert f"lags the ground truth by {lag_truth_s * 1000:.1f} ms" in (trial / "eval" / "report.md").read_text()
    assert provenance["wearable/imu.npz"]["stage"] == "ingest"
    assert provenance["wearable/joint_angles.csv"]["settings"]["filter"] == "madgwick"
    assert provenance["eval/report.md"]["stage"] == "evaluate"
    assert json.loads((trial / "trial.json").read_text())["motion"] == "lower-arms"  # the rest is kept
    # Fig. 11: the forearm sleeves slip more than the jacket's torso
    disp = {r.split(",")[0]: float(r.split(",")[7]) for r in
            (trial / "eval" / "displacement.csv").read_text().splitlines()[1:]}
    assert disp["Head"] == 0.0  # the anchor
    assert min(disp["Left forearm"], disp["Right forearm"]) > disp["Torso"]
    assert main(["evaluate", str(out), "--no-rrd"]) == 0
    assert (out / "eval" / "table_iii.csv").read_text().startswith("motion,Middle spine")

    # a fitted skeleton, when present, is the ground truth: here a 30 Hz copy of the true motion
    truth = read_bvh(out / "truth" / trial.name / "motion.bvh")
    every = 3  # 100 Hz → 33 Hz, irregular host times as a Kinect's
    sub = Bvh(truth.skeleton, truth.frame_time_s * every, truth.motion[::every])
    write_bvh(trial / "gt" / "skeleton.bvh", sub)
    t0 = json.loads((trial / "trial.json").read_text())["t_start_host_s"]
    t_host = t0 + np.arange(sub.n_frames) * sub.frame_time_s
    write_confidence_csv(trial / "gt" / "confidence.csv", t_host, {"mean_residual_mm": np.full(len(t_host), 9.0)})
    assert main(["evaluate", str(trial), "--no-rrd"]) == 0
    lag_fit_s = json.loads((trial / "trial.json").read_text())["provenance"]["eval/report.md"]["settings"]["lag_s"]
    assert abs(lag_fit_s - lag_truth_s) < 0.005  # a 33 Hz ground truth finds the same lag
    report = (trial / "eval" / "report.md").read_text()
    assert "skeleton fitted to both Kinects" in report
    assert "off by 0.0° on average" in report  # the "fit" is the truth itself
    fitted = {r.split(",")[0]: float(r.split(",")[1]) for r in (trial / "eval" / "per_joint.csv").read_text().splitlines()[1:]}
    for joint in mean:  # same errors as against the truth, up to the coarser sampling
        assert abs(fitted[joint] - mean[joint]) < 1.5, joint
