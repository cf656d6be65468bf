"""`gtcapture fuse --method …`, `gtcapture train` and the side-by-side evaluation, end to end on
a simulated IMU-only session."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fusion.learned import load_model
from gtcapture.cli import main
from gtcapture.errors import InputError
from gtcapture.stage_files import joint_angle_methods, joint_angles_path, read_joint_angles_csv


@pytest.mark.slow
def test_every_method_is_written_named_and_evaluated(imu_session_copy, tmp_path, capsys):
    session = imu_session_copy.path
    trials = sorted((session / "trials").iterdir())
    for trial in trials:
        assert main(["ingest", str(trial)]) == 0
    trial = trials[0]
    assert main(["fuse", str(trial), "--method", "paper", "constraints", "redundancy", "heading", "elbow_twist"]) == 0
    wearable = trial / "wearable"
    assert joint_angles_path(wearable, "paper").name == "joint_angles.csv"
    t_paper, q_paper = read_joint_angles_csv(joint_angles_path(wearable, "paper"))
    t_red, q_red = read_joint_angles_csv(joint_angles_path(wearable, "redundancy"))
    assert np.array_equal(t_paper, t_red) and q_red.shape == q_paper.shape
    assert not np.allclose(q_red, q_paper, equal_nan=True)  # a different estimator, not a copy
    _, q_twist = read_joint_angles_csv(joint_angles_path(wearable, "elbow_twist"))
    assert q_twist.shape == q_paper.shape and not np.allclose(q_twist, q_red, equal_nan=True)

    model_path = tmp_path / "correction.npz"
    assert main(["train", str(session), "--out", str(model_path)]) == 0
    model = load_model(model_path)
    assert [t["trial"] for t in model.trained_on["trials"]] == [t.name for t in trials]
    assert model_path.stat().st_size < 20_000
    capsys.readouterr()
    assert main(["fuse", str(trial), "--method", "learned"]) == 2
    assert "--method learned needs --model" in capsys.readouterr().err
    assert main(["fuse", str(trial), "--method", "learned", "--model", str(model_path)]) == 0

    provenance = json.loads((trial / "trial.json").read_text())["provenance"]
    assert provenance["wearable/joint_angles_redundancy.csv"]["settings"]["method"] == "redundancy"
    assert provenance["wearable/joint_angles.csv"]["settings"]["method"] == "paper"
    learned = provenance["wearable/joint_angles_learned.csv"]["settings"]
    assert learned["model"] == str(model_path) and "2 simulated trials" in learned["model_trained_on"]
    with np.load(trial / "wearable" / "orientations.npz") as z:
        assert list(z["methods"]) == ["learned"]  # the last run's

    assert main(["evaluate", str(session), "--no-rrd"]) == 0
    rows = [r.split(",") for r in (trial / "eval" / "methods.csv").read_text().splitlines()[1:]]
    assert {(r[0], r[1]) for r in rows} == {("truth", m) for m in ("paper", "constraints", "redundancy", "learned",
                                                                          "heading", "elbow_twist")}
    per_joint = {r.split(",")[0]: float(r.split(",")[1])
                 for r in (trial / "eval" / "per_joint.csv").read_text().splitlines()[1:]}
    paper = {r[2]: float(r[3]) for r in rows if r[1] == "paper"}
    assert paper == pytest.approx(per_joint, abs=1e-3)  # the default report is the paper's method
    assert "## Estimators side by side" in (trial / "eval" / "report.md").read_text()
    table = (session / "eval" / "table_iii_methods.csv").read_text().splitlines()
    assert table[0].startswith("ground_truth,method,motion,Middle spine")
    assert {tuple(r.split(",")[:3]) for r in table[1:]} == {("truth", m, "lower-arms") for m in
                                                            ("constraints", "elbow_twist", "heading", "learned",
                                                             "paper", "redundancy")}

    # a correction trained with the IR distances reads them from the trial's samples
    model_ir_path = tmp_path / "correction-ir.npz"
    assert main(["train", str(session), "--out", str(model_ir_path), "--ir"]) == 0
    model_ir = load_model(model_ir_path)
    assert model_ir.uses_ir and not model.uses_ir and "features with IR" in model_ir.trained_on["summary"]
    assert main(["fuse", str(trial), "--method", "learned", "--model", str(model_ir_path)]) == 0
    provenance = json.loads((trial / "trial.json").read_text())["provenance"]
    assert provenance["wearable/joint_angles_learned.csv"]["settings"]["model"] == str(model_ir_path)


def test_joint_angles_file_per_method(tmp_path):
    assert joint_angles_path(tmp_path, "paper") == tmp_path / "joint_angles.csv"
    assert joint_angles_path(tmp_path, "redundancy") == tmp_path / "joint_angles_redundancy.csv"
    (tmp_path / "joint_angles_learned.csv").write_text("")
    assert joint_angle_methods(tmp_path, ("paper", "learned", "constraints")) == ["learned"]
    with pytest.raises(InputError, match="identifier"):
        joint_angles_path(tmp_path, "../x")
