"""The ``posetrail`` command: a thin layer over the library, and its error boundary.

Exit codes: 0 every input was processed (parts out of tolerance are results), 1 an input
could not be read at all, 2 a usage error.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from ingest.errors import IngestError, UnreadableLogError
from ingest.pandas_probe import pandas_withheld

from . import __version__
from .errors import PosetrailError, UsageError

if TYPE_CHECKING:
    from correct import CorrectConfig

    from .config import Settings

EXIT_OK = 0
EXIT_UNREADABLE = 1
EXIT_USAGE = 2

log = logging.getLogger("posetrail")

_DESCRIPTION = (
    "Workpiece pose correction over robot-cell MCAP logs: solve each part's pose offset\n"
    "from its probed features, correct its program, store Parquet and replay it in rerun."
)
_EPILOG = """\
start here:
  posetrail demo                              simulate a shift and run it end to end
  posetrail inspect LOG.mcap --suggest        a starting posetrail.toml for your cell's log
  posetrail run LOG.mcap --out store          correct a shift (add --config posetrail.toml)
  posetrail audit store --html audit.html     the post-shift report
  posetrail trace PART_ID --store store       one part's history as a recording

exit codes: 0 done, 1 an input could not be read, 2 a usage error
"""
_EXAMPLES = {
    "run": "example:\n  posetrail run shift.mcap logs/ 's3://plant/cell-1/*.mcap' --out store "
    "--config posetrail.toml",
    "ingest": "example:\n  posetrail ingest shift.mcap --out tables --config posetrail.toml",
    "inspect": "example:\n  posetrail inspect cell.mcap\n  posetrail inspect cell.mcap --suggest "
    "> posetrail.toml",
    "simulate": "example:\n  posetrail simulate --out shift.mcap --parts 40\n"
    "  posetrail simulate --style cell --out cell/cell.mcap   # a cell's own log + mapping",
    "demo": "example:\n  posetrail demo --dir posetrail-demo",
    "trace": "example:\n  posetrail trace SN-2025-000123 --store store --open",
    "audit": "example:\n  posetrail audit store --html audit.html --config posetrail.toml",
    "export": "example:\n  posetrail export SN-2025-000123 --store store --format rapid"
    " --out programs",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        raise UsageError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="posetrail",
        description=_DESCRIPTION,
        epilog=_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--version", action="version", version=f"posetrail {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    def add(name: str, help: str) -> argparse.ArgumentParser:
        parser: argparse.ArgumentParser = sub.add_parser(
            name,
            help=help,
            description=help[0].upper() + help[1:] + ".",
            epilog=_EXAMPLES.get(name),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        return parser

    run = add("run", help="ingest, correct, store Parquet and write .rrd")
    run.add_argument(
        "logs", nargs="+", metavar="LOG", help="MCAP files, directories, globs or s3:// URIs"
    )
    run.add_argument("--out", required=True, metavar="DIR", help="store: a directory or s3://")
    run.add_argument("--config", type=Path, metavar="FILE.toml", help="solver and tolerances")
    run.add_argument("--no-recording", action="store_true", help="skip the .rrd")
    run.add_argument(
        "--jobs",
        "-j",
        type=int,
        metavar="N",
        help="cores to use (default: all): parallel logs, and with fewer logs than N a log"
        " gets the spare cores (segments read on one, corrected and written on another)",
    )
    run.add_argument(
        "--force", action="store_true", help="reprocess logs already in the store as configured"
    )
    run.add_argument("--engine", choices=("local", "dask"), default="local")
    run.add_argument("--scheduler", metavar="ADDRESS", help="dask scheduler (tcp://host:8786)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    run.add_argument(
        "--program",
        nargs="+",
        action="extend",
        type=Path,
        metavar="FILE",
        help="nominal programs as RAPID .mod or KRL .src/.dat files, matched by program id",
    )

    ing = add("ingest", help="write the canonical tables and the ingest report")
    ing.add_argument("logs", nargs="+", type=Path, metavar="LOG.mcap")
    ing.add_argument("--out", required=True, type=Path, metavar="DIR")
    ing.add_argument(
        "--config", type=Path, metavar="FILE.toml", help="the mapping of a cell's own log"
    )
    ing.add_argument(
        "--jobs",
        "-j",
        type=int,
        metavar="N",
        help="cores to use (default: all): with two or more, a segment is written while"
        " the next one is read",
    )

    sim = add("simulate", help="write a simulated shift as MCAP plus its truth")
    sim.add_argument("--out", required=True, type=Path, metavar="FILE.mcap")
    sim.add_argument("--encoding", choices=("ros2", "json", "protobuf"), default="ros2")
    sim.add_argument("--parts", type=int, default=40, metavar="N")
    sim.add_argument("--seed", type=int, default=0, metavar="S")
    sim.add_argument(
        "--style",
        choices=("native", "cell"),
        default="native",
        help="native: posetrail's own messages; cell: a cell's own log (custom probe message,"
        " string part events, TCP through /tf) with posetrail.toml and RAPID files beside it",
    )

    insp = add("inspect", help="list a log's channels, fields and TF frames")
    insp.add_argument("logs", nargs="+", type=Path, metavar="LOG")
    insp.add_argument(
        "--suggest", action="store_true", help="print a starting posetrail.toml instead"
    )

    demo = add("demo", help="simulate a shift, then run the pipeline on it")
    demo.add_argument("--dir", type=Path, default=Path("posetrail-demo"), metavar="DIR")
    demo.add_argument("--parts", type=int, default=40, metavar="N")
    demo.add_argument("--encoding", choices=("ros2", "json", "protobuf"), default="ros2")

    trace = add("trace", help="write (or open) the recording of one part's runs")
    trace.add_argument("part_id", metavar="PART_ID")
    trace.add_argument("--store", required=True, type=Path, metavar="DIR")
    trace.add_argument("--rrd", type=Path, metavar="FILE", help="default trace-<PART_ID>.rrd")
    trace.add_argument("--open", action="store_true", help="start the rerun viewer on it")

    audit = add("audit", help="post-shift report: summary table, SPC, HTML")
    audit.add_argument("store", type=Path, metavar="DIR")
    audit.add_argument("--html", type=Path, metavar="FILE", help="write the HTML report")
    audit.add_argument(
        "--config",
        type=Path,
        metavar="FILE.toml",
        help="the run's configuration: its tolerances set the Cpk spec limits",
    )
    audit.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")

    export = add("export", help="write corrected programs as RAPID, KRL or CSV")
    export.add_argument("part_ids", nargs="*", metavar="PART_ID", help="parts to export")
    export.add_argument("--all", action="store_true", help="every part with a corrected program")
    export.add_argument("--store", required=True, type=Path, metavar="DIR")
    export.add_argument("--format", required=True, choices=("rapid", "krl", "csv"))
    export.add_argument("--out", required=True, type=Path, metavar="DIR")
    export.add_argument("--only-ok", action="store_true", help="skip parts not ok")
    return p


def _check_inputs(paths: Sequence[Path]) -> None:
    for path in paths:
        if not path.exists():
            raise UnreadableLogError(str(path), "no such file")


def _load_config(path: Path | None) -> CorrectConfig:
    return _load_settings(path).correct


def _load_settings(path: Path | None) -> Settings:
    # correct (numpy, the solvers) is imported on demand: `trace` does not need it.
    from .config import Settings, load_settings

    if path is None:
        from correct import CorrectConfig
        from ingest.mapping import LogMapping

        return Settings(CorrectConfig(), LogMapping())
    return load_settings(path)


def _check_mapping(settings: Settings, logs: Sequence[str | Path], config: Path | None) -> None:
    """Message paths checked against every local log's schemas before anything runs."""
    if not settings.mapping.channels:
        return
    from ingest.errors import MappingError
    from ingest.mapped import check_mapping

    for log_path in logs:
        path = Path(log_path)
        if "://" in str(log_path) or not path.exists():
            continue
        try:
            check_mapping(path, settings.mapping)
        except MappingError as exc:
            raise UsageError(f"{config}: {path}: {exc}") from exc


