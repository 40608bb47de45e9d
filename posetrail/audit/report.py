"""``posetrail audit DIR``: the post-shift report of a store, and its terminal summary.

The terminal gets a summary (parts per status and fixture, SPC alarms, worst offenders);
:mod:`.html` lays the same :class:`AuditReport` out as one self-contained HTML file.

Charted parts are those whose pose was determined (the value is finite), in production
order: MCAP ``start_ns``, then log and ``part_seq``. The statistics are :mod:`.spc`;
this module only gathers the data.
"""

from __future__ import annotations

import math
import re
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Final, TextIO

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc

from correct import Status, Tolerances
from posetrail.errors import UsageError
from posetrail.progress import Progress
from posetrail.store import INGEST_COUNTS, LOG_KEY, Store, open_store, read_ingest
from replay.columns import f64_column

from .spc import Capability, Ewma, ImrLimits, RuleHits, capability, ewma, imr_limits
from .spc import western_electric as we_rules

F64 = npt.NDArray[np.float64]


_WORST: Final = 10
MIN_CHART: Final = 3  # fewer charted values than this: no limits, no chart
_PROGRESS_DELAY_S: Final = 0.7  # a quicker audit draws no progress bar at all


@dataclass(frozen=True)
class Param:
    column: str
    label: str
    unit: str
    lsl: float | None
    usl: float | None
    spec_note: str


def spec_params(tol: Tolerances) -> tuple[Param, ...]:
    """The charted parameters and the spec limits their Cpk is computed against.

    The correct stage gates the translation *norm* and the rotation *angle*; a single
    component's limits are taken equal to those gates (``±max_translation_mm`` for
    px/py/pz, ``±max_rotation_deg`` for A/C), a necessary condition of passing them.
    The fit RMS is one-sided (USL only).
    """
    t, r = tol.max_translation_mm, tol.max_rotation_deg
    t_note = f"±{t:g} mm (per component; gate on |t| ≤ {t:g} mm)"
    r_note = f"±{r:g}° (per angle; gate on the rotation angle ≤ {r:g}°)"
    return (
        Param("A_deg", "A", "°", -r, r, r_note),
        Param("C_deg", "C", "°", -r, r, r_note),
        Param("px_mm", "px", "mm", -t, t, t_note),
        Param("py_mm", "py", "mm", -t, t, t_note),
        Param("pz_mm", "pz", "mm", -t, t, t_note),
        Param(
            "fit_rms_mm",
            "fit RMS",
            "mm",
            None,
            tol.max_fit_rms_mm,
            f"USL {tol.max_fit_rms_mm:g} mm (one-sided)",
        ),
    )


@dataclass(frozen=True)
class Chart:
    """One fixture's series of one parameter, with its limits and alarms."""

    fixture_id: str
    param: Param
    values: F64
    part_ids: tuple[str, ...]
    start_ns: npt.NDArray[np.int64]  # 0 where unknown
    limits: ImrLimits
    rules: RuleHits
    ewma: Ewma
    capability: Capability | None

    @property
    def alarm(self) -> bool:
        return bool(self.rules.any.any() or self.ewma.flags.any())


@dataclass(frozen=True)
class OutOfTolerance:
    part_id: str
    fixture_id: str
    log: str
    part_seq: int
    start_ns: int | None
    gates: tuple[str, ...]
    reason: str
    severity: float  # worst value / limit over the gates


@dataclass(frozen=True)
class AuditReport:
    store: str
    n_parts: int
    statuses: tuple[str, ...]
    counts: Mapping[str, Mapping[str, int]]  # fixture -> status -> count ("total" too)
    charts: tuple[Chart, ...]
    skipped: tuple[tuple[str, str, int], ...]  # (fixture, parameter, n) too short to chart
    out_of_tolerance: tuple[OutOfTolerance, ...]
    worst: tuple[OutOfTolerance, ...]
    not_ok: tuple[OutOfTolerance, ...]  # degenerate, insufficient, incomplete, ...
    tolerances: Tolerances
    params: tuple[Param, ...]
    lineage: tuple[Mapping[str, object], ...]
    first_ns: int | None
    last_ns: int | None
    seconds: Mapping[str, float] = field(default_factory=dict)


