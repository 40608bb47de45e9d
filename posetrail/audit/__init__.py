"""Audit: what a quality engineer reads after a shift, and one part's history.

- :mod:`.spc` — SPC statistics: individuals / moving-range limits, Western Electric
  rules, EWMA, capability (Cp, Cpk);
- :mod:`.report` — :func:`audit_store`, the post-shift report of a store, and its
  terminal summary;
- :mod:`.html` — the same report as one self-contained HTML file;
- :mod:`.trace` — ``posetrail trace``: one part's runs, lineage and recording.
"""

from __future__ import annotations

from .html import render_html, write_html
from .report import AuditReport, Chart, OutOfTolerance, Param, audit_store, print_audit
from .trace import UnknownPartError, find_part, print_trace, trace_part

__all__ = [
    "AuditReport",
    "Chart",
    "OutOfTolerance",
    "Param",
    "UnknownPartError",
    "audit_store",
    "find_part",
    "print_audit",
    "print_trace",
    "render_html",
    "trace_part",
    "write_html",
]
