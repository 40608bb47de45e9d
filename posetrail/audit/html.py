"""The audit report as one self-contained HTML file (inline SVG, no scripts, no external
resources): individuals and moving-range charts per fixture and parameter, the Western
Electric rules and an EWMA drift flag, Cpk against the tolerances, the parts out of
tolerance with the gate that failed, and the lineage of every input log.
"""

from __future__ import annotations

import html
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt

from posetrail import __version__
from posetrail.errors import UsageError
from posetrail.store import LOG_KEY

from .report import (
    MIN_CHART,
    AuditReport,
    Chart,
    OutOfTolerance,
    fmt_num,
    fmt_time,
)

F64 = npt.NDArray[np.float64]


# --------------------------------------------------------------------------- HTML

_W: Final = 580
_H_I: Final = 190
_H_MR: Final = 110
_PAD_L: Final = 62
_PAD_R: Final = 12
_PAD_T: Final = 18
_PAD_B: Final = 22
_MAX_DRAWN: Final = 1200  # points per polyline before the min/max envelope kicks in
_MAX_MARKS: Final = 400

_CSS: Final = """
body{font:14px/1.4 system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:24px;color:#222;
background:#fff}
h1{font-size:22px;margin:0 0 4px}h2{font-size:18px;margin:28px 0 8px;border-bottom:1px solid
#ddd}h3{font-size:15px;margin:16px 0 6px}
table{border-collapse:collapse;margin:6px 0}td,th{border:1px solid #ddd;padding:3px 8px;
text-align:right}th{background:#f4f4f4}td.l,th.l{text-align:left}
.bad{background:#fde2e0}.warn{background:#fff3cd}.ok{background:#e6f4ea}
.grid{display:flex;flex-wrap:wrap;gap:10px}.chart{border:1px solid #e5e5e5;padding:4px;
width:580px;flex:0 0 auto}
.small{color:#666;font-size:12px}code{font-size:12px}
"""


def _esc(text: object) -> str:
    return html.escape(str(text), quote=True)


def _envelope(y: F64, buckets: int) -> tuple[F64, F64]:
    """(x, y) of a min/max envelope: two points per bucket keep every spike visible."""
    n = y.size
    edges = np.linspace(0, n, buckets + 1).astype(np.int64)
    lo_i = np.minimum.reduceat(y, edges[:-1])
    hi_i = np.maximum.reduceat(y, edges[:-1])
    mid = (edges[:-1] + np.maximum(edges[1:] - 1, edges[:-1])) / 2.0
    xs = np.repeat(mid, 2)
    ys = np.stack([lo_i, hi_i], axis=1).ravel()
    return xs, ys