_PART_COLUMNS: Final = (
    "part_id",
    "part_seq",
    "fixture_id",
    "status",
    "status_reason",
    "start_ns",
    "A_deg",
    "C_deg",
    "px_mm",
    "py_mm",
    "pz_mm",
    "qw",
    "qx",
    "qy",
    "qz",
    "fit_rms_mm",
    "fit_max_mm",
    "path_max_mm",
    "source_file",
    "source_sha256",
    "posetrail_version",
    "config_hash",
)
_GATE: Final = re.compile(r"([A-Za-z_]+) [-+0-9.eE]+(?:[a-z]*)? > ")


def _severity(t: pa.Table, tol: Tolerances) -> F64:
    """Worst ``value / limit`` over the correct stage's gates, per part (NaN if unsolved)."""
    xyz = np.stack([f64_column(t, c) for c in ("px_mm", "py_mm", "pz_mm")], axis=1)
    q = np.stack([f64_column(t, c) for c in ("qw", "qx", "qy", "qz")], axis=1)
    rot_deg = np.rad2deg(2.0 * np.arctan2(np.linalg.norm(q[:, 1:], axis=1), np.abs(q[:, 0])))
    ratios = np.stack(
        [
            np.linalg.norm(xyz, axis=1) / tol.max_translation_mm,
            rot_deg / tol.max_rotation_deg,
            f64_column(t, "fit_rms_mm") / tol.max_fit_rms_mm,
            f64_column(t, "fit_max_mm") / tol.max_fit_max_mm,
            f64_column(t, "path_max_mm") / tol.max_path_max_mm,
        ],
        axis=1,
    )
    with np.errstate(all="ignore"):
        return np.asarray(np.nanmax(np.where(np.isfinite(ratios), ratios, -np.inf), axis=1))


def _read_parts(store: Store) -> pa.Table:
    try:
        dataset = store.dataset("parts")
    except FileNotFoundError as exc:
        raise UsageError(f"{store.uri} is not a posetrail store: no parts/ dataset") from exc
    names = set(dataset.schema.names)
    missing = [c for c in (*_PART_COLUMNS, LOG_KEY) if c not in names]
    if missing:
        raise UsageError(f"{store.uri}/parts lacks column(s): {', '.join(missing)}")
    table = dataset.to_table(columns=[*_PART_COLUMNS, LOG_KEY])
    # Production order: MCAP start time (unknown last), then log and part_seq.
    start = pc.fill_null(table.column("start_ns"), np.iinfo(np.int64).max)
    table = table.append_column("_order_ns", start)
    return table.sort_by(
        [("_order_ns", "ascending"), (LOG_KEY, "ascending"), ("part_seq", "ascending")]
    )


def _read_lineage(store: Store, parts: pa.Table) -> tuple[Mapping[str, object], ...]:
    keys = [LOG_KEY, "source_file", "source_sha256", "posetrail_version", "config_hash"]
    by_log = (
        parts.group_by(keys)
        .aggregate([("part_id", "count"), ("start_ns", "min"), ("start_ns", "max")])
        .sort_by([("start_ns_min", "ascending"), (LOG_KEY, "ascending")])
        .to_pylist()
    )
    ingest = {
        str(row[LOG_KEY]): row for row in read_ingest(store, (*INGEST_COUNTS, "stopped_at_byte"))
    }
    return tuple({**row, **ingest.get(str(row[LOG_KEY]), {})} for row in by_log)


def _record(row: Mapping[str, object], severity: float) -> OutOfTolerance:
    reason = str(row["status_reason"] or "")
    start = row["start_ns"]
    return OutOfTolerance(
        part_id=str(row["part_id"]),
        fixture_id=str(row["fixture_id"]),
        log=str(row[LOG_KEY]),
        part_seq=int(str(row["part_seq"])),
        start_ns=int(str(start)) if start is not None else None,
        gates=tuple(dict.fromkeys(_GATE.findall(reason))),
        reason=reason,
        severity=severity,
    )


