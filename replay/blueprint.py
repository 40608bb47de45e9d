"""The default blueprints: the *shift* layout and the one-part *trace* layout.

Both 3-D views have ``/world/focus`` as origin and an eye set from the parts' typical
size, so the current part fills the view without mouse work, and a grid line every 50 mm.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt
import rerun.blueprint as rrb

from replay.entities import (
    _DEFAULT_PART_SIZE_MM,
    _EYE_DIRECTION,
    _EYE_DISTANCE_PER_DIAGONAL,
    FOCUS,
    GRID_SPACING_MM,
    METRICS,
    NOTES,
    PART_RESIDUALS,
    PART_SUMMARY,
    STATUS,
    TIMELINE_PART,
    WORLD,
)

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Mask = npt.NDArray[np.bool_]


def default_blueprint(
    *,
    layout: Literal["shift", "part"] = "shift",
    part_size_mm: Sequence[float] | None = None,
    part_label: str = "",
) -> rrb.Blueprint:
    """The recording's default layout; time panel on ``part``, paused at the first part.

    ``shift``: the 3-D view, the residual and pose series, the status log. ``part``: the
    3-D view, the part's summary table (offsets, gates, features) and its residual per
    feature. The 3-D view's origin is ``/world/focus`` (the current part's frame at its
    bounding box), its eye is placed for a part of ``part_size_mm`` (x, y, z extent; a
    typical bracket when ``None``) to fill most of the view, its grid spaced
    :data:`GRID_SPACING_MM`.
    """
    view_3d = _part_view(part_size_mm, f"Part {part_label} (mm)" if part_label else "Part (mm)")
    # One document per view (a view shows a single text document), so tabs.
    notes = rrb.TextDocumentView(origin=f"{NOTES}/replay", name="Notes")
    lineage = rrb.TextDocumentView(origin=f"{NOTES}/lineage", name="Lineage")
    time_panel = rrb.TimePanel(timeline=TIMELINE_PART, play_state="paused")
    if layout == "part":
        return rrb.Blueprint(
            rrb.Horizontal(
                view_3d,
                rrb.Vertical(
                    rrb.Tabs(
                        rrb.TextDocumentView(origin=PART_SUMMARY, name="Offsets, gates, features"),
                        notes,
                        lineage,
                    ),
                    rrb.BarChartView(origin=PART_RESIDUALS, name="Residual per feature (mm)"),
                    row_shares=[3, 1],
                ),
                column_shares=[3, 2],
            ),
            time_panel,
            collapse_panels=False,
        )
    return rrb.Blueprint(
        rrb.Horizontal(
            view_3d,
            rrb.Vertical(
                rrb.TimeSeriesView(origin=f"{METRICS}/fit", name="Fit residual (mm)"),
                rrb.TimeSeriesView(origin=f"{METRICS}/path", name="Path deviation (mm)"),
                rrb.TimeSeriesView(origin=f"{METRICS}/angles", name="Rotation offset (deg)"),
                rrb.TimeSeriesView(origin=f"{METRICS}/offset", name="Translation offset (mm)"),
            ),
            rrb.Vertical(
                rrb.TextLogView(origin=STATUS, name="Part status"), rrb.Tabs(notes, lineage)
            ),
            column_shares=[4, 2, 2],
        ),
        time_panel,
        collapse_panels=False,
    )


def _part_view(part_size_mm: Sequence[float] | None, name: str) -> rrb.Spatial3DView:
    """A 3-D view in the current part's frame, the eye looking at the part's middle from
    front left above, far enough for its xy diagonal to fill most of the view."""
    size = np.asarray(_DEFAULT_PART_SIZE_MM if part_size_mm is None else part_size_mm, float)
    if size.shape != (3,) or not np.isfinite(size).all():
        size = np.asarray(_DEFAULT_PART_SIZE_MM)
    size = np.maximum(size, 1.0)
    target = np.array([0.0, 0.0, size[2] / 2])
    direction = np.asarray(_EYE_DIRECTION) / np.linalg.norm(_EYE_DIRECTION)
    distance = _EYE_DISTANCE_PER_DIAGONAL * float(np.hypot(size[0], size[1]))
    eye = target + distance * direction
    return rrb.Spatial3DView(
        origin=FOCUS,
        contents=f"{WORLD}/**",
        name=name,
        eye_controls=rrb.EyeControls3D(
            position=[float(v) for v in eye], look_target=[float(v) for v in target]
        ),
        line_grid=rrb.LineGrid3D(spacing=GRID_SPACING_MM),
    )