def _children_ahead(logs: Sequence[object], jobs: int | None, recording: bool) -> None:
    """Start the run's child processes now, before the stages are imported, where its
    one local log will use them on two or more cores: the recording worker
    (``replay.spawn``) and, for a big log, the reading child (``ingest.spawn``)."""
    if len(logs) != 1 or not Path(str(logs[0])).is_file():  # a directory, glob or URI
        return
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    if (jobs or cores) < 2:
        return
    from ingest import spawn as reading

    if Path(str(logs[0])).stat().st_size >= reading.CHILD_READER_BYTES:
        reading.prestart()
    if recording:
        from replay import spawn as recorder

        recorder.prestart()


def _cmd_run(args: argparse.Namespace) -> int:
    if args.engine == "local":
        _children_ahead(args.logs, args.jobs, not args.no_recording)
    from .engines import BatchOptions, run_batch
    from .summary import print_batch_summary

    settings = _load_settings(args.config)
    config = settings.correct
    _check_mapping(settings, args.logs, args.config)
    # Extra keyword options of process_log go here; they travel to every worker and
    # take part in the run key, so changing one reprocesses the logs.
    options: dict[str, object] = {}
    if settings.mapping:
        options["mapping"] = settings.mapping
    if args.program:
        from .controllers import load_program_files

        options["extra_programs"] = load_program_files(args.program)
    opts = BatchOptions(
        out=args.out,
        config=config,
        recording=not args.no_recording,
        force=args.force,
        jobs=args.jobs,
        engine=args.engine,
        scheduler=args.scheduler,
        options=options,
        progress=not args.no_progress,
    )
    result = run_batch(args.logs, opts)
    print_batch_summary(result, args.out)
    return EXIT_UNREADABLE if result.failed else EXIT_OK


