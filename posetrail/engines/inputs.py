"""Batch inputs: files, directories, globs and ``s3://`` URIs expanded into logs.

Inputs on object storage are downloaded to a temporary file first (``ingest`` reads
local files), hashed and read there; the rows keep the ``s3://`` name as ``source_file``.
"""

from __future__ import annotations

import contextlib
import fnmatch
import glob
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import pyarrow.fs as pafs

from ingest.errors import UnreadableLogError
from posetrail.store import filesystem_from_uri

_GLOB = re.compile(r"[*?\[]")


# ---------------------------------------------------------------------- inputs
def is_uri(text: str) -> bool:
    return "://" in text


def expand_inputs(specs: Sequence[str | os.PathLike[str]]) -> list[str]:
    """Files, directories (every ``*.mcap`` below) and globs → log locations, in order,
    without duplicates. A spec that names nothing raises ``UnreadableLogError``."""
    out: list[str] = []
    seen: set[str] = set()
    for spec in specs:
        for item in _expand_one(os.fspath(spec)):
            key = item if is_uri(item) else str(Path(item).resolve())
            if key not in seen:
                seen.add(key)
                out.append(item)
    return out


def _mcaps_below(directory: Path) -> list[str]:
    return sorted(
        str(p)
        for p in directory.rglob("*.mcap")
        if p.is_file() and not any(s.startswith((".", "_")) for s in p.parts[-1:])
    )


def _expand_one(spec: str) -> list[str]:
    if is_uri(spec):
        return _expand_remote(spec)
    if _GLOB.search(spec):
        files: list[str] = []
        # glob.glob: the pattern may be absolute, which Path.glob does not take
        for match in sorted(glob.glob(spec, recursive=True)):  # noqa: PTH207
            files.extend(_mcaps_below(Path(match)) if Path(match).is_dir() else [match])
        if not files:
            raise UnreadableLogError(spec, "no file matches")
        return files
    path = Path(spec)
    if path.is_dir():
        found = _mcaps_below(path)
        if not found:
            raise UnreadableLogError(spec, "no .mcap file in the directory")
        return found
    if not path.exists():
        raise UnreadableLogError(spec, "no such file")
    return [spec]


def _expand_remote(spec: str) -> list[str]:
    scheme = spec.split("://", 1)[0]
    try:
        fs, path = filesystem_from_uri(spec)
    except (OSError, ValueError) as exc:
        raise UnreadableLogError(spec, f"cannot open: {exc}") from exc

    def uris(infos: Sequence[pafs.FileInfo], keep: Callable[[str], bool]) -> list[str]:
        return sorted(f"{scheme}://{i.path}" for i in infos if i.is_file and keep(i.path))

    glob_at = _GLOB.search(path)
    if glob_at is not None:  # "*" also crosses "/" here, as object keys have no folders
        base = path[: glob_at.start()].rpartition("/")[0]
        sel = pafs.FileSelector(base, recursive=True, allow_not_found=True)
        found = uris(fs.get_file_info(sel), lambda p: fnmatch.fnmatchcase(p, path))
        if not found:
            raise UnreadableLogError(spec, "no object matches")
        return found
    info = fs.get_file_info(path)
    if info.type == pafs.FileType.File:
        return [spec]
    if info.type == pafs.FileType.Directory:
        sel = pafs.FileSelector(path, recursive=True)
        found = uris(fs.get_file_info(sel), lambda p: p.endswith(".mcap"))
        if not found:
            raise UnreadableLogError(spec, "no .mcap object under the prefix")
        return found
    raise UnreadableLogError(spec, "no such file")


@contextlib.contextmanager
def local_copy(source: str) -> Iterator[Path]:
    """A local path to read ``source`` from; objects are downloaded to a temporary file."""
    if not is_uri(source):
        yield Path(source)
        return
    fs, path = filesystem_from_uri(source)
    with tempfile.TemporaryDirectory(prefix="posetrail-in-") as tmp:
        local = Path(tmp) / (Path(path).name or "log.mcap")
        try:
            with fs.open_input_stream(path) as src, local.open("wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
        except FileNotFoundError as exc:
            raise UnreadableLogError(source, "no such file") from exc
        yield local
