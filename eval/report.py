"""Tables (csv), figures (png) and a readable report.md of one trial's or a session's errors.

Pure functions build the tables from arrays; `write_trial_report` and `write_motion_table` are
the I/O edge.  Figures are drawn with matplotlib's Agg backend (no screen needed).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from eval.metrics import (  # noqa: E402
    EULER_ORDER,
    angle_norm_profile_deg,
    error_correlation,
    error_vs_speed,
    joint_errors,
    joint_speed_dps,
    summary_by_joint,
)
from gtcapture import atomic  # noqa: E402
from gtcapture.body import PAPER_JOINTS, SEGMENT_LABELS  # noqa: E402
from gtcapture.tables import parse_number, read_csv_rows, write_csv  # noqa: E402

JOINT_LABELS = tuple(j.name for j in PAPER_JOINTS)


@dataclass
class TrialErrors:
    """Errors of one trial on the ground truth's frame times.

    t_s : (N,) s, trial clock.  q_gt, q_est : (N, 12, 4) xyzw joint rotations (PAPER_JOINTS).
    lag_s : estimated lag of the estimate behind the ground truth; lag_corr its peak correlation.
    """

    t_s: np.ndarray
    q_gt: np.ndarray
    q_est: np.ndarray
    lag_s: float
    lag_corr: float
    motion: str = ""

    def __post_init__(self):
        e = joint_errors(self.q_gt, self.q_est)
        self.euler_norm_deg = e["euler_norm_deg"]
        self.geodesic_deg = e["geodesic_deg"]
        self.speed_dps = joint_speed_dps(self.t_s, self.q_gt)


def per_joint_rows(err: TrialErrors) -> list[list]:
    eul, geo = summary_by_joint(err.euler_norm_deg), summary_by_joint(err.geodesic_deg)
    return [[JOINT_LABELS[k], eul["mean"][k], eul["std"][k], eul["median"][k], eul["p95"][k],
             geo["mean"][k], geo["std"][k], int(geo["n"][k])] for k in range(len(JOINT_LABELS))]


PER_JOINT_HEADER = ["joint", f"euler_norm_mean_deg({EULER_ORDER})", "euler_norm_std_deg", "euler_norm_median_deg",
                    "euler_norm_p95_deg", "geodesic_mean_deg", "geodesic_std_deg", "n"]


def _figures(err: TrialErrors, out_dir: Path) -> list[str]:
    names = []
    summ = summary_by_joint(err.euler_norm_deg)
    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.bar(range(12), summ["mean"], yerr=summ["std"], capsize=3, color="#4c72b0")
    ax.set_xticks(range(12), JOINT_LABELS, rotation=40, ha="right")
    ax.set_ylabel("error, Euler norm (deg)")
    ax.set_title("Joint-angle error per joint (cf. paper Fig. 7)")
    fig.tight_layout()
    names.append(_save(fig, out_dir / "per_joint.png"))

    fig, ax = plt.subplots(figsize=(9, 3.5))
    ax.plot(err.t_s - err.t_s[0], angle_norm_profile_deg(err.q_gt), label="ground truth")
    ax.plot(err.t_s - err.t_s[0], angle_norm_profile_deg(err.q_est), label="garment IMUs")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("mean joint-angle norm (deg)")
    ax.set_title("Over time (cf. paper Fig. 8)")
    ax.legend()
    fig.tight_layout()
    names.append(_save(fig, out_dir / "profile.png"))

    speed = error_vs_speed(err.euler_norm_deg, err.speed_dps)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    centres = np.where(np.isfinite(speed["hi"]), 0.5 * (speed["lo"] + speed["hi"]), speed["lo"] + 36)
    ax.errorbar(centres, speed["mean"], yerr=speed["std"], fmt="o-", capsize=3)
    ax.set_xlabel("joint speed (deg/s)")
    ax.set_ylabel("error (deg)")
    ax.set_title("Error against speed (cf. paper Fig. 9)")
    fig.tight_layout()
    names.append(_save(fig, out_dir / "speed.png"))

    corr = error_correlation(err.euler_norm_deg)
    fig, ax = plt.subplots(figsize=(6, 5))
    im = ax.imshow(corr, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(12), JOINT_LABELS, rotation=60, ha="right", fontsize=7)
    ax.set_yticks(range(12), JOINT_LABELS, fontsize=7)
    fig.colorbar(im, ax=ax)
    ax.set_title("Correlation of joint errors (cf. paper Fig. 10)")
    fig.tight_layout()
    names.append(_save(fig, out_dir / "correlation.png"))
    return names


def _save(fig, path: Path) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic.write_bytes(path, buf.getvalue())
    return path.name


METHODS_HEADER = ["ground_truth", "method", "joint", f"euler_norm_mean_deg({EULER_ORDER})", "geodesic_mean_deg", "n"]


def method_rows(by_method: dict[tuple[str, str], TrialErrors]) -> list[list]:
    """Rows of methods.csv: (ground truth, method) → the mean errors of every joint."""
    rows = []
    for (gt_name, method), err in by_method.items():
        eul, geo = summary_by_joint(err.euler_norm_deg), summary_by_joint(err.geodesic_deg)
        rows += [[gt_name, method, JOINT_LABELS[k], eul["mean"][k], geo["mean"][k], int(geo["n"][k])]
                 for k in range(len(JOINT_LABELS))]
    return rows


def _methods_markdown(rows: list[list]) -> list[str]:
    """The side-by-side table: a row per joint, a column per (ground truth, method)."""
    columns = list(dict.fromkeys((r[0], r[1]) for r in rows))
    cell = {(r[0], r[1], r[2]): r[3] for r in rows}
    lines = ["## Estimators side by side", "",
             f"Mean error per joint (Euler norm, {EULER_ORDER}, degrees) of every `gtcapture fuse --method` "
             "whose joint angles the trial has, against each ground truth (eval/methods.csv).", "",
             "| joint | " + " | ".join(f"{m} vs {g}" for g, m in columns) + " |",
             "|---|" + "---|" * len(columns)]
    lines += [f"| {j} | " + " | ".join(f"{cell[(g, m, j)]:.1f}" for g, m in columns) + " |" for j in JOINT_LABELS]
    return lines + [""]


def write_trial_report(err: TrialErrors, out_dir: Path, *, title: str, notes: list[str] = (),
                       displacement: dict | None = None,
                       by_method: dict[tuple[str, str], TrialErrors] | None = None) -> Path:
    """Write per_joint.csv, error_vs_speed.csv, error_correlation.csv, profile.csv, figures and report.md;
    with `displacement` (fusion.displacement.displacement_summary) also displacement.csv/png; with
    `by_method` ((ground truth name, method) → errors) also methods.csv and a side-by-side table."""
    out_dir = Path(out_dir)
    rows = per_joint_rows(err)
    write_csv(out_dir / "per_joint.csv", PER_JOINT_HEADER, rows)
    speed = error_vs_speed(err.euler_norm_deg, err.speed_dps)
    write_csv(out_dir / "error_vs_speed.csv", 
        ["speed_lo_dps", "speed_hi_dps", "error_mean_deg", "error_std_deg", "n"],
        zip(speed["lo"], speed["hi"], speed["mean"], speed["std"], speed["n"]))
    corr = error_correlation(err.euler_norm_deg)
    write_csv(out_dir / "error_correlation.csv", ["joint", *JOINT_LABELS],
              ([JOINT_LABELS[i], *corr[i]] for i in range(12)))
    write_csv(out_dir / "profile.csv", 
        ["t_s", "gt_mean_angle_deg", "est_mean_angle_deg"],
        zip(err.t_s, angle_norm_profile_deg(err.q_gt), angle_norm_profile_deg(err.q_est)))
    figures = _figures(err, out_dir)
    if displacement is not None:
        figures += write_displacement(displacement, out_dir)
    lines = [f"# {title}", "", *notes, "",
             f"Time alignment: the estimate lags the ground truth by {err.lag_s * 1000:.1f} ms "
             f"(speed-profile correlation {err.lag_corr:.3f}); errors are on {len(err.t_s)} ground-truth frames.", "",
             f"Error = rotation R_gtᵀ R_est per joint, as the norm of its Euler angles ({EULER_ORDER}, the paper's "
             "measure) and as the geodesic angle, degrees.", "",
             "| joint | Euler norm mean | std | median | p95 | geodesic mean | std |", "|---|---|---|---|---|---|---|"]
    lines += [f"| {r[0]} | {r[1]:.1f} | {r[2]:.1f} | {r[3]:.1f} | {r[4]:.1f} | {r[5]:.1f} | {r[6]:.1f} |" for r in rows]
    lines += [""]
    if by_method:
        rows = method_rows(by_method)
        write_csv(out_dir / "methods.csv", METHODS_HEADER, rows)
        lines += _methods_markdown(rows)
    lines += [*[f"![{f}]({f})" for f in figures], ""]
    return atomic.write_text(out_dir / "report.md", "\n".join(lines))


def write_displacement(summary: dict, out_dir: Path) -> list[str]:
    """displacement.csv (per segment: Euler mean and std of the displacement, geodesic mean and max,
    degrees) and displacement.png, as the paper's Fig. 11.  Returns the figure's file name."""
    order = summary["euler_order"]
    segs = summary["segments"]
    header = ["segment", *[f"{a.lower()}_mean_deg({order})" for a in order], *[f"{a.lower()}_std_deg" for a in order],
              "geodesic_mean_deg", "geodesic_max_deg", "imus"]
    rows = [[SEGMENT_LABELS[name], *v["euler_mean_deg"], *v["euler_std_deg"], v["geodesic_mean_deg"],
             v["geodesic_max_deg"], " ".join(map(str, v["imus"]))] for name, v in segs.items()]
    write_csv(Path(out_dir) / "displacement.csv", header, rows)
    fig, ax = plt.subplots(figsize=(9, 3.5))
    x = np.arange(len(segs))
    for k, axis in enumerate(order):
        ax.bar(x + (k - 1) * 0.27, [v["euler_mean_deg"][k] for v in segs.values()], 0.27,
               yerr=[v["euler_std_deg"][k] for v in segs.values()], capsize=2, label=f"{axis} ({order})")
    ax.set_xticks(x, [SEGMENT_LABELS[n] for n in segs], rotation=40, ha="right")
    ax.set_ylabel("displacement (deg)")
    ax.set_title("Sensor displacement from the T-pose mounting (cf. paper Fig. 11)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return [_save(fig, Path(out_dir) / "displacement.png")]


def motion_table(trials: list[TrialErrors]) -> tuple[list[str], np.ndarray]:
    """The paper's Table III: mean Euler-norm error per motion type (rows) and joint (columns)."""
    motions = sorted({t.motion for t in trials})
    table = np.array([np.nanmean(np.concatenate([t.euler_norm_deg for t in trials if t.motion == m]), axis=0)
                      for m in motions])
    return motions, table