def _cmd_ingest(args: argparse.Namespace) -> int:
    from .config import default_jobs
    from .pipeline import ingest_only

    if args.jobs is not None and args.jobs < 1:
        raise UsageError(f"--jobs must be at least 1, got {args.jobs}")
    _check_inputs(args.logs)
    _children_ahead(args.logs, args.jobs, recording=False)
    settings = _load_settings(args.config)
    _check_mapping(settings, args.logs, args.config)
    mapping = settings.mapping or None
    failures = 0
    for path in args.logs:
        try:
            r = ingest_only(path, args.out, mapping=mapping, workers=args.jobs or default_jobs())
        except UnreadableLogError as exc:
            failures += 1
            print(f"posetrail: error: {exc}", file=sys.stderr)
            continue
        flag = " TRUNCATED" if r.truncated else ""
        flag += " DAMAGED" if r.damaged else ""
        print(
            f"{path}: {r.messages_read} read = {r.messages_decoded} decoded + "
            f"{r.messages_ignored} ignored + {r.messages_lost} lost{flag}"
        )
    print(f"tables and ingest report: {args.out}")
    return EXIT_UNREADABLE if failures else EXIT_OK


def _simulate(out: Path, encoding: str, n_parts: int, seed: int) -> tuple[Path, Path]:
    from ingest.writer import write_log

    from .sim import SimConfig, simulate_shift, write_truth

    if n_parts < 1:
        raise UsageError(f"--parts must be at least 1, got {n_parts}")
    shift = simulate_shift(SimConfig(n_parts=n_parts, seed=seed))
    out.parent.mkdir(parents=True, exist_ok=True)
    write_log(shift.tables, out, encoding)
    truth = out.with_suffix(".truth.parquet")
    write_truth(shift.truth, truth)
    return out, truth


