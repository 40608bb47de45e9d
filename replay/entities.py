"""The entity tree of a posetrail recording: its paths, timelines, app ids and colours.

Every entity path built from untrusted text (part ids, fixture ids) goes through
:func:`part_entity_path` / :func:`fixture_entity_path`, which escape it.
"""

from __future__ import annotations

from typing import Final, Literal

import numpy as np
import numpy.typing as npt
import rerun as rr

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Mask = npt.NDArray[np.bool_]


TIMELINE_TIME: Final = "time"
TIMELINE_PART: Final = "part"

WORLD: Final = "/world"
FIXTURES: Final = "/world/fixtures"
PARTS: Final = "/world/parts"
PART: Final = "/world/part"
"""The shift layout's one subtree for every part (the current part when scrubbing)."""
TCP: Final = "/world/robot/tcp"
METRICS: Final = "/metrics"
STATUS: Final = "/status"
NOTES: Final = "/notes"
FOCUS: Final = "/world/focus"
PART_SUMMARY: Final = "/part/summary"
PART_RESIDUALS: Final = "/part/residual_mm"

APP_SHIFT: Final = "posetrail"
APP_PART: Final = "posetrail-part"
Layout = Literal["auto", "shift", "part"]
"""``auto``: ``part`` when every part has the same ``part_id`` (a trace), else ``shift``."""

DEFAULT_RESIDUAL_SCALE: Final = 100.0
"""Residual arrows are drawn this many times their true length."""

_FIXTURE_AXIS_MM: Final = 60.0
_ACTUAL_AXIS_MM: Final = 40.0
_NOMINAL_AXIS_MM: Final = 25.0
_EMPTY_ID: Final = "<empty>"
_STATUS_OK: Final = "ok"

# RGB, one colour per kind of thing across every part.
_BLUE: Final = (66, 133, 244)
_GREEN: Final = (52, 168, 83)
_RED: Final = (234, 67, 53)
_ORANGE: Final = (251, 140, 0)
_GREY: Final = (158, 158, 158)
_MAGENTA: Final = (200, 60, 200)
_CYAN: Final = (0, 188, 212)  # surface points (touch searches) and their normals

GRID_SPACING_MM: Final = 50.0
"""One grid line every this many millimetres (every tenth line when zoomed out)."""
_DEFAULT_PART_SIZE_MM: Final = (400.0, 300.0, 50.0)
# Negative radii are UI points: the same on screen at any zoom.
_LINE_UI: Final = -1.5
_POINT_UI: Final = -5.0
_ARROW_UI: Final = -3.0
_SURFACE_UI: Final = -6.0
_EYE_DIRECTION: Final = (-0.35, -1.0, 0.75)  # in the part's frame: front left, above
_EYE_DISTANCE_PER_DIAGONAL: Final = 1.25  # eye distance / the part's xy diagonal

# (entity, parts column, series name) for the per-part residual and pose series.
_SERIES: Final = (
    (f"{METRICS}/fit/rms_mm", "fit_rms_mm", "fit rms (mm)"),
    (f"{METRICS}/fit/max_mm", "fit_max_mm", "fit max (mm)"),
    (f"{METRICS}/path/rms_mm", "path_rms_mm", "path rms (mm)"),
    (f"{METRICS}/path/max_mm", "path_max_mm", "path max (mm)"),
    (f"{METRICS}/angles/A_deg", "A_deg", "A (deg)"),
    (f"{METRICS}/angles/B_deg", "B_deg", "B (deg)"),
    (f"{METRICS}/angles/C_deg", "C_deg", "C (deg)"),
    (f"{METRICS}/offset/px_mm", "px_mm", "px (mm)"),
    (f"{METRICS}/offset/py_mm", "py_mm", "py (mm)"),
    (f"{METRICS}/offset/pz_mm", "pz_mm", "pz (mm)"),
)
_DEVIATION: Final = f"{METRICS}/deviation/executed_mm"
_OFFSETS: Final = ("A_deg", "B_deg", "C_deg", "px_mm", "py_mm", "pz_mm")
DOFS: Final = ("A", "C", "B", "px", "py", "pz")
"""The pose parameters in the contract's order, as ``parts/dofs`` names them."""

_NORMAL_ARROW_SHARE: Final = 0.1
_NORMAL_ARROW_RANGE_MM: Final = (10.0, 60.0)


def normal_arrow_mm(part_size_mm: tuple[float, float, float] | None) -> float:
    """How long a surface point's normal is drawn: a tenth of the parts' typical xy
    diagonal (50 mm for a 400 × 300 plate), within 10–60 mm, whole millimetres; short
    beside the part, long enough to tell its direction from the camera's distance."""
    size = _DEFAULT_PART_SIZE_MM if part_size_mm is None else part_size_mm
    diagonal = float(np.hypot(size[0], size[1]))
    if not np.isfinite(diagonal):
        diagonal = float(np.hypot(*_DEFAULT_PART_SIZE_MM[:2]))
    lo, hi = _NORMAL_ARROW_RANGE_MM
    return float(np.clip(round(_NORMAL_ARROW_SHARE * diagonal), lo, hi))


def part_entity_path(part_id: str) -> str:
    """Entity path of one part's subtree; ``part_id`` is untrusted text and escaped."""
    return f"{PARTS}/{_escape(part_id)}"


def fixture_entity_path(fixture_id: str) -> str:
    """Entity path of a fixture's nominal frame ``{O}``; ``fixture_id`` is escaped."""
    return f"{FIXTURES}/{_escape(fixture_id)}/nominal"


def _escape(text: str) -> str:
    # An empty segment is not a valid entity path part; show a placeholder instead.
    return str(rr.escape_entity_path_part(text if text else _EMPTY_ID))


def held_dofs(dofs: str) -> tuple[str, ...]:
    """The parameters a part's ``dofs`` (e.g. ``"C,px,py,pz"``) leave out, held at 0, in
    the contract's order; none when ``dofs`` is empty (no solution, or a table from
    before ``dofs``: nothing is known to be held)."""
    if not dofs:
        return ()
    solved = {d.strip() for d in dofs.split(",")}
    return tuple(d for d in DOFS if d not in solved)


def _md(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")
