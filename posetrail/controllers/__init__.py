"""Robot-controller programs: the program model, one module per language, and export.

- :mod:`.model` — :class:`Waypoint`, :class:`RobotProgram`, identifiers, the annotation
  comments every language shares, and the ``robot_programs/`` table;
- :mod:`.rapid` — ABB RAPID modules, read and written;
- :mod:`.krl` — KUKA KRL ``.src``/``.dat`` pairs, read and written;
- :mod:`.csv` — CSV programs, written;
- :mod:`.export` — corrected programs out of the store as files; ``--program`` files in.
"""

from __future__ import annotations

from .csv import CSV_COLUMNS, FORMAT_CSV, write_csv
from .export import (
    FORMATS,
    ExportedPart,
    ExportReport,
    export_programs,
    export_stem,
    load_program_files,
    provenance_lines,
    render,
    select_parts,
)
from .krl import kuka_abc_from_quat, parse_krl, quat_from_kuka_abc, write_krl
from .model import (
    FORMAT_KRL,
    FORMAT_RAPID,
    ROBOT_PROGRAMS,
    ROBOT_PROGRAMS_DATASET,
    ProgramFileError,
    ProgramFiles,
    RobotProgram,
    Waypoint,
    comment_lines,
    is_identifier,
    make_identifier,
    merge_programs,
    programs_table,
)
from .rapid import parse_rapid, write_rapid

__all__ = [
    "CSV_COLUMNS",
    "FORMATS",
    "FORMAT_CSV",
    "FORMAT_KRL",
    "FORMAT_RAPID",
    "ROBOT_PROGRAMS",
    "ROBOT_PROGRAMS_DATASET",
    "ExportReport",
    "ExportedPart",
    "ProgramFileError",
    "ProgramFiles",
    "RobotProgram",
    "Waypoint",
    "comment_lines",
    "export_programs",
    "export_stem",
    "is_identifier",
    "kuka_abc_from_quat",
    "load_program_files",
    "make_identifier",
    "merge_programs",
    "parse_krl",
    "parse_rapid",
    "programs_table",
    "provenance_lines",
    "quat_from_kuka_abc",
    "render",
    "select_parts",
    "write_csv",
    "write_krl",
    "write_rapid",
]
