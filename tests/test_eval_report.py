import numpy as np
from scipy.spatial.transform import Rotation

from eval.report import TrialErrors, motion_table, motion_table_markdown, write_motion_table, write_trial_report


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