def _cmd_simulate(args: argparse.Namespace) -> int:
    if args.style == "cell":
        return _simulate_cell(args)
    log_path, truth = _simulate(args.out, args.encoding, args.parts, args.seed)
    print(f"simulated shift: {log_path} ({args.encoding}, {args.parts} parts)")
    print(f"truth:           {truth}")
    return EXIT_OK


def _simulate_cell(args: argparse.Namespace) -> int:
    from .sim import SimConfig, simulate_shift, write_truth
    from .sim.cell import write_cell_log

    if args.parts < 1:
        raise UsageError(f"--parts must be at least 1, got {args.parts}")
    if args.encoding == "protobuf":
        raise UsageError("--style cell writes ros2 or json (a cell log in protobuf: not yet)")
    shift = simulate_shift(SimConfig(n_parts=args.parts, seed=args.seed, relog_program=False))
    cell = write_cell_log(shift, args.out.parent, args.encoding, name=args.out.stem)
    truth = cell.log_path.with_suffix(".truth.parquet")
    write_truth(shift.truth, truth)
    print(f"simulated cell log: {cell.log_path} ({args.encoding}, {args.parts} parts)")
    print(f"mapping:            {cell.config_path}")
    print(f"programs:           {' '.join(str(p) for p in cell.program_paths)}")
    print(f"truth:              {truth}")
    progs = " ".join(str(p) for p in cell.program_paths)
    print(
        f"next: posetrail run {cell.log_path} --out store --config {cell.config_path}"
        f" --program {progs}"
    )
    return EXIT_OK


def _cmd_inspect(args: argparse.Namespace) -> int:
    from ingest.inspect import inspect_logs, render_report, suggest_config

    _check_inputs(args.logs)
    report = inspect_logs(args.logs)
    print(suggest_config(report) if args.suggest else render_report(report), end="")
    return EXIT_OK


def _cmd_demo(args: argparse.Namespace) -> int:
    from .pipeline import process_log
    from .summary import print_run_summary

    log_path, truth = _simulate(args.dir / "shift.mcap", args.encoding, args.parts, 0)
    print(f"simulated shift: {log_path} ({args.encoding}, {args.parts} parts; truth {truth})")
    out = args.dir / "store"
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    outcome = process_log(log_path, out, _load_config(None))
    print_run_summary([outcome], out, time.perf_counter() - t0)
    parts = outcome.result.parts
    statuses = parts.column("status").to_pylist()
    ids = parts.column("part_id").to_pylist()
    # a part worth tracing: the first that is not ok, else the first
    part = next((p for p, s in zip(ids, statuses, strict=True) if s != "ok"), ids[0] if ids else "")
    print("\nnext:")
    if outcome.recording is not None:
        print(f"  rerun {outcome.recording}   # the shift in the viewer")
    print(f"  posetrail audit {out} --html {args.dir / 'audit.html'}   # the post-shift report")
    print(f"  posetrail trace {part} --store {out} --open   # one part's history")
    return EXIT_OK


def _cmd_trace(args: argparse.Namespace) -> int:
    from .audit.trace import UnknownPartError, open_viewer, print_trace, trace_part

    try:
        result = trace_part(args.store, args.part_id, args.rrd)
    except UnknownPartError as exc:
        print(f"posetrail: error: {exc}", file=sys.stderr)
        return EXIT_UNREADABLE
    print_trace(result)
    if args.open:
        print(f"viewer started (pid {open_viewer(result.rrd)})")
    return EXIT_OK


def _cmd_audit(args: argparse.Namespace) -> int:
    from .audit import audit_store, print_audit, write_html

    tolerances = _load_config(args.config).tolerances
    report = audit_store(args.store, tolerances, progress=False if args.no_progress else None)
    print_audit(report)
    if args.html is not None:
        size = write_html(report, args.html)
        print(f"HTML report: {args.html} ({size / 1024:.0f} KiB)")
    return EXIT_OK