def audit_store(
    location: Path | str | Store,
    tolerances: Tolerances | None = None,
    *,
    progress: bool | None = None,
) -> AuditReport:
    """Read the store's parts, count, chart and rank them; nothing is written."""
    tol = tolerances if tolerances is not None else Tolerances()
    params = spec_params(tol)
    t0 = time.perf_counter()
    store = open_store(location)
    parts = _read_parts(store)
    t_read = time.perf_counter()

    fixtures_col = [str(v) for v in parts.column("fixture_id").to_pylist()]
    fixtures = sorted(set(fixtures_col))
    status_col = np.array([str(v) for v in parts.column("status").to_pylist()], dtype=object)
    statuses = tuple(dict.fromkeys([*(s.value for s in Status), *sorted(set(status_col))]))
    fixture_arr = np.array(fixtures_col, dtype=object)
    counts: dict[str, dict[str, int]] = {}
    for fixture in [*fixtures, "total"]:
        sel = status_col if fixture == "total" else status_col[fixture_arr == fixture]
        counts[fixture] = {s: int((sel == s).sum()) for s in statuses}

    severity = _severity(parts, tol)
    rows = parts.select(
        ["part_id", "fixture_id", LOG_KEY, "part_seq", "start_ns", "status", "status_reason"]
    ).to_pylist()
    oot_idx = np.flatnonzero(status_col == Status.OUT_OF_TOLERANCE.value)
    oot = tuple(_record(rows[i], float(severity[i])) for i in oot_idx)
    worst = tuple(sorted(oot, key=lambda r: -r.severity)[:_WORST])
    other_idx = np.flatnonzero(
        (status_col != Status.OK.value) & (status_col != Status.OUT_OF_TOLERANCE.value)
    )
    not_ok = tuple(_record(rows[i], math.nan) for i in other_idx)

    ids = np.array([str(v) for v in parts.column("part_id").to_pylist()], dtype=object)
    start = np.asarray(pc.fill_null(parts.column("start_ns"), 0).to_numpy(), dtype=np.int64)
    charts: list[Chart] = []
    skipped: list[tuple[str, str, int]] = []
    values = {p.column: f64_column(parts, p.column) for p in params}
    with Progress(
        len(fixtures) * len(params),
        unit="charts",
        parts=False,
        label="SPC",
        enabled=progress is not False,
        tty_only=progress is None,  # None: only on a terminal
        delay_s=_PROGRESS_DELAY_S,
    ) as bar:
        for fixture in fixtures:
            in_fixture = fixture_arr == fixture
            for p in params:
                bar.step(f"SPC {fixture} {p.label}")
                sel = np.flatnonzero(in_fixture & np.isfinite(values[p.column]))
                if sel.size < MIN_CHART:
                    skipped.append((fixture, p.label, int(sel.size)))
                    bar.advance()
                    continue
                charts.append(_chart(fixture, p, values[p.column][sel], ids[sel], start[sel]))
                bar.advance()
    t_spc = time.perf_counter()

    known = start[np.asarray(pc.is_valid(parts.column("start_ns")).to_numpy(), dtype=bool)]
    return AuditReport(
        store=store.uri,
        n_parts=parts.num_rows,
        statuses=statuses,
        counts=counts,
        charts=tuple(charts),
        skipped=tuple(skipped),
        out_of_tolerance=oot,
        worst=worst,
        not_ok=not_ok,
        tolerances=tol,
        params=params,
        lineage=_read_lineage(store, parts),
        first_ns=int(known.min()) if known.size else None,
        last_ns=int(known.max()) if known.size else None,
        seconds={"read": t_read - t0, "spc": t_spc - t_read},
    )


