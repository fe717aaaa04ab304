"""Object storage through fsspec: URLs (``s3://bucket/path``, ``file://…``), their file system, copies both ways.

Every reader verb takes a Zarr shard or a collection folder at a URL (:mod:`mgdata.zarr.store`
opens shards through zarr's ``FsspecStore``, :mod:`mgdata.datasets.dataset` lists a folder here); an MCAP
log at a URL is copied to a temporary file first (:func:`local_copy`), since the MCAP reader
seeks. ``collect --out s3://…`` collects into a local folder and :func:`upload` s it when the run
ends, data before metadata and the manifest last, so a reader never finds a manifest whose files
are not there yet.

Credentials and the endpoint come from the usual environment, read by botocore and fsspec, not by
this module: ``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY`` (or ``AWS_PROFILE`` and
``~/.aws``), ``AWS_ENDPOINT_URL`` (or ``AWS_ENDPOINT_URL_S3``, or fsspec's
``FSSPEC_S3_ENDPOINT_URL``) for a server other than AWS, ``AWS_DEFAULT_REGION``. Only the
timeouts are set here (:data:`S3_CONFIG`), so that an endpoint nobody answers at is one error
in seconds instead of botocore's minute-long retries.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from mgdata.errors import DataError

__all__ = ["INSTALL_HINT", "S3_CONFIG", "StorageError", "check_location", "download", "error_for", "exists",
           "filesystem", "is_remote", "join", "listdir", "local_copy", "on_local", "read_bytes", "split_url",
           "storage_options", "upload"]

INSTALL_HINT = "pip install 'metagrasp[s3]'"
#: botocore settings for every s3:// file system: refused or silent endpoints fail fast (measured: a refused
#: port is one error in < 1 s), a slow transfer is not cut.
S3_CONFIG = {"connect_timeout": 5, "read_timeout": 60, "retries": {"total_max_attempts": 3, "mode": "standard"}}


class StorageError(DataError):
    """The storage itself failed (a bad URL, a missing bucket, an endpoint that does not answer, no access):
    no finding about the data, so ``validate`` stops with it instead of reporting the input INVALID."""


_checked: set[tuple] = set()  # (protocol, bucket, endpoint) already found reachable in this process


def is_remote(location: str | os.PathLike) -> bool:
    """A URL other than ``file://`` (those are local paths to every reader)."""
    text = os.fspath(location)
    return "://" in text and not text.startswith("file://")


def split_url(url: str) -> tuple[str, str]:
    """``(protocol, path)`` of an fsspec URL; DataError for a URL no installed fsspec backend knows or an s3 URL
    without a bucket."""
    import fsspec

    protocol, sep, path = url.partition("://")
    if not sep or not protocol:
        raise StorageError(f"{url}: not a URL (expected PROTOCOL://PATH, e.g. s3://bucket/folder)")
    if protocol not in fsspec.available_protocols():
        raise StorageError(f"{url}: unknown storage protocol {protocol!r} (use s3://bucket/path or a local path)")
    if protocol in ("s3", "s3a") and not path.split("/", 1)[0]:
        raise StorageError(f"{url}: no bucket (expected s3://BUCKET/path)")
    return protocol, path.rstrip("/")


def _endpoint() -> str | None:
    return os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL")


def storage_options(url: str) -> dict:
    """The options this package adds for ``url``'s file system: timeouts for s3, and the endpoint the env
    names passed explicitly, so that fsspec's cache of file systems never hands out one for another endpoint."""
    if split_url(url)[0] not in ("s3", "s3a"):
        return {}
    endpoint = _endpoint()
    return {"config_kwargs": S3_CONFIG, **({"endpoint_url": endpoint} if endpoint else {})}


def error_for(url: str, e: BaseException) -> StorageError:
    """A storage library's exception as one line naming ``url`` and, where known, the fix."""
    name = type(e).__name__
    text = (str(e).strip().splitlines() or [name])[0][:200]
    if name in ("EndpointConnectionError", "ConnectTimeoutError", "ConnectionClosedError", "ClientConnectorError") \
            or isinstance(e, (ConnectionError, TimeoutError)):
        where = _endpoint() or os.environ.get("FSSPEC_S3_ENDPOINT_URL") or "AWS's"
        return StorageError(f"{url}: the storage endpoint ({where}) does not answer ({text}); check AWS_ENDPOINT_URL")
    if name in ("NoCredentialsError", "PartialCredentialsError") or isinstance(e, PermissionError):
        return StorageError(f"{url}: access denied or no credentials ({text}); set AWS_ACCESS_KEY_ID and "
                         "AWS_SECRET_ACCESS_KEY (or AWS_PROFILE)")
    if isinstance(e, FileNotFoundError):
        return StorageError(f"{url}: not found ({text})")
    return StorageError(f"{url}: storage error ({name}: {text})")


def filesystem(url: str):
    """``(fs, path)`` for ``url``: an fsspec file system with :func:`storage_options`; DataError where the
    backend is not installed or the URL is bad."""
    split_url(url)
    from fsspec.core import url_to_fs

    try:
        return url_to_fs(url, **storage_options(url))
    except ImportError as e:
        raise StorageError(f"{url}: this storage needs a package that is not installed ({e}); {INSTALL_HINT}") \
            from None
    except ValueError as e:
        raise StorageError(f"{url}: cannot open this URL ({e})") from None


