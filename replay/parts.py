"""The parts' 3-D things (info, frames, feature points, residual arrows, paths), columnar.

Every entity is written with one ``send_columns`` per root and timeline set, whatever
the number of parts: the part's rows are batched over parts with the ``part`` (and
``time``) timeline as index and ``.partition(lengths)`` for the several points of one
part. Two ways to lay the parts out (``roots``):

- *shared* (the shift layout): every part under one root, ``/world/part``. Each row
  replaces the previous part's, so scrubbing shows one part at a time; a part that
  lacks an entity (no fit: no ``actual``) gets a ``Clear`` row there, so the previous
  part's thing does not linger. A shift of thousands of parts is a few dozen chunks.
- *per part* (the one-part layout, a trace of a few runs): each part its own subtree
  ``/world/parts/{part}``, recursively cleared at the next part's index, so a reviewer
  can pick one run in the entity tree.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import rerun as rr

from replay.entities import (
    _ACTUAL_AXIS_MM,
    _ARROW_UI,
    _BLUE,
    _CYAN,
    _GREEN,
    _GREY,
    _LINE_UI,
    _MAGENTA,
    _NOMINAL_AXIS_MM,
    _ORANGE,
    _POINT_UI,
    _RED,
    _SURFACE_UI,
)

if TYPE_CHECKING:
    from replay.recording import _Groups, _Shift, _Writer

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
Mask = npt.NDArray[np.bool_]
Columns = Callable[[I64], Iterable[Any]]


def _xyzw(q_wxyz: F64) -> F64:
    # posetrail is scalar-first; rerun takes scalar-last: convert here, at the boundary.
    return q_wxyz[..., [1, 2, 3, 0]]


class _Ragged:
    """Rows of a table grouped by part (a filtered ``_Groups``): ``take(sel)`` gives the
    rows of parts ``sel`` in order and how many each part has."""

    def __init__(self, order: I64, counts: I64) -> None:
        self.order = order
        self.counts = counts
        self.stop = np.cumsum(counts)
        self.start = self.stop - counts

    @staticmethod
    def of(groups: _Groups, keep: Mask, n_parts: int) -> _Ragged:
        """``groups``' rows where ``keep`` (a mask over the table's rows)."""
        code = np.repeat(np.arange(n_parts), groups.stop - groups.start)
        ok = keep[groups.order] if groups.order.size else np.zeros(0, dtype=np.bool_)
        order = groups.order[ok]
        return _Ragged(order, np.bincount(code[ok], minlength=n_parts).astype(np.int64))

    def take(self, sel: I64) -> tuple[I64, I64]:
        lengths = self.counts[sel]
        total = int(lengths.sum())
        first = np.repeat(self.start[sel] - (np.cumsum(lengths) - lengths), lengths)
        return self.order[np.arange(total) + first], lengths


def _signed_mm(r: float) -> str:
    """``" +0.012 mm"``; ``" ±0.000 mm"`` when it rounds to 0 (no sign to speak of)."""
    return f" {r:+.3f} mm" if round(r, 3) != 0 else " ±0.000 mm"


def _splat(values: Sequence[Any], n: int) -> Any:
    """One value per row (rerun broadcasts a single instance over a row's points)."""
    return np.tile(np.asarray(values), (n, 1)) if n else np.zeros((0, len(values)))


def write_parts(
    w: _Writer,
    s: _Shift,
    roots: Sequence[str],
    shared: bool,
    residual_scale: float,
    normal_mm: float,
) -> None:
    """Every part's subtree under ``roots[i]`` (see the module docstring); surface
    points' normals drawn ``normal_mm`` long."""
    if s.n == 0:
        return
    everyone = np.arange(s.n)
    if not shared:
        for i in range(1, s.n):  # one part at a time in the 3-D view
            w.by_part(
                roots[i - 1],
                s,
                everyone[i : i + 1],
                lambda sel: rr.Clear.columns(is_recursive=[True]),
            )
    by_root: dict[str, list[int]] = {}
    for i, root in enumerate(roots):
        by_root.setdefault(root, []).append(i)
    feats = _Features.build(s, residual_scale, normal_mm)
    paths = _Paths.build(s)
    for root, members in by_root.items():
        group = np.asarray(members, dtype=np.int64)
        _Root(w, s, group, shared).write(root, feats, paths)


class _Root:
    """One root's entities for the parts ``group``."""

    def __init__(self, w: _Writer, s: _Shift, group: I64, shared: bool) -> None:
        self.w, self.s, self.group, self.shared = w, s, group, shared

    def send(self, entity: str, has: Mask, make: Columns) -> None:
        """``make(sel)`` for the group's parts where ``has``; a Clear row for the others
        when the root is shared (nothing at all when no part has the entity)."""
        rows = self.group[has[self.group]]
        if rows.size == 0:
            return
        self.w.by_part(entity, self.s, rows, make)
        rest = self.group[~has[self.group]]
        if self.shared and rest.size:
            self.w.by_part(
                entity, self.s, rest, lambda sel: rr.Clear.columns(is_recursive=[False] * sel.size)
            )

    def write(self, root: str, feats: _Features, paths: _Paths) -> None:
        s = self.s
        label = np.array(s.label, dtype=object)
        info = {
            name: np.array([v or "-" for v in vals], dtype=object) for name, vals in s.info.items()
        }
        part_id = np.array(s.part_id, dtype=object)

        def part_info(sel: I64) -> Iterable[Any]:
            extra = {"label": label[sel].tolist()} if self.shared else {}
            return rr.AnyValues.columns(  # type: ignore[no-any-return]
                part_id=part_id[sel].tolist(),
                part_seq=s.seq[sel],
                **extra,
                **{name: v[sel].tolist() for name, v in info.items()},  # "" is dropped
            )

        self.send(root, np.ones(s.n, dtype=np.bool_), part_info)
        frame_O = f"{root}/nominal"
        for entity, ok, t, q, axis in (
            (frame_O, s.W_O_ok, s.t_W_O, s.q_W_O, _NOMINAL_AXIS_MM),
            (f"{root}/actual", s.W_M_ok, s.t_W_M, s.q_W_M, _ACTUAL_AXIS_MM),
        ):
            self.send(entity, ok, _transform(t, q, axis))
        for name, (ragged, make) in feats.entities.items():
            self.send(f"{frame_O}/features/{name}", ragged.counts > 0, make)
        for name, (ragged, make) in paths.entities.items():
            self.send(f"{root}/paths/{name}", ragged.counts >= 2, make)


def _transform(t: F64, q_wxyz: F64, axis_mm: float) -> Columns:
    def make(sel: I64) -> Iterable[Any]:
        return [
            *rr.Transform3D.columns(translation=t[sel], quaternion=_xyzw(q_wxyz[sel])),
            *rr.TransformAxes3D.columns(axis_length=np.full(sel.size, axis_mm)),
        ]

    return make


class _Features:
    """Per feature entity (nominal, measured, surface, outliers, normals, residuals) its
    rows per part and how to make its columns for a selection of parts."""

    def __init__(self, entities: dict[str, tuple[_Ragged, Columns]]) -> None:
        self.entities = entities

    @staticmethod
    def build(s: _Shift, residual_scale: float, normal_mm: float) -> _Features:
        n = s.n
        fid = s.feature_id
        nominal, measured, fitted = s.nominal_O, s.measured_O, s.fitted_O
        surface = s.surface
        kind = np.where(surface, "surface", "point").astype(object)
        # A point's residual is a distance; a surface point's is signed (along R·n), and
        # without one (no solution) there is none to show.
        res = np.where(
            np.isfinite(s.residual_mm) | surface,
            s.residual_mm,
            np.linalg.norm(measured - fitted, axis=1),
        )
        placed = np.zeros(len(fid), dtype=np.bool_)  # points of parts with a usable T_W_O
        g = s.feature_groups
        placed[g.order] = np.repeat(s.W_O_ok, g.stop - g.start)
        m_ok = placed & np.isfinite(measured).all(axis=1)
        nominal_rows = _Ragged.of(g, placed & np.isfinite(nominal).all(axis=1), n)
        inliers = _Ragged.of(g, m_ok & ~s.outlier & ~surface, n)
        touches = _Ragged.of(g, m_ok & ~s.outlier & surface, n)
        outliers = _Ragged.of(g, m_ok & s.outlier, n)
        normals = _Ragged.of(g, m_ok & surface & np.isfinite(s.normal).all(axis=1), n)
        arrows = _Ragged.of(g, m_ok & np.isfinite(fitted).all(axis=1), n)
        # The residual of a part whose residuals are all finite; an empty cell for any
        # other (a NaN would also make equal recordings compare unequal).
        res_finite = np.isfinite(res)

        def values(rows: I64, lengths: I64) -> list[Any]:
            """Feature ids, kinds and residuals for the selection panel."""
            starts = np.cumsum(lengths) - lengths
            all_ok = np.ones(lengths.size, dtype=np.bool_)
            has = lengths > 0
            if rows.size:
                all_ok[has] = np.logical_and.reduceat(res_finite[rows], starts[has])
            keep = np.repeat(all_ok, lengths)
            return [
                *rr.AnyValues.columns(
                    feature_id=fid[rows].tolist(), kind=kind[rows].tolist()
                ).partition(lengths),
                *rr.AnyValues.columns(residual_mm=res[rows][keep]).partition(
                    np.where(all_ok, lengths, 0)
                ),
            ]

        def labels(rows: I64, suffix: str) -> list[str]:
            """``"hole 1 0.010 mm"``; a surface point's residual with its sign."""
            out = []
            for f, r, sf in zip(
                fid[rows].tolist(), res[rows].tolist(), surface[rows].tolist(), strict=True
            ):
                value = "" if not np.isfinite(r) else _signed_mm(r) if sf else f" {r:.3f} mm"
                out.append(f"{f}{suffix}{value}")
            return out

        def points_nominal(sel: I64) -> Iterable[Any]:
            rows, lengths = nominal_rows.take(sel)
            return [
                *rr.Points3D.columns(positions=nominal[rows]).partition(lengths),
                *rr.Points3D.columns(
                    colors=_splat(_BLUE, sel.size), radii=np.full(sel.size, _POINT_UI)
                ),
                *rr.AnyValues.columns(feature_id=fid[rows].tolist()).partition(lengths),
            ]

        def points_measured(
            ragged: _Ragged, colour: tuple[int, int, int], suffix: str, radius: float | None = None
        ) -> Columns:
            def make(sel: I64) -> Iterable[Any]:
                rows, lengths = ragged.take(sel)
                radii = {} if radius is None else {"radii": np.full(sel.size, radius)}
                return [
                    *rr.Points3D.columns(
                        positions=measured[rows], labels=labels(rows, suffix)
                    ).partition(lengths),
                    *rr.Points3D.columns(colors=_splat(colour, sel.size), **radii),
                    *values(rows, lengths),
                ]

            return make

        def normal_arrows(sel: I64) -> Iterable[Any]:
            # From the measured point along the face's nominal normal (out of the
            # material), in {O}: the line the search ran along, backwards.
            rows, lengths = normals.take(sel)
            colours = np.where(s.outlier[rows, None], _RED, _CYAN).astype(np.uint8)
            return [
                *rr.Arrows3D.columns(
                    origins=measured[rows],
                    vectors=s.normal[rows] * normal_mm,
                    colors=colours,
                ).partition(lengths),
                *rr.Arrows3D.columns(radii=np.full(sel.size, _ARROW_UI)),
                *values(rows, lengths),
            ]

        def residual_arrows(sel: I64) -> Iterable[Any]:
            rows, lengths = arrows.take(sel)
            colours = np.where(s.outlier[rows, None], _RED, _MAGENTA).astype(np.uint8)
            return [
                *rr.Arrows3D.columns(
                    origins=fitted[rows],
                    vectors=(measured[rows] - fitted[rows]) * residual_scale,
                    colors=colours,
                ).partition(lengths),
                *values(rows, lengths),
            ]

        return _Features(
            {
                "nominal": (nominal_rows, points_nominal),
                "measured": (inliers, points_measured(inliers, _GREEN, "")),
                # Over the nominal point (blue, a millimetre or so away along the normal).
                "surface": (touches, points_measured(touches, _CYAN, "", _SURFACE_UI)),
                "outliers": (outliers, points_measured(outliers, _RED, " outlier")),
                "normals": (normals, normal_arrows),
                "residuals": (arrows, residual_arrows),
            }
        )


class _Paths:
    """Per path entity (nominal, corrected, executed) one strip per part, in {W}."""

    def __init__(self, entities: dict[str, tuple[_Ragged, Columns]]) -> None:
        self.entities = entities

    @staticmethod
    def build(s: _Shift) -> _Paths:
        n = s.n
        out: dict[str, tuple[_Ragged, Columns]] = {}
        for name, xyz, colour in (
            ("nominal", s.program_nominal_W, _GREY),
            ("corrected", s.program_corrected_W, _GREEN),
        ):
            finite = np.asarray(np.isfinite(xyz).all(axis=1), dtype=np.bool_)
            ragged = _Ragged.of(s.program_groups, finite, n)
            out[name] = (ragged, _strips(ragged, xyz, colour))
        # Executed: positions into path_kept, grouped by part in time order.
        kept_xyz = s.path_xyz[s.path_kept]
        ragged = _Ragged.of(s.path_kept_groups, np.ones(len(kept_xyz), dtype=np.bool_), n)
        out["executed"] = (ragged, _strips(ragged, kept_xyz, _ORANGE))
        return _Paths(out)


_STRIP_TYPE = rr.components.LineStrip3DBatch._ARROW_DATATYPE


def strip_array(xyz: F64, lengths: I64) -> pa.Array:
    """Line strips (consecutive rows of ``xyz``, ``lengths`` each) as rerun's LineStrip3D
    Arrow array, built from two buffers: rerun converts a list of per-strip arrays one
    strip at a time (0.13 s for the 4,500 strips of an 8-hour shift)."""
    offsets = np.zeros(lengths.size + 1, dtype=np.int32)
    np.cumsum(lengths, out=offsets[1:])
    flat = np.ascontiguousarray(xyz, dtype=np.float32).reshape(-1)
    points = pa.FixedSizeListArray.from_arrays(
        pa.array(flat, pa.float32()), type=_STRIP_TYPE.value_type
    )
    return pa.ListArray.from_arrays(pa.array(offsets), points, type=_STRIP_TYPE)


def _strips(ragged: _Ragged, xyz: F64, colour: tuple[int, int, int]) -> Columns:
    def make(sel: I64) -> Iterable[Any]:
        rows, lengths = ragged.take(sel)
        return [
            *rr.LineStrips3D.columns(strips=strip_array(xyz[rows], lengths)),
            *rr.LineStrips3D.columns(
                colors=_splat(colour, sel.size), radii=np.full(sel.size, _LINE_UI)
            ),
        ]

    return make