def _chart(
    fixture: str, p: Param, x: F64, ids: npt.NDArray[np.object_], start: npt.NDArray[np.int64]
) -> Chart:
    lim = imr_limits(x)
    cap = capability(x, lsl=p.lsl, usl=p.usl) if lim.sigma > 0 else None
    return Chart(
        fixture_id=fixture,
        param=p,
        values=x,
        part_ids=tuple(str(v) for v in ids),
        start_ns=start,
        limits=lim,
        rules=we_rules(x, lim.center, lim.sigma),
        ewma=ewma(x, lim.center, lim.sigma),
        capability=cap,
    )


# --------------------------------------------------------------------------- terminal


def fmt_time(ns: int | None) -> str:
    if ns is None:
        return "-"
    return datetime.fromtimestamp(ns / 1e9, tz=UTC).strftime("%Y-%m-%d %H:%M:%S")


def fmt_num(v: float, digits: int = 4) -> str:
    if math.isinf(v):
        return "∞" if v > 0 else "-∞"
    return f"{v:.{digits}g}"


_SHORT: Final = {
    "ok": "ok",
    "out_of_tolerance": "out_tol",
    "degenerate": "degen",
    "insufficient_points": "insuff",
    "incomplete": "incompl",
}


def print_audit(report: AuditReport, *, file: TextIO | None = None) -> None:
    out = sys.stdout if file is None else file

    def w(line: str = "") -> None:
        print(line, file=out)

    logs = len(report.lineage)
    w(
        f"posetrail audit: {report.store} — {report.n_parts} parts in {logs} log(s), "
        f"MCAP time {fmt_time(report.first_ns)} → {fmt_time(report.last_ns)} UTC"
    )
    heads = [_SHORT.get(s, s) for s in report.statuses]
    width = max(12, *(len(f) for f in report.counts))
    w(f"  {'fixture':<{width}} {'parts':>6} " + " ".join(f"{h:>8}" for h in heads))
    for fixture, c in report.counts.items():
        total = sum(c.values())
        w(f"  {fixture:<{width}} {total:>6} " + " ".join(f"{c[s]:>8}" for s in report.statuses))

    w("")
    w("  SPC per fixture (I-MR limits mean ± 2.66·MR̄; WE rules 1-4; EWMA λ=0.2, L=3):")
    w(
        f"  {'fixture':<{width}} {'param':<8} {'n':>6} {'mean':>10} {'LCL':>10} {'UCL':>10}"
        f" {'R1':>4} {'R2':>4} {'R3':>4} {'R4':>4} {'EWMA':>5} {'Cpk':>7}  alarm"
    )
    for ch in report.charts:
        lim, (r1, r2, r3, r4) = ch.limits, ch.rules.counts()
        cpk = fmt_num(ch.capability.cpk, 3) if ch.capability else "-"
        w(
            f"  {ch.fixture_id:<{width}} {ch.param.label:<8} {lim.n:>6} {fmt_num(lim.center):>10}"
            f" {fmt_num(lim.lcl):>10} {fmt_num(lim.ucl):>10} {r1:>4} {r2:>4} {r3:>4} {r4:>4}"
            f" {int(ch.ewma.flags.sum()):>5} {cpk:>7}  {'DRIFT?' if ch.alarm else ''}"
        )
    for fixture, label, n in report.skipped:
        w(f"  {fixture:<{width}} {label:<8} {n:>6}  too few values to chart")

    w("")
    if report.worst:
        w(f"  worst offenders ({len(report.out_of_tolerance)} out of tolerance; pull these):")
        for r in report.worst:
            w(
                f"    {r.part_id:<24} {r.fixture_id:<10} ×{r.severity:<6.3g} "
                f"{','.join(r.gates) or '-':<22} {r.reason}"
            )
    else:
        w("  no part out of tolerance")
    if report.not_ok:
        w(f"  not measured ({len(report.not_ok)}):")
        for r in report.not_ok[:_WORST]:
            w(f"    {r.part_id:<24} {r.fixture_id:<10} {r.reason}")
        if len(report.not_ok) > _WORST:
            w(f"    ... and {len(report.not_ok) - _WORST} more")