def check_location(url: str) -> None:
    """Refuse a URL whose bucket does not exist or whose endpoint does not answer, in one line; once per
    bucket and process (a reader opens many shards of one bucket)."""
    protocol, path = split_url(url)
    if protocol not in ("s3", "s3a"):
        return
    bucket = path.split("/", 1)[0]
    key = (protocol, bucket, _endpoint())
    if key in _checked:
        return
    fs, _ = filesystem(url)
    where = f"{protocol}://{bucket}"
    try:
        fs.info(bucket)
    except FileNotFoundError:
        raise StorageError(f"{where}: bucket {bucket!r} does not exist (or is not visible with these credentials)") \
            from None
    except Exception as e:  # botocore's and aiohttp's own exception types
        raise error_for(where, e) from None
    _checked.add(key)


def join(url: str, *names: str) -> str:
    """``url/name/...`` (no ``os.path`` semantics: URLs always use ``/``); a bad URL is refused first."""
    protocol, path = split_url(url)
    return "/".join([f"{protocol}://{path}", *names])


def _call(url: str, fn, *args, **kwargs):
    check_location(url)
    try:
        return fn(*args, **kwargs)
    except FileNotFoundError:
        raise
    except Exception as e:
        raise error_for(url, e) from None


def exists(url: str) -> bool:
    """Whether a file (or a folder with something in it) is at ``url``."""
    fs, path = filesystem(url)
    return bool(_call(url, fs.exists, path))


def read_bytes(url: str, end: int | None = None) -> bytes:
    """The object at ``url`` (its first ``end`` bytes where given); FileNotFoundError where there is none."""
    fs, path = filesystem(url)
    return _call(url, fs.cat_file, path, start=None if end is None else 0, end=end)


def listdir(url: str) -> list[str]:
    """The names (not paths) directly inside the folder ``url``; empty where there is nothing."""
    fs, path = filesystem(url)
    try:
        entries = _call(url, fs.ls, path, detail=False)
    except FileNotFoundError:
        return []
    return sorted({e.rstrip("/").rsplit("/", 1)[-1] for e in entries if e.rstrip("/") != path})


@contextlib.contextmanager
def local_copy(url: str):
    """A temporary local copy of the file at ``url`` for readers that need a seekable local file (MCAP);
    removed on exit."""
    fs, path = filesystem(url)
    folder = tempfile.mkdtemp(prefix="metagrasp-remote-")
    try:
        local = os.path.join(folder, path.rsplit("/", 1)[-1] or "file")
        try:
            _call(url, fs.get_file, path, local)
        except FileNotFoundError:
            raise DataError(f"{url}: no such file") from None
        yield local
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def on_local(location: str, fn):
    """``fn(path)`` for a local path, ``fn(copy)`` on a :func:`local_copy` of a remote one."""
    if not is_remote(location):
        return fn(location)
    with local_copy(location) as local:
        return fn(local)


def download(url: str, folder: str | os.PathLike) -> int:
    """Copy every file under ``url`` into ``folder`` (made), keeping the layout; returns the bytes copied."""
    fs, root = filesystem(url)
    found = _call(url, fs.find, root, detail=True)
    rpaths, lpaths, total = [], [], 0
    for key, info in sorted(found.items()):
        if info.get("type") == "directory":
            continue
        rel = key[len(root):].lstrip("/")
        if not rel:
            continue
        target = Path(folder, *rel.split("/"))
        target.parent.mkdir(parents=True, exist_ok=True)
        rpaths.append(key)
        lpaths.append(str(target))
        total += int(info.get("size") or 0)
    Path(folder).mkdir(parents=True, exist_ok=True)
    if rpaths:
        _call(url, fs.get, rpaths, lpaths)
    return total


def _upload_order(rel: str, last: tuple[str, ...]) -> tuple[int, int]:
    """The batch a file goes in: data files first, then Zarr metadata deepest first (arrays before their
    group), ``last`` at the end, one by one: a copy cut short leaves no metadata that promises data the store
    does not hold yet."""
    parts = rel.split("/")
    if rel in last:
        return 2, last.index(rel)
    if parts[-1] == "zarr.json":
        return 1, -len(parts)
    return 0, 0


def upload(folder: str | os.PathLike, url: str, skip: tuple[str, ...] = (), last: tuple[str, ...] = (),
           only: list[str] | None = None) -> int:
    """Copy every file under ``folder`` to ``url`` (replacing what is there of the same name), in the order of
    :func:`_upload_order`; ``skip``: top-level names left out (a lock file), ``last``: names written last
    (a manifest), ``only``: just these relative paths (what changed). Returns the bytes copied."""
    fs, root = filesystem(url)
    check_location(url)
    base = Path(folder)
    wanted = None if only is None else set(only)
    files = sorted((p.relative_to(base).as_posix(), p) for p in base.rglob("*")
                   if p.is_file() and p.relative_to(base).parts[0] not in skip
                   and (wanted is None or p.relative_to(base).as_posix() in wanted))
    groups: dict[tuple[int, int], list[tuple[str, Path]]] = {}
    for rel, p in files:
        groups.setdefault(_upload_order(rel, last), []).append((rel, p))
    total = 0
    for _, batch in sorted(groups.items()):  # each batch copied in parallel, the batches in order
        lpaths = [str(p) for _, p in batch]
        rpaths = [f"{root}/{rel}" for rel, _ in batch]
        _call(url, fs.put, lpaths, rpaths)
        total += sum(p.stat().st_size for _, p in batch)
    return total
