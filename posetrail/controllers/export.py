"""Corrected programs out of the store as controller files; nominal programs in from them.

``posetrail export`` reads ``parts/``, ``programs/`` and (when present)
``robot_programs/`` of a store and writes, per part, an ABB RAPID module, a KUKA KRL
``.src``/``.dat`` pair or a CSV file with the corrected targets in ``{W}``. The texts
come from the language modules beside this one; this module selects parts, builds the
provenance header, names the files and writes them atomically.

``posetrail run --program FILE...`` reads RAPID / KRL files here
(:func:`load_program_files`) into :data:`~posetrail.controllers.model.ROBOT_PROGRAMS` rows,
which the pipeline merges into each log's PROGRAM table and keeps in the store as
``robot_programs/`` — where export finds the RAPID configuration / external axes and
the KRL Status / Turn again.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import math
import os
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import pyarrow as pa

from posetrail import __version__
from posetrail.errors import UsageError
from posetrail.store import read_dataset, safe_name

from .csv import CSV_COLUMNS, FORMAT_CSV, write_csv
from .krl import parse_krl, write_krl
from .model import (
    FORMAT_KRL,
    FORMAT_RAPID,
    ROBOT_PROGRAMS_DATASET,
    ProgramFileError,
    ProgramFiles,
    RobotProgram,
    Waypoint,
    make_identifier,
    programs_table,
)
from .rapid import parse_rapid, write_rapid

__all__ = [
    "CSV_COLUMNS",
    "FORMATS",
    "ROBOT_PROGRAMS_DATASET",
    "ExportReport",
    "ExportedPart",
    "export_programs",
    "export_stem",
    "load_program_files",
    "provenance_lines",
    "render",
    "select_parts",
]

FORMATS: Final = (FORMAT_RAPID, FORMAT_KRL, FORMAT_CSV)
RAPID_SUFFIXES: Final = (".mod", ".modx", ".prg")
KRL_SUFFIXES: Final = (".src", ".dat")

_STEM_HASH_HEX = 8


# ------------------------------------------------------------------------- import


def _read_text(path: Path) -> tuple[str, bytes]:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ProgramFileError(str(path), None, f"cannot read: {exc.strerror or exc}") from exc
    try:
        return data.decode("utf-8-sig"), data
    except UnicodeDecodeError:
        return data.decode("cp1252", errors="replace"), data  # KUKA and ABB editors' default


def _sibling(path: Path, suffix: str) -> Path | None:
    wanted = (path.stem + suffix).lower()
    try:
        for entry in sorted(path.parent.iterdir()):
            if entry.name.lower() == wanted and entry.is_file():
                return entry
    except OSError:
        return None
    return None


def load_program_files(paths: Sequence[Path]) -> ProgramFiles:
    """Read RAPID modules (``.mod``, ``.modx``, ``.prg``) and KRL pairs (``.src`` with
    its ``.dat`` beside it; either may be named) into ``ROBOT_PROGRAMS`` rows, with
    the digest of the files' contents (which makes the batch run key change with them).

    Raises :class:`~posetrail.controllers.ProgramFileError` (a usage error) for a
    missing, unknown or malformed file, naming the file and line, and
    :class:`~posetrail.errors.UsageError` when two files define the same program id.
    """
    programs: list[RobotProgram] = []
    seen: set[Path] = set()
    for given in paths:
        path = Path(given)
        if not path.is_file():
            raise ProgramFileError(str(path), None, "no such file")
        suffix = path.suffix.lower()
        if suffix in RAPID_SUFFIXES:
            if path.resolve() in seen:
                continue
            seen.add(path.resolve())
            text, data = _read_text(path)
            sha = hashlib.sha256(data).hexdigest()
            programs += [_with_sha(p, sha) for p in parse_rapid(text, str(path))]
        elif suffix in KRL_SUFFIXES:
            src = path if suffix == ".src" else _sibling(path, ".src")
            if src is None:
                raise ProgramFileError(str(path), None, "no .src beside this .dat")
            if src.resolve() in seen:
                continue
            seen.add(src.resolve())
            dat = path if suffix == ".dat" else _sibling(path, ".dat")
            src_text, src_data = _read_text(src)
            dat_text, dat_data = _read_text(dat) if dat is not None else (None, b"")
            sha = hashlib.sha256(src_data + dat_data).hexdigest()
            prog = parse_krl(src_text, dat_text, str(src), str(dat))
            programs.append(_with_sha(prog, sha))
        else:
            raise ProgramFileError(
                str(path),
                None,
                f"unknown program file type {path.suffix!r} (RAPID {', '.join(RAPID_SUFFIXES)};"
                f" KRL {', '.join(KRL_SUFFIXES)})",
            )
    owners: dict[str, str] = {}
    for prog in programs:
        if owners.setdefault(prog.program_id, prog.source) != prog.source:
            raise UsageError(
                f"program {prog.program_id!r} is defined twice: in {owners[prog.program_id]} "
                f"and in {prog.source}"
            )
    digest = hashlib.sha256(
        "\n".join(f"{p.source}\0{p.source_sha256}" for p in programs).encode()
    ).hexdigest()
    return ProgramFiles(programs_table(programs), digest)


def _with_sha(prog: RobotProgram, sha: str) -> RobotProgram:
    return replace(prog, source_sha256=sha)


# ------------------------------------------------------------------------- export


@dataclass(frozen=True)
class ExportedPart:
    """One part's corrected program, ready to render."""

    part: Mapping[str, Any]  # its parts/ row
    log_key: str
    stem: str
    waypoints: tuple[Waypoint, ...]
    rows: tuple[Mapping[str, Any], ...]  # its programs/ rows, by index
    nominal: str  # where the nominal program came from (for the header)


