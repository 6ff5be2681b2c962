"""The default layout, saved with every recording: 3D on the left, sensors in the middle, angles
right.

::

    ┌──────────────────────┬────────────────────┬──────────────────────┐
    │ Joint: ball & socket │ s0 field (mT)      │ q0 (deg)             │
    │ (3D, truth + pred.)  │ s1 field           │ q1                   │
    ├──────────────────────┤ s2 field           │ q2                   │
    │ Trackers | Session | │ s3 field           │ error (if predicted) │
    │ Events   (tabs)      │                    │ States (timeline)    │
    └──────────────────────┴────────────────────┴──────────────────────┘
"""

from __future__ import annotations

from dataclasses import dataclass

import rerun.blueprint as rrb


@dataclass(frozen=True)
class Layout:
    """What the recording holds, so the layout shows only views that have data."""

    sensor_count: int
    has_world: bool = False  # tracker poses (logs)
    has_events: bool = False
    has_error: bool = False  # predictions with a ground truth to compare with
    documents: tuple[str, ...] = ("session",)  # /metadata/<name> text documents
    sensor_ranges: tuple[
        tuple[float, float] | None, ...
    ] = ()  # y range per sensor plot (good readings)
    title: str = "joint-calib review"


def default_blueprint(layout: Layout) -> rrb.Blueprint:
    joint = rrb.Spatial3DView(
        origin="/joint",
        name="Joint: ball & socket",
        eye_controls=rrb.EyeControls3D(
            position=(0.07, -0.09, 0.07), look_target=(0, 0, 0), eye_up=(0, 0, 1)
        ),
    )
    tabs: list[rrb.View] = []
    if layout.has_world:
        tabs.append(rrb.Spatial3DView(origin="/world", name="Trackers (tracking world)"))
    for doc in layout.documents:
        tabs.append(rrb.TextDocumentView(origin=f"/metadata/{doc}", name=doc.capitalize()))
    if layout.has_events:
        tabs.append(rrb.TextLogView(origin="/events", name="Events"))
    left = rrb.Vertical(joint, rrb.Tabs(*tabs), row_shares=[3, 2]) if tabs else joint

    def sensor_view(k: int) -> rrb.TimeSeriesView:
        rng = layout.sensor_ranges[k] if k < len(layout.sensor_ranges) else None
        return rrb.TimeSeriesView(
            origin=f"/magnetic/s{k}",
            # x, y, z, |B| colours are fixed (red, green, blue, white);
            # the legend would hide the data
            name=f"s{k} field (mT): x y z |B|, × fault"
            + (" (y range: good readings)" if rng else ""),
            plot_legend=rrb.PlotLegend(visible=False),
            axis_y=rrb.ScalarAxis(range=rng) if rng else None,
        )

    sensors = [sensor_view(k) for k in range(layout.sensor_count)]
    middle = rrb.Vertical(*sensors) if len(sensors) <= 5 else rrb.Grid(*sensors, grid_columns=2)

    right_views: list[rrb.View] = [
        rrb.TimeSeriesView(
            origin=f"/angles/q{i}",
            name=f"q{i} (deg): target · truth · prediction",
            plot_legend=rrb.PlotLegend(rrb.Corner2D.LeftTop)
            if i == 0
            else rrb.PlotLegend(visible=False),
        )
        for i in range(3)
    ]
    if layout.has_error:
        right_views.append(rrb.TimeSeriesView(origin="/error", name="prediction error (deg)"))
    right_views.append(
        rrb.StateTimelineView(origin="/state", name="States: sensors · trackers · split")
    )
    right = rrb.Vertical(*right_views, row_shares=[2] * (len(right_views) - 1) + [3])

    return rrb.Blueprint(
        rrb.Horizontal(left, middle, right, column_shares=[3, 3, 3]),
        rrb.TimePanel(state="collapsed", timeline="log_time"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=False,
    )