def motion_table_markdown(trials: list[TrialErrors]) -> str:
    """Table III as markdown: mean Euler-norm error (degrees) per motion type and joint."""
    motions, table = motion_table(trials)
    lines = [f"# Table III: mean joint-angle error per motion type (Euler norm, {EULER_ORDER}, degrees)", "",
             "| motion | " + " | ".join(JOINT_LABELS) + " |", "|---" * (len(JOINT_LABELS) + 1) + "|"]
    lines += [f"| {m} | " + " | ".join(f"{v:.1f}" for v in row) + " |" for m, row in zip(motions, table)]
    return "\n".join(lines) + "\n"


def write_motion_table(trials: list[TrialErrors], path: Path) -> Path:
    motions, table = motion_table(trials)
    return _write_table(path, motions, table)


def _write_table(path: Path, motions: list[str], table: np.ndarray) -> Path:
    return write_csv(path, ["motion", *JOINT_LABELS], ([m, *row] for m, row in zip(motions, table)))


def motion_table_from_reports(reports: list[tuple[str, Path]], path: Path) -> Path:
    """Table III from trials already evaluated: (motion, TRIAL/eval/per_joint.csv) pairs; each
    joint's mean is weighted by its sample count n, so it equals `motion_table` over the samples."""
    sums: dict[str, np.ndarray] = {}
    counts: dict[str, np.ndarray] = {}
    for motion, csv_path in reports:
        _, rows = read_csv_rows(csv_path, required=PER_JOINT_HEADER, what="per-joint errors (run `gtcapture evaluate`)")
        mean = np.nan_to_num(np.array([parse_number(r[1]) for r in rows]))
        n = np.array([parse_number(r[-1]) for r in rows])
        sums[motion] = sums.get(motion, 0.0) + mean * n
        counts[motion] = counts.get(motion, 0.0) + n
    motions = sorted(sums)
    table = np.array([np.where(counts[m] > 0, sums[m] / np.maximum(counts[m], 1), np.nan) for m in motions])
    return _write_table(path, motions, table)


