"""Remote stores and inputs: pyarrow filesystems from URIs (``s3://`` and the like)."""

from __future__ import annotations

import os

import pyarrow.fs as pafs


# ---------------------------------------------------------------------- module API
def filesystem_from_uri(uri: str) -> tuple[pafs.FileSystem, str]:
    """``pyarrow.fs.FileSystem.from_uri``, honouring ``AWS_ENDPOINT_URL_S3`` /
    ``AWS_ENDPOINT_URL`` for ``s3://`` at call time (MinIO, Ceph, a test server):
    Arrow itself reads them only once, when its S3 support starts."""
    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")
    if uri.startswith("s3://") and endpoint and "?" not in uri:
        scheme, _, host = endpoint.rpartition("://")
        fs = pafs.S3FileSystem(
            endpoint_override=host.rstrip("/"),
            scheme=scheme or "https",
            region=os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION"),
        )
        return fs, uri[len("s3://") :].rstrip("/")
    fs, path = pafs.FileSystem.from_uri(uri)
    return fs, path
