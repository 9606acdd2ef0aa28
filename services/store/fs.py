"""Where the Parquet store lives: a local directory or an S3-compatible bucket, as a pyarrow FileSystem.

:func:`filesystem_for` turns ``/data/store``, ``file:///data/store`` or ``s3://bucket/prefix`` into a
``(pyarrow.fs.FileSystem, root)`` pair. The two behave differently on commit
(:mod:`bridgecam.store.parquet_sink`): a local file is written under a temporary name, fsynced
and renamed; S3 has no rename, so an object is uploaded straight to its final key (an upload becomes
visible only when it completes) after checking that the key does not exist yet.

:func:`polars_storage_options` gives the matching ``storage_options`` for ``polars.scan_parquet`` (Polars
has its own S3 client), so the same store can be read without pyarrow.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from urllib.parse import urlparse

import pyarrow.fs as pafs


class StoreLocationError(ValueError):
    """A store URI or path that cannot be used (unknown scheme, no bucket, bad endpoint)."""


def _split_endpoint(s3_endpoint: str) -> tuple[str, str]:
    """``("host:port", "http"|"https")`` from ``http://host:port``, ``https://host`` or ``host:port``."""
    if "://" not in s3_endpoint:
        return s3_endpoint.rstrip("/"), "https"
    u = urlparse(s3_endpoint)
    if u.scheme not in ("http", "https") or not u.netloc:
        raise StoreLocationError(f"S3 endpoint must be http(s)://host[:port], got {s3_endpoint!r}")
    if u.path not in ("", "/"):
        raise StoreLocationError(f"S3 endpoint must not have a path, got {s3_endpoint!r}")
    return u.netloc, u.scheme


def filesystem_for(
    uri_or_path: str | os.PathLike[str],
    s3_endpoint: str | None = None,
    access_key: str | None = None,
    secret_key: str | None = None,
    region: str | None = None,
) -> tuple[pafs.FileSystem, str]:
    """The filesystem and root path of a store location.

    Parameters
    ----------
    uri_or_path : str or PathLike
        A local path (relative paths are made absolute), ``file:///abs/path``, or ``s3://bucket[/prefix]``.
    s3_endpoint : str, optional
        S3-compatible endpoint, ``http://host:port`` or ``https://host`` (MinIO, Ceph, moto, …); the scheme
        selects plain HTTP or TLS. None: AWS (endpoint from the region).
    access_key, secret_key : str, optional
        Credentials; None leaves them to the AWS default chain (environment, config files, instance role).
    region : str, optional
        Bucket region (``us-east-1`` for most S3-compatible servers).

    Returns
    -------
    (pyarrow.fs.FileSystem, str)
        The filesystem and the root inside it: an absolute POSIX path for local stores, ``bucket/prefix``
        (no scheme, no trailing slash) for S3.
    """
    text = os.fspath(uri_or_path)
    if text.startswith("s3://"):
        u = urlparse(text)
        if not u.netloc:
            raise StoreLocationError(f"S3 URI needs a bucket: {text!r}")
        root = (u.netloc + "/" + u.path.strip("/")).rstrip("/")
        kwargs: dict[str, object] = {"region": region}
        if access_key is not None or secret_key is not None:
            kwargs.update(access_key=access_key, secret_key=secret_key)
        if s3_endpoint:
            endpoint, scheme = _split_endpoint(s3_endpoint)
            kwargs.update(endpoint_override=endpoint, scheme=scheme)
        return pafs.S3FileSystem(**kwargs), root  # type: ignore[arg-type]
    if text.startswith("file://"):
        text = urlparse(text).path
    elif "://" in text:
        raise StoreLocationError(f"unsupported store location {text!r} (use a path, file:// or s3://)")
    return pafs.LocalFileSystem(), os.path.abspath(text)


def is_local(fs: pafs.FileSystem) -> bool:
    """True if ``fs`` is the local filesystem (rename and fsync are available)."""
    if isinstance(fs, pafs.SubTreeFileSystem):
        return is_local(fs.base_fs)
    return isinstance(fs, pafs.LocalFileSystem)


def join(root: str, *parts: str) -> str:
    """Join path parts with ``/`` (pyarrow filesystem paths are POSIX-style on every backend)."""
    out = root.rstrip("/")
    for p in parts:
        out = f"{out}/{p.strip('/')}"
    return out


def polars_storage_options(
    s3_endpoint: str | None = None,
    access_key: str | None = None,
    secret_key: str | None = None,
    region: str | None = None,
) -> dict[str, str]:
    """``storage_options`` for ``polars.scan_parquet("s3://…")`` matching :func:`filesystem_for`'s arguments."""
    opts: dict[str, str] = {}
    if s3_endpoint:
        endpoint, scheme = _split_endpoint(s3_endpoint)
        opts["aws_endpoint_url"] = f"{scheme}://{endpoint}"
        if scheme == "http":
            opts["aws_allow_http"] = "true"
    if access_key is not None:
        opts["aws_access_key_id"] = access_key
    if secret_key is not None:
        opts["aws_secret_access_key"] = secret_key
    if region is not None:
        opts["aws_region"] = region
    return opts


def fsync_dir(path: str | os.PathLike[str], fsync: Callable[[int], None] = os.fsync) -> None:
    """Force a local directory's entries (a new, renamed or removed file) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        fsync(fd)
    finally:
        os.close(fd)
