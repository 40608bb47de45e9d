"""The ``posetrail`` command: a thin layer over the library, and its error boundary.

Exit codes: 0 every input was processed (parts out of tolerance are results), 1 an input
could not be read at all, 2 a usage error.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from correct import CorrectConfig
from ingest.errors import IngestError, UnreadableLogError

from . import __version__
from .errors import PosetrailError, UsageError

EXIT_OK = 0
EXIT_UNREADABLE = 1
EXIT_USAGE = 2

log = logging.getLogger("posetrail")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        raise UsageError(message)


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="posetrail", description=__doc__.splitlines()[0] if __doc__ else None)
    p.add_argument("--version", action="version", version=f"posetrail {__version__}")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    run = sub.add_parser("run", help="ingest, correct, store Parquet and write .rrd")
    run.add_argument("logs", nargs="+", type=Path, metavar="LOG.mcap")
    run.add_argument("--out", required=True, type=Path, metavar="DIR")
    run.add_argument("--config", type=Path, metavar="FILE.toml", help="solver and tolerances")
    run.add_argument("--no-recording", action="store_true", help="skip the .rrd")

    ing = sub.add_parser("ingest", help="write the canonical tables and the ingest report")
    ing.add_argument("logs", nargs="+", type=Path, metavar="LOG.mcap")
    ing.add_argument("--out", required=True, type=Path, metavar="DIR")

    sim = sub.add_parser("simulate", help="write a simulated shift as MCAP plus its truth")
    sim.add_argument("--out", required=True, type=Path, metavar="FILE.mcap")
    sim.add_argument("--encoding", choices=("ros2", "json", "protobuf"), default="ros2")
    sim.add_argument("--parts", type=int, default=40, metavar="N")
    sim.add_argument("--seed", type=int, default=0, metavar="S")

    demo = sub.add_parser("demo", help="simulate a shift, then run the pipeline on it")
    demo.add_argument("--dir", type=Path, default=Path("posetrail-demo"), metavar="DIR")
    demo.add_argument("--parts", type=int, default=40, metavar="N")
    demo.add_argument("--encoding", choices=("ros2", "json", "protobuf"), default="ros2")
    return p


def _check_inputs(paths: Sequence[Path]) -> None:
    for path in paths:
        if not path.exists():
            raise UnreadableLogError(str(path), "no such file")


def _load_config(path: Path | None) -> CorrectConfig:
    if path is None:
        return CorrectConfig()
    from .config import load_config

    return load_config(path)


def _cmd_run(args: argparse.Namespace) -> int:
    from .pipeline import process_log
    from .summary import print_run_summary

    config = _load_config(args.config)
    _check_inputs(args.logs)
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    outcomes, failures = [], []
    for path in args.logs:
        try:
            outcomes.append(process_log(path, args.out, config, recording=not args.no_recording))
        except UnreadableLogError as exc:
            failures.append(str(exc))
            print(f"posetrail: error: {exc}", file=sys.stderr)
    print_run_summary(outcomes, args.out, time.perf_counter() - t0)
    return EXIT_UNREADABLE if failures else EXIT_OK


def _cmd_ingest(args: argparse.Namespace) -> int:
    from .pipeline import ingest_only

    _check_inputs(args.logs)
    failures = 0
    for path in args.logs:
        try:
            r = ingest_only(path, args.out)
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

    from .simulate import SimConfig, simulate_shift, write_truth

    if n_parts < 1:
        raise UsageError(f"--parts must be at least 1, got {n_parts}")
    shift = simulate_shift(SimConfig(n_parts=n_parts, seed=seed))
    out.parent.mkdir(parents=True, exist_ok=True)
    write_log(shift.tables, out, encoding)
    truth = out.with_suffix(".truth.parquet")
    write_truth(shift.truth, truth)
    return out, truth


def _cmd_simulate(args: argparse.Namespace) -> int:
    log_path, truth = _simulate(args.out, args.encoding, args.parts, args.seed)
    print(f"simulated shift: {log_path} ({args.encoding}, {args.parts} parts)")
    print(f"truth:           {truth}")
    return EXIT_OK


def _cmd_demo(args: argparse.Namespace) -> int:
    from .pipeline import process_log
    from .summary import print_run_summary

    log_path, truth = _simulate(args.dir / "shift.mcap", args.encoding, args.parts, 0)
    print(f"simulated shift: {log_path} ({args.encoding}, {args.parts} parts; truth {truth})")
    out = args.dir / "store"
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    outcome = process_log(log_path, out, CorrectConfig())
    print_run_summary([outcome], out, time.perf_counter() - t0)
    return EXIT_OK


_COMMANDS = {
    "run": _cmd_run,
    "ingest": _cmd_ingest,
    "simulate": _cmd_simulate,
    "demo": _cmd_demo,
}


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    try:
        args = parser.parse_args(argv)
        logging.basicConfig(
            level=logging.WARNING - 10 * min(args.verbose, 2),
            format="%(levelname)s %(name)s: %(message)s",
        )
        if args.command is None:
            parser.print_help(sys.stderr)
            return EXIT_USAGE
        return _COMMANDS[args.command](args)
    except UsageError as exc:
        print(f"posetrail: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except UnreadableLogError as exc:
        print(f"posetrail: error: {exc}", file=sys.stderr)
        return EXIT_UNREADABLE
    except (IngestError, PosetrailError) as exc:
        print(f"posetrail: error: {exc}", file=sys.stderr)
        return EXIT_UNREADABLE
    except KeyboardInterrupt:
        print("posetrail: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
