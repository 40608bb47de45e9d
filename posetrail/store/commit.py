"""The atomic commit protocol: one commit per input log, crash-safe and idempotent.

A commit (``Store.transaction``) writes every file of one log into ``_staging`` first.
Then, holding the store lock, it writes a journal naming every move and deletion,
applies it (rename, atomic on POSIX; copy + delete on object storage), writes the
commit marker (atomic rename or a single PUT) and drops the journal. A crash before
the journal leaves the previous commit untouched and a dead staging directory;
a crash after it is rolled forward by ``Store.recover``, which every batch run calls
first. Either way a rerun ends with exactly the store an uninterrupted run gives.
Because partition paths derive from the log's content only, reprocessing a log
overwrites the same files (and deletes any its old commit had that the new one lacks):
rows are replaced, never duplicated.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import fcntl
import json
import logging
import os
import shutil
import signal
import tempfile
import time
import uuid
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Final

import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq

if TYPE_CHECKING:
    import pyarrow.dataset as ds

from .layout import (
    COMMITS,
    JOURNAL,
    KIND_RUN,
    LOCK,
    MANIFEST_FORMAT,
    REMOTE_STAGING_STALE_S,
    STAGING,
    log_key,
    manifest_name,
    safe_name,
    split_partitions,
    with_metadata,
)

log = logging.getLogger(__name__)


FAULT_ENV: Final = "POSETRAIL_FAULT"


def _fault(point: str, count: int) -> None:
    spec = os.environ.get(FAULT_ENV, "")
    if spec and spec == f"{point}:{count}":
        os.kill(os.getpid(), signal.SIGKILL)


@dataclass(frozen=True)
class Manifest:
    """The commit marker of one log: what was written, from what, with which settings."""

    sha256: str
    kind: str
    config_hash: str
    run_key: str
    posetrail_version: str
    source_file: str
    txid: str
    committed_at: str
    files: dict[str, list[str]]  # dataset (or "recordings") → paths relative to the root
    rows: dict[str, int]

    @property
    def key(self) -> str:
        return log_key(self.sha256)

    def all_files(self) -> list[str]:
        return [f for paths in self.files.values() for f in paths]

    def to_json(self) -> dict[str, Any]:
        return {"format": MANIFEST_FORMAT, "log": self.key, **self.__dict__}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> Manifest:
        names = cls.__dataclass_fields__
        return cls(**{k: v for k, v in data.items() if k in names})


@dataclass
class Recovery:
    """What ``Store.recover`` cleaned up."""

    journals: int = 0
    staging: int = 0
    orphans: int = 0

    def __bool__(self) -> bool:
        return bool(self.journals or self.staging or self.orphans)


class Store:
    """A store root on a pyarrow filesystem (local directories get locks and fsync)."""

    def __init__(self, fs: pafs.FileSystem, root: str, uri: str) -> None:
        self.fs = fs
        self.root = root.rstrip("/")
        self.uri = uri
        self.local = isinstance(fs, pafs.LocalFileSystem)

    def __repr__(self) -> str:
        return f"Store({self.uri!r})"

    # ------------------------------------------------------------------ paths, io
    def path(self, rel: str) -> str:
        return f"{self.root}/{rel}" if rel else self.root

    def local_path(self, rel: str = "") -> Path:
        if not self.local:
            raise ValueError(f"{self.uri} is not a local store")
        return Path(self.path(rel))

    def _exists(self, rel: str) -> bool:
        return bool(self.fs.get_file_info(self.path(rel)).type != pafs.FileType.NotFound)

    def _mkdirs(self, rel: str) -> None:
        self.fs.create_dir(self.path(rel), recursive=True)

    def _list(self, rel: str, *, recursive: bool = False) -> list[pafs.FileInfo]:
        sel = pafs.FileSelector(self.path(rel), allow_not_found=True, recursive=recursive)
        infos: list[pafs.FileInfo] = self.fs.get_file_info(sel)
        return infos

    def _rel(self, full: str) -> str:
        return full[len(self.root) + 1 :]

    def _read_json(self, rel: str) -> dict[str, Any] | None:
        try:
            with self.fs.open_input_stream(self.path(rel)) as fh:
                data: dict[str, Any] = json.loads(fh.read().decode("utf-8"))
        except FileNotFoundError:
            return None
        return data

    def _write_json_atomic(self, rel: str, data: Mapping[str, Any]) -> None:
        body = json.dumps(data, indent=1, sort_keys=True).encode("utf-8")
        parent = rel.rpartition("/")[0]
        self._mkdirs(parent)
        if not self.local:  # one PUT: the object appears whole or not at all
            with self.fs.open_output_stream(self.path(rel)) as fh:
                fh.write(body)
            return
        target = self.local_path(rel)
        tmp = target.with_name(f".{target.name}.{uuid.uuid4().hex}.tmp")
        with tmp.open("wb") as fh:
            fh.write(body)
            fh.flush()
            os.fsync(fh.fileno())
        tmp.replace(target)
        _fsync_dir(target.parent)

    def _delete(self, rel: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.fs.delete_file(self.path(rel))
        if self.local:
            _prune_empty(self.local_path(rel).parent, self.local_path())

    def _move(self, src: str, dst: str) -> None:
        self._mkdirs(dst.rpartition("/")[0])
        self.fs.move(self.path(src), self.path(dst))

    # ------------------------------------------------------------------ locks
    @contextlib.contextmanager
    def lock(self, *, shared: bool = False) -> Iterator[None]:
        """The store lock: exclusive for commits and recovery, shared for reads.

        Local stores only (``fcntl.flock``, released by the kernel if the holder dies);
        object storage has none, so one writer at a time there.
        """
        if not self.local:
            yield
            return
        root = self.local_path()
        fd: int | None = None
        if not shared:
            root.mkdir(parents=True, exist_ok=True)
            fd = os.open(root / LOCK, os.O_RDWR | os.O_CREAT, 0o644)
        elif root.is_dir():
            for flags in (os.O_RDWR | os.O_CREAT, os.O_RDONLY):  # read-only stores too
                with contextlib.suppress(OSError):
                    fd = os.open(root / LOCK, flags, 0o644)
                    break
        try:
            if fd is not None:
                fcntl.flock(fd, fcntl.LOCK_SH if shared else fcntl.LOCK_EX)
            yield
        finally:
            if fd is not None:
                os.close(fd)  # closing releases the flock

    # ------------------------------------------------------------------ commits
    def manifest(self, sha256: str, kind: str = KIND_RUN) -> Manifest | None:
        data = self._read_json(f"{COMMITS}/{manifest_name(log_key(sha256), kind)}")
        return None if data is None else Manifest.from_json(data)

    def manifests(self) -> list[Manifest]:
        out = []
        for info in self._list(COMMITS):
            if info.is_file and info.base_name.endswith(".json"):
                data = self._read_json(self._rel(info.path))
                if data is not None:
                    out.append(Manifest.from_json(data))
        return sorted(out, key=lambda m: (m.key, m.kind))

    def is_current(self, sha256: str, run_key: str, recording: bool = False) -> bool:
        """True when the log is committed with this run key (and a recording, if asked):
        the batch's skip test."""
        if self._list(JOURNAL):  # a commit in flight or interrupted: settle it first
            self.recover(journals_only=True)
        m = self.manifest(sha256)
        if m is None or m.run_key != run_key:
            return False
        return not recording or bool(m.files.get("recordings"))

    @contextlib.contextmanager
    def transaction(
        self,
        sha256: str,
        *,
        metadata: Mapping[str, str],
        kind: str = KIND_RUN,
        config_hash: str = "",
        run_key: str | None = None,
        skip_if_current: bool = False,
    ) -> Iterator[Transaction]:
        """Stage every file of one log, then commit them at once on a clean exit."""
        tx = Transaction(self, sha256, metadata, kind, config_hash, run_key or config_hash)
        try:
            yield tx
            tx.commit(skip_if_current=skip_if_current)
        finally:
            tx.discard()

    def _apply(self, journal_rel: str, journal: Mapping[str, Any]) -> None:
        for i, (src, dst) in enumerate(journal["moves"]):
            if self._exists(src):
                self._move(src, dst)
            elif not self._exists(dst):
                # Cannot finish: forget the log's commit so the next run reprocesses it;
                # the orphan sweep removes what was already moved.
                log.warning("%s: staged %s vanished; %s must be reprocessed", self.uri, src, dst)
                self._delete(journal["manifest_path"])
                self._delete(journal_rel)
                self._remove_tree(journal["staging"])
                return
            _fault("apply", i + 1)
        for rel in journal["deletes"]:
            self._delete(rel)
        self._write_json_atomic(journal["manifest_path"], journal["manifest"])
        self._delete(journal_rel)
        self._remove_tree(journal["staging"])

    # ------------------------------------------------------------------ recovery
    def recover(self, *, journals_only: bool = False) -> Recovery:
        """Roll interrupted commits forward, drop dead staging, delete orphan files."""
        done = Recovery()
        with self.lock():
            for info in self._list(JOURNAL):
                if not (info.is_file and info.base_name.endswith(".json")):
                    continue
                rel = self._rel(info.path)
                journal = self._read_json(rel)
                if journal is not None:
                    log.info("%s: rolling forward interrupted commit %s", self.uri, rel)
                    self._apply(rel, journal)
                    done.journals += 1
            if journals_only:
                return done
            if self.local:  # temporaries of atomic JSON writes cut short
                for folder in (COMMITS, JOURNAL):
                    for tmp in self.local_path(folder).glob(".*.tmp"):
                        tmp.unlink(missing_ok=True)
            done.staging = self._clean_staging()
            done.orphans = self._clean_orphans()
        return done

    def _remove_tree(self, rel: str) -> None:
        if self.local:
            shutil.rmtree(self.local_path(rel), ignore_errors=True)
            with contextlib.suppress(OSError):
                self.local_path(rel).with_name(f"{Path(rel).name}.lock").unlink()
            with contextlib.suppress(OSError):  # empty staging root goes too
                self.local_path(STAGING).rmdir()
        else:
            with contextlib.suppress(FileNotFoundError, OSError):
                self.fs.delete_dir(self.path(rel))

    def _clean_staging(self) -> int:
        removed = 0
        now = time.time()
        for info in self._list(STAGING):
            if info.type != pafs.FileType.Directory:
                continue
            if self.local:
                lock_file = Path(info.path).with_name(f"{info.base_name}.lock")
                if not _owner_is_dead(lock_file):
                    continue
            else:
                newest = max(
                    (
                        i.mtime.timestamp()
                        for i in self.fs.get_file_info(pafs.FileSelector(info.path, recursive=True))
                        if i.mtime is not None
                    ),
                    default=0.0,
                )
                if now - newest < REMOTE_STAGING_STALE_S:
                    continue
            self._remove_tree(self._rel(info.path))
            removed += 1
        if self.local:
            for stray in self.local_path(STAGING).glob("*.lock"):
                if not stray.with_suffix("").exists() and _owner_is_dead(stray):
                    with contextlib.suppress(OSError):
                        stray.unlink()
            with contextlib.suppress(OSError):
                self.local_path(STAGING).rmdir()
        return removed

    def _clean_orphans(self) -> int:
        """Delete Parquet files of committed datasets that no commit names."""
        manifests = self.manifests()
        wanted = {f for m in manifests for f in m.all_files()}
        datasets = {d for m in manifests for d in m.files if d != "recordings"}
        removed = 0
        for name in sorted(datasets):
            for info in self._list(name, recursive=True):
                rel = self._rel(info.path)
                if info.is_file and rel.endswith(".parquet") and rel not in wanted:
                    log.info("%s: removing orphan %s", self.uri, rel)
                    self._delete(rel)
                    removed += 1
        return removed

    # ------------------------------------------------------------------ reading
    def dataset_files(self, dataset: str) -> list[str] | None:
        """Committed files of one dataset, or None if no commit names the dataset."""
        files: set[str] = set()
        named = False
        for m in self.manifests():
            if dataset in m.files:
                named = True
                files.update(m.files[dataset])
        return sorted(files) if named else None

    def dataset(self, dataset: str) -> ds.Dataset:
        """One dataset as a pyarrow dataset of committed files (hive partition columns).

        Settle interrupted commits first (``settle``); never call it holding the lock."""
        import pyarrow.dataset as ds  # pulls in pandas: only for reading back

        base = self.path(dataset)
        files = self.dataset_files(dataset)
        if files is None:
            if not self._exists(dataset):
                raise FileNotFoundError(f"{base}: no such dataset in the store")
            files = sorted(
                self._rel(i.path)
                for i in self._list(dataset, recursive=True)
                if i.is_file and i.path.endswith(".parquet")
            )
        keys: list[str] = []
        for part in files[0].split("/")[1:-1] if files else []:
            keys.append(part.partition("=")[0])
        partitioning = ds.partitioning(pa.schema([(k, pa.string()) for k in keys]), flavor="hive")
        return ds.dataset(
            [self.path(f) for f in files],
            filesystem=self.fs,
            format="parquet",
            partitioning=partitioning,
            partition_base_dir=base,
        )

    def settle(self) -> None:
        """Roll interrupted commits forward, if there are any and the store is writable."""
        if self._list(JOURNAL):
            with contextlib.suppress(OSError):  # read-only: read what is committed
                self.recover(journals_only=True)

    def read_dataset(self, dataset: str) -> pa.Table:
        self.settle()
        with self.lock(shared=True):
            table: pa.Table = self.dataset(dataset).to_table()
        return table


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _fsync_file(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _prune_empty(directory: Path, stop: Path) -> None:
    while directory != stop and stop in directory.parents:
        try:
            directory.rmdir()
        except OSError:
            return
        directory = directory.parent


def _owner_is_dead(lock_file: Path) -> bool:
    """The staging owner holds an exclusive flock on ``<txid>.lock`` while it lives."""
    try:
        fd = os.open(lock_file, os.O_RDWR)
    except FileNotFoundError:
        return True  # the owner creates the lock before the directory
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    finally:
        os.close(fd)
    return True


def _dictionary_columns(schema: pa.Schema) -> list[str]:
    """The columns worth a dictionary: strings (frame ids, topics, part ids repeat)."""
    return [
        f.name
        for f in schema
        if pa.types.is_string(f.type)
        or pa.types.is_large_string(f.type)
        or pa.types.is_dictionary(f.type)
    ]


def _split_columns(schema: pa.Schema) -> dict[str, str]:
    """Float columns, stored byte-split (``BYTE_STREAM_SPLIT``): a coordinate's sign,
    exponent and leading mantissa bytes barely change between samples, and zstd finds
    that once they sit together. 577k path rows (x, y, z, deviation): 18.7 → 15.5 MB,
    write 116-135 → 109-116 ms of CPU, against plain pages of the same zstd."""
    return {
        f.name: "BYTE_STREAM_SPLIT"
        for f in schema
        if pa.types.is_float32(f.type) or pa.types.is_float64(f.type)
    }


def _delta_columns(schema: pa.Schema) -> dict[str, str]:
    """Integer columns that climb: times (``*_ns``) and ``part_seq``. Delta encoding
    stores a 250 Hz clock in a few bits a row, where plain pages and zstd kept ~2.4 bytes
    (1M TCP rows: 2.4 MB → 6 kB per time column, and half the write time)."""
    return {
        f.name: "DELTA_BINARY_PACKED"
        for f in schema
        if pa.types.is_integer(f.type) and (f.name.endswith("_ns") or f.name == "part_seq")
    }


def _write_parquet(table: pa.Table, path: str, fs: pafs.FileSystem) -> None:
    """One Parquet file, zstd (Arrow's default level), dictionary pages for the string
    columns only: numbers (poses, times) rarely repeat, and trying a dictionary on each
    float column before falling back to plain pages was a quarter of the write time.
    Times and sequence numbers are delta-encoded (see ``_delta_columns``), floats split
    by byte (see ``_split_columns``)."""
    pq.write_table(
        table,
        path,
        filesystem=fs,
        compression="zstd",
        use_dictionary=_dictionary_columns(table.schema),
        column_encoding=(_delta_columns(table.schema) | _split_columns(table.schema)) or None,
    )


class Transaction:
    """The files of one log on their way into the store (see the module docstring)."""

    def __init__(
        self,
        store: Store,
        sha256: str,
        metadata: Mapping[str, str],
        kind: str,
        config_hash: str,
        run_key: str,
    ) -> None:
        self.store = store
        self.sha256 = sha256
        self.key = log_key(sha256)
        self.metadata = dict(metadata)
        self.kind = kind
        self.config_hash = config_hash
        self.run_key = run_key
        self.txid = uuid.uuid4().hex
        self.staging = f"{STAGING}/{self.txid}"
        self.files: dict[str, list[str]] = {}
        self.rows: dict[str, int] = {}
        self.manifest: Manifest | None = None
        self.committed = False
        self._journaled = False  # from then on the staging belongs to the journal
        self._owner: IO[bytes] | None = None
        self._tmp: tempfile.TemporaryDirectory[str] | None = None
        if store.local:
            lock_file = store.local_path(f"{self.staging}.lock")
            lock_file.parent.mkdir(parents=True, exist_ok=True)
            self._owner = lock_file.open("wb")
            fcntl.flock(self._owner.fileno(), fcntl.LOCK_EX)
        store._mkdirs(self.staging)

    # ------------------------------------------------------------------ staging
    def add_table(
        self, dataset: str, table: pa.Table, *, parts: pa.Table | None = None, piece: int = 0
    ) -> None:
        """Stage one dataset of the log; rows with ``part_seq`` go by their part's date
        and fixture (from ``parts``), everything else by log alone. A dataset written in
        several pieces (a long log, segment by segment) numbers them: ``part-<piece>``."""
        table = with_metadata(table, self.metadata)
        for rel, rows in split_partitions(dataset, table, self.key, parts, f"part-{piece}.parquet"):
            if piece and rows.num_rows == 0:
                continue  # later pieces add files only where they have rows
            target = f"{self.staging}/{rel}"
            self.store._mkdirs(target.rpartition("/")[0])
            _write_parquet(rows, self.store.path(target), self.store.fs)
            if self.store.local:
                _fsync_file(self.store.local_path(target))
            self.files.setdefault(dataset, []).append(rel)
        self.rows[dataset] = self.rows.get(dataset, 0) + table.num_rows

    def scratch_path(self, rel: str) -> Path:
        """A local path to write a file that ``add_file(rel, path)`` then stages."""
        if self.store.local:
            target = self.store.local_path(f"{self.staging}/{rel}")
        else:
            if self._tmp is None:
                self._tmp = tempfile.TemporaryDirectory(prefix="posetrail-")
            target = Path(self._tmp.name) / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        return target

    def add_file(self, rel: str, local: Path, *, group: str = "recordings") -> None:
        target = f"{self.staging}/{rel}"
        if not (self.store.local and local == self.store.local_path(target)):
            self.store._mkdirs(target.rpartition("/")[0])
            with (
                local.open("rb") as src,
                self.store.fs.open_output_stream(self.store.path(target)) as dst,
            ):
                shutil.copyfileobj(src, dst, 1 << 20)
        if self.store.local:
            _fsync_file(self.store.local_path(target))
        self.files.setdefault(group, []).append(rel)

    # ------------------------------------------------------------------ commit
    def commit(self, *, skip_if_current: bool = False) -> Manifest:
        store = self.store
        manifest_path = f"{COMMITS}/{manifest_name(self.key, self.kind)}"
        journal_path = f"{JOURNAL}/{self.key}.{safe_name(self.kind)}.json"
        with store.lock():
            if store._exists(journal_path):  # an earlier commit of this log died midway
                old_journal = store._read_json(journal_path)
                if old_journal is not None:
                    store._apply(journal_path, old_journal)
            old = store.manifest(self.sha256, self.kind)
            if (
                skip_if_current
                and old is not None
                and old.run_key == self.run_key
                and set(self.files) <= {k for k, v in old.files.items() if v}
            ):
                self.manifest = old  # a concurrent run committed this log meanwhile
                return old
            new_files = {f for paths in self.files.values() for f in paths}
            manifest = Manifest(
                sha256=self.sha256,
                kind=self.kind,
                config_hash=self.config_hash,
                run_key=self.run_key,
                posetrail_version=self.metadata.get("posetrail_version", ""),
                source_file=self.metadata.get("source_file", ""),
                txid=self.txid,
                committed_at=dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
                files={k: sorted(v) for k, v in sorted(self.files.items())},
                rows=dict(sorted(self.rows.items())),
            )
            journal = {
                "txid": self.txid,
                "staging": self.staging,
                "moves": [[f"{self.staging}/{f}", f] for f in sorted(new_files)],
                "deletes": sorted(set(old.all_files()) - new_files) if old else [],
                "manifest_path": manifest_path,
                "manifest": manifest.to_json(),
            }
            store._write_json_atomic(journal_path, journal)
            self._journaled = True
            store._apply(journal_path, journal)
        self.manifest = manifest
        self.committed = True
        return manifest

    def discard(self) -> None:
        """Drop whatever is still staged (after a commit: nothing; after an error: all)."""
        if not (self.committed or self._journaled):
            self.store._remove_tree(self.staging)
        if self._owner is not None:
            with contextlib.suppress(OSError):
                self.store.local_path(f"{self.staging}.lock").unlink()
            self._owner.close()
            self._owner = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        if self.store.local:
            with contextlib.suppress(OSError):
                self.store.local_path(STAGING).rmdir()