def _svg_series(
    y: F64,
    hlines: Sequence[tuple[float, str, str]],
    marks: npt.NDArray[np.bool_],
    height: int,
    title: str,
    overlay: tuple[F64, F64, F64] | None = None,
    overlay_marks: npt.NDArray[np.bool_] | None = None,
) -> str:
    """One chart: the series, horizontal limit lines, red marks at alarms; optional EWMA
    overlay (z, ucl, lcl) in purple. Pure SVG, sized in pixels."""
    n = y.size
    lo = [float(np.min(y)), *(v for v, _, _ in hlines)]
    hi = [float(np.max(y)), *(v for v, _, _ in hlines)]
    if overlay is not None:
        lo.append(float(np.min(overlay[2])))
        hi.append(float(np.max(overlay[1])))
    y0, y1 = min(lo), max(hi)
    if not y1 > y0:
        y0, y1 = y0 - 1.0, y1 + 1.0
    span = y1 - y0
    y0, y1 = y0 - 0.06 * span, y1 + 0.06 * span
    pw, ph = _W - _PAD_L - _PAD_R, height - _PAD_T - _PAD_B

    def sx(i: F64) -> F64:
        return _PAD_L + (i / max(n - 1, 1)) * pw

    def sy(v: F64) -> F64:
        return _PAD_T + (1.0 - (v - y0) / (y1 - y0)) * ph

    def poly(x: F64, v: F64, style: str) -> str:
        pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(sx(x), sy(v), strict=True))
        return f'<polyline fill="none" {style} points="{pts}"/>'

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{_W}" height="{height}" '
        f'viewBox="0 0 {_W} {height}" role="img"><title>{_esc(title)}</title>',
        f'<rect x="{_PAD_L}" y="{_PAD_T}" width="{pw}" height="{ph}" fill="#fafafa" '
        'stroke="#ccc"/>',
        f'<text x="{_PAD_L}" y="13" font-size="12" font-weight="600">{_esc(title)}</text>',
    ]
    for v, label, colour in hlines:
        yy = float(sy(np.array(v)))
        parts.append(
            f'<line x1="{_PAD_L}" x2="{_W - _PAD_R}" y1="{yy:.1f}" y2="{yy:.1f}" '
            f'stroke="{colour}" stroke-dasharray="5,3" stroke-width="1.2"/>'
            f'<text x="{_PAD_L - 4}" y="{yy + 4:.1f}" font-size="10" text-anchor="end" '
            f'fill="{colour}">{_esc(label)} {_esc(fmt_num(v, 3))}</text>'
        )
    idx = np.arange(n, dtype=np.float64)
    if n > _MAX_DRAWN:
        ex, ey = _envelope(y, _MAX_DRAWN // 2)
        parts.append(poly(ex, ey, 'stroke="#1a73e8" stroke-width="1"'))
    else:
        parts.append(poly(idx, y, 'stroke="#1a73e8" stroke-width="1.2"'))
        if n <= 200:
            dots = "".join(
                f'<circle cx="{a:.1f}" cy="{b:.1f}" r="2"/>'
                for a, b in zip(sx(idx), sy(y), strict=True)
            )
            parts.append(f'<g fill="#1a73e8">{dots}</g>')
    if overlay is not None:
        z, ucl, lcl = overlay
        for series, style in (
            (z, 'stroke="#8e24aa" stroke-width="1.4"'),
            (ucl, 'stroke="#8e24aa" stroke-width="0.8" stroke-dasharray="2,2"'),
            (lcl, 'stroke="#8e24aa" stroke-width="0.8" stroke-dasharray="2,2"'),
        ):
            if n > _MAX_DRAWN:
                ex, ey = _envelope(series, _MAX_DRAWN // 2)
                parts.append(poly(ex, ey, style))
            else:
                parts.append(poly(idx, series, style))
    for mask, colour, shape in (
        (marks, "#d93025", "circle"),
        (overlay_marks, "#8e24aa", "rect"),
    ):
        if mask is None or not mask.any():
            continue
        hit = np.flatnonzero(mask)
        if hit.size > _MAX_MARKS:  # an even sample over the shift, not the first few
            hit = hit[np.linspace(0, hit.size - 1, _MAX_MARKS).astype(np.int64)]
        source = y if shape == "circle" or overlay is None else overlay[0]
        xs, ys = sx(hit.astype(np.float64)), sy(source[hit])
        if shape == "circle":
            g = "".join(
                f'<circle cx="{a:.1f}" cy="{b:.1f}" r="3.5"/>' for a, b in zip(xs, ys, strict=True)
            )
        else:
            g = "".join(
                f'<rect x="{a - 3:.1f}" y="{b - 3:.1f}" width="6" height="6"/>'
                for a, b in zip(xs, ys, strict=True)
            )
        parts.append(f'<g fill="{colour}" fill-opacity="0.85">{g}</g>')
    parts.append(
        f'<text x="{_PAD_L}" y="{height - 6}" font-size="10" fill="#666">part 1</text>'
        f'<text x="{_W - _PAD_R}" y="{height - 6}" font-size="10" fill="#666" '
        f'text-anchor="end">part {n}'
        + (" (min/max envelope)" if n > _MAX_DRAWN else "")
        + (
            f"; alarms: {_MAX_MARKS} of {int(marks.sum())} marked"
            if int(marks.sum()) > _MAX_MARKS
            else ""
        )
        + "</text></svg>"
    )
    return "".join(parts)


def _chart_html(ch: Chart) -> str:
    lim, p = ch.limits, ch.param
    hits = ch.rules.any
    i_svg = _svg_series(
        ch.values,
        [(lim.ucl, "UCL", "#d93025"), (lim.center, "X̄", "#188038"), (lim.lcl, "LCL", "#d93025")],
        hits,
        _H_I,
        f"{ch.fixture_id} · {p.label} ({p.unit}) — individuals, EWMA",
        overlay=(ch.ewma.z, ch.ewma.ucl, ch.ewma.lcl),
        overlay_marks=ch.ewma.flags,
    )
    mr = np.abs(np.diff(ch.values))
    mr_svg = _svg_series(
        mr,
        [(lim.mr_ucl, "UCL", "#d93025"), (lim.mr_bar, "MR̄", "#188038")],
        mr > lim.mr_ucl,
        _H_MR,
        f"{ch.fixture_id} · {p.label} — moving range",
    )
    r1, r2, r3, r4 = ch.rules.counts()
    n_mr = int((mr > lim.mr_ucl).sum())
    first_alarm = ""
    any_hits = np.flatnonzero(hits | ch.ewma.flags)
    if any_hits.size:
        k = int(any_hits[0])
        first_alarm = f" First alarm at part {k + 1}: <code>{_esc(ch.part_ids[k])}</code>."
    return (
        f'<div class="chart">{i_svg}<br>{mr_svg}<div class="small">n={lim.n}, '
        f"rule hits R1 {r1} · R2 {r2} · R3 {r3} · R4 {r4} · EWMA {int(ch.ewma.flags.sum())}"
        f" · MR above UCL {n_mr}."
        f"{first_alarm}</div></div>"
    )


def _cls(n: int, kind: str) -> str:
    return f' class="{kind}"' if n else ""


def render_html(report: AuditReport) -> str:
    """The whole report as one HTML string (no scripts, no external references)."""
    out: list[str] = []
    a = out.append
    a('<!DOCTYPE html><html lang="en"><head><meta charset="utf-8">')
    a(f"<title>posetrail audit — {_esc(report.store)}</title><style>{_CSS}</style></head><body>")
    a("<h1>posetrail post-shift audit</h1>")
    a(
        f'<div class="small">store <code>{_esc(report.store)}</code> · {report.n_parts} parts in '
        f"{len(report.lineage)} log(s) · MCAP time {fmt_time(report.first_ns)} → "
        f"{fmt_time(report.last_ns)} UTC · report by posetrail {__version__}, "
        f"{datetime.now(tz=UTC).strftime('%Y-%m-%d %H:%M:%S')} UTC</div>"
    )

    a("<h2>Summary</h2><table><tr><th class=l>fixture</th><th>parts</th>")
    a("".join(f"<th>{_esc(s)}</th>" for s in report.statuses) + "</tr>")
    for fixture, c in report.counts.items():
        cells = "".join(
            f"<td{_cls(c[s], 'ok' if s == 'ok' else 'bad')}>{c[s]}</td>" for s in report.statuses
        )
        a(f"<tr><td class=l>{_esc(fixture)}</td><td>{sum(c.values())}</td>{cells}</tr>")
    a("</table>")

    a("<h2>Process control</h2>")
    a(
        '<p class="small">Individuals (I) and moving-range (MR) charts per fixture, parts in '
        "production order (MCAP start time). Limits: X̄ ± 2.66·MR̄ (σ = MR̄/1.128); MR chart "
        "UCL 3.267·MR̄. Red dots: Western Electric rules — 1: a point beyond 3σ; 2: two of three "
        "beyond 2σ on one side; 3: four of five beyond 1σ on one side; 4: eight in a row on one "
        "side — flagged at the point that completes the pattern. Purple: EWMA (λ = 0.2, L = 3) "
        "with its limits; squares mark EWMA alarms (slow drift). Cpk uses σ = MR̄/1.128, Ppk the "
        "sample standard deviation.</p>"
    )
    a(
        "<table><tr><th class=l>fixture</th><th class=l>parameter</th><th>n</th><th>X̄</th>"
        "<th>LCL</th><th>UCL</th><th>MR̄</th><th>R1</th><th>R2</th><th>R3</th><th>R4</th>"
        "<th>EWMA</th><th class=l>spec</th><th>Cpk</th><th>Ppk</th></tr>"
    )
    for ch in report.charts:
        lim, (r1, r2, r3, r4) = ch.limits, ch.rules.counts()
        n_ewma = int(ch.ewma.flags.sum())
        cap = ch.capability
        cpk_cls = (
            ""
            if cap is None
            else (
                " class=bad"
                if cap.cpk < 1.0
                else (" class=warn" if cap.cpk < 1.33 else " class=ok")
            )
        )
        a(
            f"<tr><td class=l>{_esc(ch.fixture_id)}</td><td class=l>{_esc(ch.param.label)} "
            f"({_esc(ch.param.unit)})</td><td>{lim.n}</td><td>{fmt_num(lim.center)}</td>"
            f"<td>{fmt_num(lim.lcl)}</td><td>{fmt_num(lim.ucl)}</td><td>{fmt_num(lim.mr_bar)}</td>"
            f"<td{_cls(r1, 'bad')}>{r1}</td><td{_cls(r2, 'bad')}>{r2}</td>"
            f"<td{_cls(r3, 'warn')}>{r3}</td><td{_cls(r4, 'warn')}>{r4}</td>"
            f"<td{_cls(n_ewma, 'bad')}>{n_ewma}</td><td class=l>{_esc(ch.param.spec_note)}</td>"
            f"<td{cpk_cls}>{fmt_num(cap.cpk, 3) if cap else '-'}</td>"
            f"<td>{fmt_num(cap.ppk, 3) if cap else '-'}</td></tr>"
        )
    a("</table>")
    short: dict[str, list[str]] = {}
    for fixture, label, n in report.skipped:
        short.setdefault(fixture, []).append(f"{label} ({n})")
    for fixture, labels in short.items():
        a(
            f'<p class="small">Fixture {_esc(fixture)}: too few determined values to chart '
            f"(fewer than {MIN_CHART}): {_esc(', '.join(labels))}.</p>"
        )
    fixtures = list(dict.fromkeys(ch.fixture_id for ch in report.charts))
    for fixture in fixtures:
        a(f"<h3>Fixture {_esc(fixture)}</h3><div class=grid>")
        a("".join(_chart_html(ch) for ch in report.charts if ch.fixture_id == fixture))
        a("</div>")

    a(f"<h2>Out of tolerance ({len(report.out_of_tolerance)})</h2>")
    _part_table(a, sorted(report.out_of_tolerance, key=lambda r: -r.severity), gates=True)
    a(f"<h2>Not measured ({len(report.not_ok)})</h2>")
    _part_table(a, list(report.not_ok), gates=False)

    tol = report.tolerances
    a("<h2>Tolerances and spec limits</h2><table><tr><th class=l>gate</th><th>limit</th></tr>")
    for name, value in (
        ("translation |t| (mm)", tol.max_translation_mm),
        ("rotation angle (°)", tol.max_rotation_deg),
        ("fit RMS (mm)", tol.max_fit_rms_mm),
        ("fit max (mm)", tol.max_fit_max_mm),
        ("path max (mm)", tol.max_path_max_mm),
    ):
        a(f"<tr><td class=l>{name}</td><td>{value:g}</td></tr>")
    a(
        "</table><table><tr><th class=l>parameter</th><th>LSL</th><th>USL</th>"
        "<th class=l>basis</th></tr>"
    )
    for p in report.params:
        lsl = "-" if p.lsl is None else f"{p.lsl:g}"
        usl = "-" if p.usl is None else f"{p.usl:g}"
        a(
            f"<tr><td class=l>{_esc(p.label)} ({_esc(p.unit)})</td><td>{lsl}</td><td>{usl}</td>"
            f"<td class=l>{_esc(p.spec_note)}</td></tr>"
        )
    a("</table>")

    a(
        "<h2>Lineage</h2><table><tr><th class=l>log</th><th class=l>source file</th>"
        "<th class=l>sha256</th><th>parts</th><th class=l>posetrail</th><th class=l>config</th>"
        "<th>read</th><th>decoded</th><th>ignored</th><th>lost</th><th class=l>flags</th></tr>"
    )
    for row in report.lineage:
        flags = [k for k in ("truncated", "damaged") if row.get(k)]
        a(
            f"<tr><td class=l><code>{_esc(row[LOG_KEY])}</code></td>"
            f"<td class=l>{_esc(row['source_file'])}</td>"
            f"<td class=l><code>{_esc(row['source_sha256'])}</code></td>"
            f"<td>{_esc(row['part_id_count'])}</td>"
            f"<td class=l>{_esc(row['posetrail_version'])}</td>"
            f"<td class=l><code>{_esc(row['config_hash'])}</code></td>"
            + "".join(
                f"<td>{_esc(row.get(k, '-'))}</td>"
                for k in ("messages_read", "messages_decoded", "messages_ignored", "messages_lost")
            )
            + f"<td class={'bad' if flags else 'l'}>{_esc(', '.join(flags) or '-')}</td></tr>"
        )
    a("</table></body></html>")
    return "".join(out)


def _part_table(a: Callable[[str], None], rows: Sequence[OutOfTolerance], *, gates: bool) -> None:
    if not rows:
        a('<p class="small">none</p>')
        return
    head = "<th class=l>gate failed</th><th>×limit</th>" if gates else ""
    a(
        "<table><tr><th class=l>part</th><th class=l>fixture</th><th class=l>log</th>"
        f"<th>part_seq</th><th class=l>start (UTC)</th>{head}<th class=l>reason</th></tr>"
    )
    for r in rows:
        extra = (
            f"<td class=l>{_esc(', '.join(r.gates) or '-')}</td><td>{fmt_num(r.severity, 3)}</td>"
            if gates
            else ""
        )
        a(
            f"<tr><td class=l><code>{_esc(r.part_id)}</code></td><td class=l>{_esc(r.fixture_id)}"
            f"</td><td class=l><code>{_esc(r.log)}</code></td><td>{r.part_seq}</td>"
            f"<td class=l>{fmt_time(r.start_ns)}</td>{extra}<td class=l>{_esc(r.reason)}</td></tr>"
        )
    a("</table>")


def write_html(report: AuditReport, path: Path) -> int:
    """Write :func:`render_html` to ``path`` atomically; returns the size in bytes."""
    if not path.parent.is_dir():
        raise UsageError(f"output directory does not exist: {path.parent}")
    text = render_html(report).encode("utf-8")
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(text)
    tmp.replace(path)
    return len(text)
