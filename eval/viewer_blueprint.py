"""The default layouts stored in the recordings (rerun.blueprint), so the viewer opens on the
analyst's screen instead of guessing one.

A trial (`trial_blueprint`): on the left the 3D view, large — both skeletons (and the simulator's
truth), both clouds, the IMUs; the fitted body is there but hidden — with the colour legend
under it; on the right the 12 joint errors in one time-series view on a shared degree axis,
the fit's confidence, the sensor displacement (and IR distances in a tab), and each camera's
depth image.  A second tab holds the report.  The time panel is on the trial timeline with
the motion (after the T-pose) selected.  A session (`session_blueprint`): Table III.
"""

from __future__ import annotations

from collections.abc import Sequence

import rerun.blueprint as rrb

from eval.rerun_log import TIMELINE

ERROR_GROUPS = {"torso_head": "torso and head", "arms": "arms", "legs": "legs"}


def error_group(joint_label: str) -> str:
    """The errors/ group of one of the paper's joints: torso_head, arms or legs."""
    if "shoulder" in joint_label or "forearm" in joint_label:
        return "arms"
    if any(part in joint_label for part in ("thigh", "shin", "foot")):
        return "legs"
    return "torso_head"


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


def trial_blueprint(*, cameras: Sequence[str], motion_s: tuple[float, float], error_max_deg: float,
                    has_body: bool, has_ir: bool) -> rrb.Blueprint:
    """The default layout of a trial's recording.

    cameras : camera names (entities world/<cam>).  motion_s : (start, end) of the motion on the
    timeline, s.  error_max_deg : top of the joint-error axis, degrees.
    """
    hidden = {"world/body": rrb.EntityBehavior(visible=False)} if has_body else {}
    view3d = rrb.Spatial3DView(
        origin="world", name="3D: ground truth, garment, clouds, IMUs",
        # The depth images are shown in 2D; under their pinholes they would be drawn a second time as clouds.
        contents=["+ $origin/**", *[f"- /world/{cam}/image/**" for cam in cameras]],
        overrides=hidden)
    legend = rrb.TextDocumentView(origin="docs/legend", name="Legend")
    errors = rrb.TimeSeriesView(origin="errors", name="Joint error, Euler norm (°)",
                                axis_y=rrb.ScalarAxis(range=(0.0, float(error_max_deg)), zoom_lock=False),
                                plot_legend=rrb.PlotLegend(visible=True))
    confidence = rrb.TimeSeriesView(origin="fit", name="Fit confidence: inliers (%) and residual (mm)",
                                    plot_legend=rrb.PlotLegend(visible=True))
    displacement = rrb.TimeSeriesView(origin="displacement", name="Sensor displacement from the T-pose (°)",
                                      plot_legend=rrb.PlotLegend(visible=True))
    lower = rrb.Tabs(displacement, rrb.TimeSeriesView(origin="ir", name="IR distance (mm)"), active_tab=0) \
        if has_ir else displacement
    images = rrb.Horizontal(*[rrb.Spatial2DView(origin=f"world/{cam}/image", name=f"{cam} depth")
                              for cam in cameras])
    right = rrb.Vertical(errors, confidence, lower, images, row_shares=[4, 2, 2, 3]) if cameras \
        else rrb.Vertical(errors, confidence, lower, row_shares=[4, 2, 2])
    trial = rrb.Horizontal(rrb.Vertical(view3d, legend, row_shares=[6, 1]), right, column_shares=[3, 2], name="Trial")
    report = rrb.TextDocumentView(origin="docs/report", name="Report")
    start, end = motion_s
    return rrb.Blueprint(
        rrb.Tabs(trial, report, active_tab=0),
        rrb.TimePanel(timeline=TIMELINE, time_selection=rrb.components.AbsoluteTimeRange(_ns(start), _ns(end)),
                      state="expanded"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        auto_views=False, auto_layout=False)


def session_blueprint() -> rrb.Blueprint:
    """The session recording's layout: Table III."""
    return rrb.Blueprint(rrb.TextDocumentView(origin="docs/table_iii", name="Table III"),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed"), auto_views=False, auto_layout=False)
