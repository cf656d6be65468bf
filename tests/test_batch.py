import numpy as np

from gtcapture.cli import main


def test_batch_runs_every_stage_then_resumes_without_redoing(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["simulate", str(out), "--motion", "arm-swing", "--seconds", "10", "--trials", "2",
                 "--no-depth", "--quiet", "--seed", "5"]) == 0
    assert main(["batch", str(out)]) == 0
    # no depth was simulated, so the skeleton fit does not apply
    assert "6 stage runs, 0 up to date, 2 not applicable, 0 failed" in capsys.readouterr().err
    table = (out / "eval" / "table_iii.csv").read_text().splitlines()
    assert table[0].startswith("motion,Middle spine") and table[1].startswith("arm-swing,")
    # the table from the trials' reports equals the one evaluate computes over all samples
    assert main(["evaluate", str(out), "--no-rrd"]) == 0
    again = (out / "eval" / "table_iii.csv").read_text().splitlines()
    np.testing.assert_allclose([float(v) for v in table[1].split(",")[1:]],
                               [float(v) for v in again[1].split(",")[1:]], atol=1e-3)
    capsys.readouterr()
    assert main(["batch", str(out)]) == 0  # everything is up to date now
    assert "0 stage runs, 6 up to date" in capsys.readouterr().err
    trial = next((out / "trials").iterdir())
    (trial / "wearable" / "imu.npz").unlink()  # a lost output is regenerated, and what follows it
    assert main(["batch", str(out)]) == 0
    assert "3 stage runs, 3 up to date" in capsys.readouterr().err