def methods_motion_table_from_reports(reports: list[tuple[str, Path]], path: Path) -> Path:
    """Table III per estimator from evaluated trials: (motion, TRIAL/eval/methods.csv) pairs →
    columns ground_truth, method, motion, then the mean Euler-norm error of every joint (weighted
    by sample count, as `motion_table_from_reports`)."""
    sums: dict[tuple[str, str, str], np.ndarray] = {}
    counts: dict[tuple[str, str, str], np.ndarray] = {}
    for motion, csv_path in reports:
        _, rows = read_csv_rows(csv_path, required=METHODS_HEADER, what="per-method errors (run `gtcapture evaluate`)")
        for gt_name, method, joint, mean, _, n in rows:
            key = (gt_name, method, motion)
            k = JOINT_LABELS.index(joint)
            sums.setdefault(key, np.zeros(len(JOINT_LABELS)))[k] += np.nan_to_num(parse_number(mean)) * parse_number(n)
            counts.setdefault(key, np.zeros(len(JOINT_LABELS)))[k] += parse_number(n)
    keys = sorted(sums)
    return write_csv(path, ["ground_truth", "method", "motion", *JOINT_LABELS],
                     ([*key, *np.where(counts[key] > 0, sums[key] / np.maximum(counts[key], 1), np.nan)] for key in keys))