@dataclass(frozen=True)
class ExportReport:
    written: tuple[tuple[ExportedPart, tuple[Path, ...]], ...]
    skipped: tuple[tuple[str, str], ...]  # (part_id, reason)
    manifest: Path | None


def export_stem(part_id: str, part_seq: int, log_key: str) -> str:
    """The file stem and RAPID module / KRL DEF name of one exported part.

    Part ids are untrusted: they are rendered with :func:`~posetrail.store.safe_name`,
    folded to identifier characters and kept to fit KRL's 24 characters, and an 8-hex
    digest of (log, part_seq, raw part id) keeps re-runs of a part, parts of different
    logs and ids that fold alike apart. Deterministic: a re-export overwrites.
    """
    digest = hashlib.sha256(f"{log_key}\0{part_seq}\0{part_id}".encode()).hexdigest()
    core = make_identifier(safe_name(part_id), 24 - _STEM_HASH_HEX - 1)
    return f"{core}_{digest[:_STEM_HASH_HEX]}"


def _g(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "null"
    if isinstance(value, float):
        return f"{value:.9g}"
    return str(value)


def _q(value: Any) -> str:
    return json.dumps("" if value is None else str(value), ensure_ascii=True)


def provenance_lines(item: ExportedPart) -> list[str]:
    """The header every exported file starts with (the data's provenance only)."""
    p = item.part
    offsets = " ".join(
        f"{k}={_g(p.get(k))}" for k in ("A_deg", "C_deg", "B_deg", "px_mm", "py_mm", "pz_mm")
    )
    sigmas = " ".join(
        f"{k}={_g(p.get('sigma_' + k))}"
        for k in ("A_deg", "C_deg", "B_deg", "px_mm", "py_mm", "pz_mm")
    )
    reason = p.get("status_reason") or ""
    return [
        "posetrail corrected program: targets in {W}, the robot base frame",
        f"part_id: {_q(p['part_id'])}  part_seq: {p['part_seq']}  job_id: {_q(p.get('job_id'))}"
        f"  fixture_id: {_q(p.get('fixture_id'))}",
        f"program_id: {_q(p.get('program_id'))}  nominal: {item.nominal}",
        f"status: {p.get('status')}" + (f"  reason: {_q(reason)}" if reason else ""),
        f"source_log: {_q(p.get('source_file'))}",
        f"source_sha256: {p.get('source_sha256')}",
        f"method: {p.get('method')}  n_points: {p.get('n_points')}"
        f"  calibration: {p.get('calibration')}",
        f"offset (p_O = R p_M + t, R = Rz(C) Rx(A) Ry(B)): {offsets}",
        f"sigma: {sigmas}",
        f"fit_rms_mm={_g(p.get('fit_rms_mm'))} fit_max_mm={_g(p.get('fit_max_mm'))}",
        f"posetrail_version: {__version__}  config_hash: {p.get('config_hash')}",
    ]


def render(item: ExportedPart, fmt: str) -> dict[str, str]:
    """File name → text of one part's program in ``fmt`` (deterministic)."""
    header = provenance_lines(item)
    program_id = str(item.part.get("program_id") or "")
    if fmt == FORMAT_RAPID:
        return {f"{item.stem}.mod": write_rapid(item.stem, program_id, item.waypoints, header)}
    if fmt == FORMAT_KRL:
        src, dat = write_krl(item.stem, program_id, item.waypoints, header)
        return {f"{item.stem}.src": src, f"{item.stem}.dat": dat}
    if fmt == FORMAT_CSV:
        return {f"{item.stem}.csv": write_csv(item.waypoints, item.rows, header)}
    raise UsageError(f"unknown export format {fmt!r}; expected one of {', '.join(FORMATS)}")


def _rows_by(table: pa.Table, keys: Sequence[str]) -> dict[tuple[Any, ...], list[dict[str, Any]]]:
    out: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for row in table.to_pylist():
        out.setdefault(tuple(row[k] for k in keys), []).append(row)
    return out


def _waypoint(row: Mapping[str, Any], extra: Mapping[str, Any] | None) -> Waypoint:
    conf: tuple[int, int, int, int] | None = None
    extax: tuple[float, float, float, float, float, float] | None = None
    kuka_e: tuple[float, ...] | None = None
    kuka_s = kuka_t = None
    if extra is not None:
        cf = [extra.get(k) for k in ("cf1", "cf4", "cf6", "cfx")]
        if all(v is not None for v in cf):
            conf = (int(cf[0]), int(cf[1]), int(cf[2]), int(cf[3]))  # type: ignore[arg-type]
        ex = [float(v) for v in (extra.get(f"eax_{c}") for c in "abcdef") if v is not None]
        if len(ex) == 6:
            extax = (ex[0], ex[1], ex[2], ex[3], ex[4], ex[5])
        ke = [float(v) for v in (extra.get(f"kuka_e{i}") for i in range(1, 7)) if v is not None]
        if len(ke) == 6:
            kuka_e = tuple(ke)
        kuka_s, kuka_t = extra.get("kuka_s"), extra.get("kuka_t")
    return Waypoint(
        x_mm=float(row["x_mm"]),
        y_mm=float(row["y_mm"]),
        z_mm=float(row["z_mm"]),
        quat_wxyz=(float(row["qw"]), float(row["qx"]), float(row["qy"]), float(row["qz"])),
        motion=str(row["motion"]),
        speed_mm_s=float(row["speed_mm_s"]),
        laser_power_w=float(row["laser_power_w"]),
        conf=conf,
        extax=extax,
        kuka_s=None if kuka_s is None else int(kuka_s),
        kuka_t=None if kuka_t is None else int(kuka_t),
        kuka_e=kuka_e,
    )


def select_parts(
    store: Path, part_ids: Sequence[str] | None, *, only_ok: bool = False
) -> tuple[list[ExportedPart], list[tuple[str, str]]]:
    """The parts to export (all when ``part_ids`` is None) and those skipped, with why."""
    try:
        parts = read_dataset(store, "parts")
        programs = read_dataset(store, "programs")
    except FileNotFoundError as exc:
        raise UsageError(f"{store}: not a posetrail store ({exc})") from exc
    robot: pa.Table | None = None
    with contextlib.suppress(FileNotFoundError):  # a store run without --program
        robot = read_dataset(store, ROBOT_PROGRAMS_DATASET)
    part_rows = parts.to_pylist()
    if part_ids is not None:
        known = {str(r["part_id"]) for r in part_rows}
        unknown = [p for p in dict.fromkeys(part_ids) if p not in known]
        if unknown:
            shown = ", ".join(repr(p) for p in unknown[:10])
            raise UsageError(f"not in the store {store}: part {shown}")
        wanted = set(part_ids)
        part_rows = [r for r in part_rows if r["part_id"] in wanted]
    part_rows.sort(key=lambda r: (str(r["source_file"]), str(r["log"]), int(r["part_seq"])))
    by_part = _rows_by(programs, ("log", "part_seq"))
    by_prog = _rows_by(robot, ("log", "program_id", "index")) if robot is not None else {}
    items: list[ExportedPart] = []
    skipped: list[tuple[str, str]] = []
    stems: dict[str, tuple[Any, ...]] = {}
    for part in part_rows:
        key = (part["log"], part["part_seq"])
        rows = sorted(by_part.get(key, []), key=lambda r: int(r["index"]))
        pid = str(part["part_id"])
        if not rows:
            why = part.get("status_reason") or part.get("status")
            skipped.append((pid, f"no corrected program ({part.get('status')}: {why})"))
            continue
        if only_ok and part.get("status") != "ok":
            skipped.append((pid, f"status {part.get('status')} (--only-ok)"))
            continue
        from_file = part.get("program_log_time_ns") == 0
        nominal = "logged program"
        extras: list[Mapping[str, Any] | None] = [None] * len(rows)
        if from_file:
            found = [by_prog.get((part["log"], part["program_id"], r["index"])) for r in rows]
            if all(found):
                extras = [f[0] if f else None for f in found]
                first = extras[0] or {}
                nominal = (
                    f"{first.get('program_format')} file {_q(first.get('program_file'))}"
                    f" sha256 {first.get('program_file_sha256')}"
                )
            else:
                nominal = "program file (not recorded in this store)"
        stem = export_stem(pid, int(part["part_seq"]), str(part["log"]))
        if stems.setdefault(stem, key) != key:  # 32-bit digest collision: refuse, never overwrite
            raise UsageError(f"two parts map to the export name {stem}; export them separately")
        items.append(
            ExportedPart(
                part=part,
                log_key=str(part["log"]),
                stem=stem,
                waypoints=tuple(_waypoint(r, e) for r, e in zip(rows, extras, strict=True)),
                rows=tuple(rows),
                nominal=nominal,
            )
        )
    return items, skipped


def _write_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(text)
        Path(tmp).replace(path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def export_programs(
    store: Path,
    out_dir: Path,
    fmt: str,
    part_ids: Sequence[str] | None = None,
    *,
    only_ok: bool = False,
) -> ExportReport:
    """Write the selected parts' corrected programs and a ``manifest-<fmt>.csv``."""
    if fmt not in FORMATS:
        raise UsageError(f"unknown export format {fmt!r}; expected one of {', '.join(FORMATS)}")
    items, skipped = select_parts(store, part_ids, only_ok=only_ok)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[tuple[ExportedPart, tuple[Path, ...]]] = []
    for item in items:
        paths = []
        for name, text in render(item, fmt).items():
            target = out_dir / name
            _write_atomic(target, text)
            paths.append(target)
        written.append((item, tuple(paths)))
    manifest = None
    if written:
        manifest = out_dir / f"manifest-{fmt}.csv"
        _write_atomic(manifest, _manifest_text(written))
    return ExportReport(tuple(written), tuple(skipped), manifest)


def _manifest_text(written: Iterable[tuple[ExportedPart, tuple[Path, ...]]]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["files", "part_id", "part_seq", "log", "status", "program_id", "source_file"])
    for item, paths in written:
        p = item.part
        w.writerow(
            [
                " ".join(x.name for x in paths),
                _ascii(p["part_id"]),
                p["part_seq"],
                item.log_key,
                p.get("status"),
                _ascii(p.get("program_id")),
                _ascii(p.get("source_file")),
            ]
        )
    return buf.getvalue()


def _ascii(value: Any) -> str:
    text = "" if value is None else str(value)
    return text if text.isascii() and text.isprintable() else json.dumps(text)