def _cmd_export(args: argparse.Namespace) -> int:
    from .controllers import export_programs

    if bool(args.part_ids) == bool(args.all):
        raise UsageError("export: give PART_ID... or --all (not both)")
    report = export_programs(
        args.store,
        args.out,
        args.format,
        None if args.all else args.part_ids,
        only_ok=args.only_ok,
    )
    for item, paths in report.written:
        names = " ".join(p.name for p in paths)
        print(f"{item.part['part_id']!r} (part_seq {item.part['part_seq']}): {names}")
    for part_id, reason in report.skipped:
        print(f"posetrail: skipped {part_id!r}: {reason}", file=sys.stderr)
    print(f"{len(report.written)} program(s) in {args.out}, {len(report.skipped)} skipped")
    # Named parts that could not be exported are a failure; with --all they are results.
    return EXIT_UNREADABLE if report.skipped and not args.all else EXIT_OK


_COMMANDS = {
    "run": _cmd_run,
    "ingest": _cmd_ingest,
    "simulate": _cmd_simulate,
    "inspect": _cmd_inspect,
    "demo": _cmd_demo,
    "trace": _cmd_trace,
    "audit": _cmd_audit,
    "export": _cmd_export,
}


# Commands whose every output is complete and closed when they return, so that the
# program may end without the interpreter's teardown (see _exit_now).
# Commands after which the program ends at once (``_exit_now``); ``run`` on the local
# engine only (a dask cluster of its own is shut down by the interpreter's exit).
_FAST_EXIT = frozenset({"trace", "run", "ingest"})


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; returns its exit code.

    Called as the program (``argv`` is None: the console script, ``python -m
    posetrail``), a command of ``_FAST_EXIT`` ends the process here instead of returning.
    """
    parser = _parser()
    command: str | None = None
    try:
        args = parser.parse_args(argv)
        command = args.command
        logging.basicConfig(
            level=logging.WARNING - 10 * min(args.verbose, 2),
            format="%(levelname)s %(name)s: %(message)s",
        )
        if args.command is None:
            parser.print_help(sys.stderr)
            return EXIT_USAGE
        with pandas_withheld():  # pyarrow's pandas probe: 0.23 s of nothing
            code = _COMMANDS[args.command](args)
    except UsageError as exc:
        print(f"posetrail: error: {exc}", file=sys.stderr)
        code = EXIT_USAGE
    except UnreadableLogError as exc:
        print(f"posetrail: error: {exc}", file=sys.stderr)
        code = EXIT_UNREADABLE
    except (IngestError, PosetrailError) as exc:
        print(f"posetrail: error: {exc}", file=sys.stderr)
        code = EXIT_UNREADABLE
    except KeyboardInterrupt:
        print("posetrail: interrupted", file=sys.stderr)
        code = 130
    if argv is None and command in _FAST_EXIT and getattr(args, "engine", "local") == "local":
        _exit_now(code)
    return code


def _exit_now(code: int) -> None:
    """End the process at once, skipping the interpreter's teardown.

    ``trace`` has by now written its recording to a temporary file, flushed and
    disconnected the stream (which closes the file) and renamed it into place; ``run``
    and ``ingest`` have committed their store (or failed, and said so), their children
    stopped and their thread pools idle. What normal exit would add is rerun's at-exit
    shutdown of its idle threads and the freeing of every module: 0.1-0.6 s after
    ``trace``, 0.13-0.17 s after ``run`` of a 1,200-part shift. The spare children a
    command did not take are stopped and the standard streams flushed first; if that
    fails (a closed pipe), the normal exit path runs and reports it.
    """
    from ingest import spawn as reading
    from replay import spawn as recorder

    reading.discard()
    recorder.discard()
    logging.shutdown()
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    except (OSError, ValueError):
        return
    os._exit(code)


if __name__ == "__main__":
    sys.exit(main())
