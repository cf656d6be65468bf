import numpy as np
from scipy.spatial.transform import Rotation

from eval.report import TrialErrors, motion_table, motion_table_markdown, write_motion_table, write_trial_report
from gtcapture.tables import read_csv_numeric, read_csv_rows


def fake_trial(motion, offset_deg, n=300):
    t = np.arange(n) / 30.0
    rotvec = 0.5 * np.sin(t)[:, None, None] * np.ones((1, 12, 3))
    q_gt = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_quat().reshape(n, 12, 4)
    err = Rotation.from_euler("z", offset_deg, degrees=True)
    q_est = (Rotation.from_quat(q_gt.reshape(-1, 4)) * err).as_quat().reshape(n, 12, 4)
    return TrialErrors(t, q_gt, q_est, lag_s=0.01, lag_corr=0.99, motion=motion)


def test_trial_report_files_and_values(tmp_path):
    err = fake_trial("walking", 7.0)
    write_trial_report(err, tmp_path, title="t")
    text = (tmp_path / "per_joint.csv").read_text().splitlines()
    assert text[0].startswith("joint,euler_norm_mean_deg(ZXY)")
    assert len(text) == 13
    assert float(text[1].split(",")[1]) == 7.0
    for name in ("report.md", "per_joint.png", "profile.png", "speed.png", "correlation.png", "error_vs_speed.csv"):
        assert (tmp_path / name).stat().st_size > 0


def test_profile_and_error_correlation_read_back(tmp_path):
    """Errors about z that rise on six joints while they fall on the other six: the correlation
    table is +1 within each group and −1 across; profile.csv holds the mean joint-angle magnitude."""
    n = 300
    t = np.arange(n) / 30.0
    rotvec = 0.5 * np.sin(t)[:, None, None] * np.ones((1, 12, 3))
    q_gt = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_quat().reshape(n, 12, 4)
    sign = np.where(np.arange(12) < 6, 1.0, -1.0)
    err_deg = 5.0 + 3.0 * np.sin(t)[:, None] * sign  # (N, 12), always positive
    R_err = Rotation.from_euler("z", err_deg.reshape(-1, 1), degrees=True)
    q_est = (Rotation.from_quat(q_gt.reshape(-1, 4)) * R_err).as_quat().reshape(n, 12, 4)
    write_trial_report(TrialErrors(t, q_gt, q_est, lag_s=0.0, lag_corr=1.0, motion="m"), tmp_path, title="t")
    corr_header, corr_rows = read_csv_rows(tmp_path / "error_correlation.csv")
    assert corr_header[1:] == [r[0] for r in corr_rows] and len(corr_rows) == 12
    corr = np.array([[float(v) for v in r[1:]] for r in corr_rows])
    np.testing.assert_allclose(corr, np.outer(sign, sign), atol=1e-4)
    profile = read_csv_numeric(tmp_path / "profile.csv", required=["t_s", "gt_mean_angle_deg", "est_mean_angle_deg"])
    np.testing.assert_allclose(profile["t_s"], t, atol=1e-4)
    np.testing.assert_allclose(profile["gt_mean_angle_deg"], np.degrees(0.5 * np.sqrt(3) * np.abs(np.sin(t))), atol=1e-4)


def test_motion_table_groups_by_motion(tmp_path):
    trials = [fake_trial("boxing", 5.0), fake_trial("boxing", 15.0), fake_trial("walking", 2.0)]
    motions, table = motion_table(trials)
    assert motions == ["boxing", "walking"]
    np.testing.assert_allclose(table[0], 10.0, atol=1e-9)
    np.testing.assert_allclose(table[1], 2.0, atol=1e-9)
    write_motion_table(trials, tmp_path / "table.csv")
    assert (tmp_path / "table.csv").read_text().startswith("motion,Middle spine")


def test_motion_table_markdown_rows():
    text = motion_table_markdown([fake_trial("boxing", 5.0), fake_trial("walking", 2.0)])
    rows = [line for line in text.splitlines() if line.startswith("| ")]
    assert rows[0].startswith("| motion | Middle spine |")
    assert rows[1] == "| boxing | " + " | ".join(["5.0"] * 12) + " |"
    assert rows[2].startswith("| walking | 2.0 |")
