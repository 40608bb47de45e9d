"""pandas kept out of a command's process (see :func:`pandas_withheld`); stdlib only,
so that a command may enter it before numpy and pyarrow load."""

from __future__ import annotations

import contextlib
import importlib.abc
import sys
from collections.abc import Iterator
from typing import Any


class _NoPandas(importlib.abc.MetaPathFinder):
    def find_spec(self, name: str, path: Any = None, target: Any = None) -> None:
        if name.partition(".")[0] == "pandas":
            raise ImportError("pandas withheld from pyarrow's probe (ingest.pandas_probe)")


@contextlib.contextmanager
def pandas_withheld() -> Iterator[None]:
    """pandas out of reach while the block runs, for a command's process.

    pyarrow looks for pandas objects at its first ``pa.scalar``, ``to_numpy``,
    ``pc.equal(column, "text")`` and the like, importing pandas to do so: 0.23 s, a
    fifth of a 1,200-part run. posetrail never hands pyarrow a pandas object, and none
    of the libraries a command uses (pyarrow's datasets, DuckDB, dask, rerun, mcap,
    rosbags) needs pandas; with the import refused, pyarrow's probe answers "no pandas"
    and the run goes on. Outside the block pandas is importable again (and pyarrow's
    ``to_pandas`` imports it then). A process that has pandas already is left alone."""
    if "pandas" in sys.modules:
        yield
        return
    blocker = _NoPandas()
    sys.meta_path.insert(0, blocker)
    try:
        yield
    finally:
        sys.meta_path.remove(blocker)
