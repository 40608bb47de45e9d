"""The one-part layout's documents: a part's offsets with sigmas, its gates and its
features as a small table, and its residuals per feature as a bar chart.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from typing import TYPE_CHECKING, Final

import numpy as np
import numpy.typing as npt
import rerun as rr

if TYPE_CHECKING:
    from replay.recording import _Shift, _Writer

from replay.entities import (
    _MAGENTA,
    _OFFSETS,
    _RED,
    PART_RESIDUALS,
    PART_SUMMARY,
    _md,
    held_dofs,
)

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Mask = npt.NDArray[np.bool_]


# --------------------------------------------------------------------------- one part

_GATES: Final = ("translation_mm", "rotation_deg", "fit_rms_mm", "fit_max_mm", "path_max_mm")
_NM_DIGITS: Final = 6  # decimals of a millimetre: 1 nm
_GATE_FINDING: Final = re.compile(r"\b(\w+) (\S+) > (\S+)")


def _tolerances(lineage: Mapping[str, str]) -> dict[str, float]:
    """``max_<gate>`` limits from a ``configuration`` lineage entry (JSON), if it has them."""
    try:
        config = json.loads(lineage.get("configuration", ""))
        tolerances = config.get("tolerances", {}) if isinstance(config, dict) else {}
    except (ValueError, AttributeError):
        return {}
    out: dict[str, float] = {}
    for gate in _GATES:
        value = tolerances.get(f"max_{gate}") if isinstance(tolerances, dict) else None
        if isinstance(value, int | float) and not isinstance(value, bool):
            out[gate] = float(value)
    return out


def _num(value: float, digits: int = 4) -> str:
    return f"{value:.{digits}g}" if np.isfinite(value) else "–"


def _signed(value: float, digits: int = 4) -> str:
    """``+0.012``: a surface point's residual with its sign; ``±0`` below a nanometre (an
    exactly determined pattern's residuals are rounding noise, without a sign)."""
    if not np.isfinite(value):
        return "–"
    return f"{value:+.{digits}g}" if round(value, _NM_DIGITS) != 0 else "±0"


def _write_part_summaries(w: _Writer, s: _Shift, lineage: Mapping[str, str]) -> None:
    """Per part a markdown summary (offsets with sigmas, gates, features) and a bar chart
    of the residual per feature, at the part's index: the one-part layout's panels."""
    rot_deg = np.rad2deg(
        2.0 * np.arctan2(np.linalg.norm(s.q_O_M[:, 1:], axis=1), np.abs(s.q_O_M[:, 0]))
    )
    gate_values = {
        "translation_mm": np.linalg.norm(s.t_O_M, axis=1),
        "rotation_deg": rot_deg,
        "fit_rms_mm": s.values["fit_rms_mm"],
        "fit_max_mm": s.values["fit_max_mm"],
        "path_max_mm": s.values["path_max_mm"],
    }
    limits = _tolerances(lineage)
    solved = np.asarray(np.isfinite(s.t_O_M).all(axis=1) & np.isfinite(s.q_O_M).all(axis=1))
    docs: list[str] = []
    for i in range(s.n):
        docs.append(_part_summary(s, i, gate_values, limits, bool(solved[i])))
        rows = s.feature_groups.rows(i)
        residual = s.residual_mm[rows]
        if rows.size and np.isfinite(residual).any():
            w.at_part(int(s.seq[i]), int(s.start_ns[i]) if s.has_t[i] else None)
            colour = _RED if bool(s.outlier[rows].any()) else _MAGENTA
            # Rounded to 1 nm: the bars of an exact fit's 1e-16 noise would fill the chart.
            bars = np.round(np.nan_to_num(residual), _NM_DIGITS) + 0.0  # no -0.0
            w.log(PART_RESIDUALS, rr.BarChart(bars, color=colour))
    w.by_part(
        PART_SUMMARY,
        s,
        np.arange(s.n),
        lambda sel: rr.TextDocument.columns(
            text=[docs[k] for k in sel.tolist()],
            media_type=[rr.MediaType.MARKDOWN.value] * int(sel.size),
        ),
    )


def _part_summary(
    s: _Shift,
    i: int,
    gate_values: Mapping[str, F64],
    limits: Mapping[str, float],
    solved: bool,
) -> str:
    info = {name: values[i] for name, values in s.info.items()}
    reason = info.get("status_reason", "")
    failed = {m[1]: m[3] for m in _GATE_FINDING.finditer(reason) if m[1] in _GATES}
    lines = [
        f"## {_md(s.label[i])}: {_md(info['status'] or '-')}",
        "",
        f"method **{_md(info['method'] or '-')}** · fixture {_md(info['fixture_id'] or '-')} · "
        f"program {_md(info['program_id'] or '-')} · job {_md(info['job_id'] or '-')} · "
        f"part_seq {int(s.seq[i])}",
    ]
    if reason:
        lines += ["", f"**{_md(reason)}**"]
    held = held_dofs(s.dofs[i])
    if held:  # all six solved: every row below has its value and sigma
        lines += ["", f"dofs **{_md(s.dofs[i])}** · held at 0: {', '.join(held)}"]
    lines += ["", "| offset T_O_M | value | σ |", "|---|---:|---:|"]
    for name in _OFFSETS:
        if name.split("_")[0] in held:  # not measured: no value, no sigma
            lines.append(f"| {name} | held at 0 |  |")
        else:
            lines.append(f"| {name} | {_num(s.values[name][i])} | {_num(s.sigma[name][i], 2)} |")
    lines += ["", "| gate | value | limit | |", "|---|---:|---:|---|"]
    for gate in _GATES:
        value = float(gate_values[gate][i])
        limit = failed.get(gate) or (_num(limits[gate]) if gate in limits else "")
        if gate in failed:
            verdict = "✗ over"
        elif not solved or not np.isfinite(value):
            verdict = "not gated"
        else:
            verdict = "✓"
        lines.append(f"| {gate} | {_num(value)} | {_md(limit)} | {verdict} |")
    rows = s.feature_groups.rows(i)
    if rows.size:
        # A surface point's residual is signed (out of the material positive).
        lines += ["", "| feature | kind | residual (mm) | |", "|---|---|---:|---|"]
        lines += [
            f"| {_md(f)} | {'surface' if sf else 'point'} | "
            f"{_signed(r) if sf else _num(r)} | {'outlier' if o else ''} |"
            for f, sf, r, o in zip(
                s.feature_id[rows].tolist(),
                s.surface[rows].tolist(),
                s.residual_mm[rows].tolist(),
                s.outlier[rows].tolist(),
                strict=True,
            )
        ]
    return "\n".join(lines) + "\n"