def trial_joint_means(csv_path: Path) -> np.ndarray:
    """(12,) mean Euler-norm error per joint, degrees, of one trial's eval/per_joint.csv (JOINT_LABELS order)."""
    _, rows = read_csv_rows(csv_path, required=PER_JOINT_HEADER, what="per-joint errors (run `gtcapture evaluate`)")
    by_joint = {r[0]: parse_number(r[1]) for r in rows}
    return np.array([by_joint.get(label, np.nan) for label in JOINT_LABELS], dtype=np.float64)


def motion_table_over_trials(reports: list[tuple[str, Path]]) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Table III as the paper gives it: per motion type, the mean ± std over trials of each trial's
    mean error per joint.  reports: (motion, TRIAL/eval/per_joint.csv) pairs.  Returns motions,
    n_trials (M,), mean_deg (M, 12) and std_deg (M, 12) (sample std, NaN for a single trial)."""
    per_motion: dict[str, list[np.ndarray]] = {}
    for motion, csv_path in reports:
        per_motion.setdefault(motion, []).append(trial_joint_means(csv_path))
    motions = sorted(per_motion)
    stacks = [np.array(per_motion[m]) for m in motions]
    mean = np.array([np.nanmean(s, axis=0) for s in stacks]).reshape(len(motions), len(JOINT_LABELS))
    std = np.array([np.nanstd(s, axis=0, ddof=1) if len(s) > 1 else np.full(len(JOINT_LABELS), np.nan)
                    for s in stacks]).reshape(len(motions), len(JOINT_LABELS))
    return motions, np.array([len(s) for s in stacks]), mean, std


def write_motion_table_over_trials(reports: list[tuple[str, Path]], csv_path: Path, md_path: Path) -> tuple[Path, Path]:
    """table_iii_trials.csv (motion, n_trials, then <joint> mean and <joint> std columns, degrees)
    and a Markdown table of "mean ± std" cells, motions as rows, as the paper's Table III."""
    motions, n, mean, std = motion_table_over_trials(reports)
    header = ["motion", "n_trials", *[f"{j} {s}_deg" for j in JOINT_LABELS for s in ("mean", "std")]]
    rows = [[m, k, *np.stack([mu, sd], axis=1).reshape(-1)] for m, k, mu, sd in zip(motions, n, mean, std)]
    write_csv(csv_path, header, rows)

    def cell(mu: float, sd: float) -> str:
        return "–" if not np.isfinite(mu) else f"{mu:.1f}" + (f" ± {sd:.1f}" if np.isfinite(sd) else "")

    lines = ["Mean error (Euler norm, degrees) per motion type and joint, mean ± std over trials.", "",
             "| motion | trials | " + " | ".join(JOINT_LABELS) + " |", "|---|---|" + "---|" * len(JOINT_LABELS)]
    lines += [f"| {m} | {k} | " + " | ".join(cell(a, b) for a, b in zip(mu, sd)) + " |"
              for m, k, mu, sd in zip(motions, n, mean, std)]
    atomic.write_text(md_path, "\n".join(lines) + "\n")
    return Path(csv_path), Path(md_path)
