"""Where dataset folders live: a local path, or a URL on object storage (``s3://bucket/prefix``).

Every function takes a local path or a URL. Local paths run exactly today's code (``open``,
``os.replace``); anything with a ``scheme://`` goes through fsspec, which for ``s3://`` is s3fs
(signed requests, ranged GETs, multipart uploads), and for other schemes whatever fsspec
implementation is installed (``gs://`` needs gcsfs, ...).

Credentials come only from the standard chain (environment, ``~/.aws``, instance roles): nothing
here reads or writes them. An S3-compatible server other than AWS is named by the standard
``AWS_ENDPOINT_URL`` (or ``AWS_ENDPOINT_URL_S3``) environment variable, which botocore honours
natively; we also pass it on explicitly so older botocore builds agree.

Atomic visibility: an S3 object appears only when its PUT (or the last step of a multipart upload)
completes, so a reader never sees half an object; local writes use a temporary name and rename.

Transient failures of remote calls (connection refused, timeouts, throttling, 5xx) are retried
with exponential backoff (``MAPSHARDS_STORAGE_RETRIES`` attempts, default 5, starting at
``MAPSHARDS_STORAGE_BACKOFF`` seconds, default 0.2); then ``StorageError`` names the URL. A missing
object raises ``FileNotFoundError`` at once, with the URL.

Clients are created per process (the DataLoader's forked workers each make their own).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import io
import os
import re
import shutil
import tempfile
import time

_URL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*://")
ENDPOINT_ENV = ("AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL")


class StorageError(OSError):
    """A remote operation failed after its retries; the message names the URL."""


def is_url(path: str) -> bool:
    return bool(_URL.match(str(path))) and not str(path).startswith("file://")


def join(base: str, *names: str) -> str:
    """``os.path.join`` for local paths; ``/``-joined for URLs."""
    if not is_url(base):
        return os.path.join(base, *names)
    out = base.rstrip("/")
    for n in names:
        out = f"{out}/{n.strip('/')}"
    return out


def basename(path: str) -> str:
    return os.path.basename(str(path).rstrip("/"))


# ---------------------------------------------------------------- clients

_clients: dict[tuple[str, int], object] = {}


def _protocol(url: str) -> str:
    return url.split("://", 1)[0].lower()


def filesystem(url: str):
    """The fsspec filesystem for a URL's scheme, one per (scheme, process)."""
    proto = _protocol(url)
    key = (proto, os.getpid())
    fs = _clients.get(key)
    if fs is None:
        import fsspec

        kwargs: dict = {"skip_instance_cache": True, "use_listings_cache": False}
        if proto in ("s3", "s3a"):
            endpoint = next((os.environ[k] for k in ENDPOINT_ENV if os.environ.get(k)), None)
            connect = float(os.environ.get("MAPSHARDS_STORAGE_TIMEOUT", "10"))
            # Our own retry loop (below) owns retries and backoff, so one failure is one attempt.
            kwargs.update(config_kwargs={"retries": {"max_attempts": 1, "mode": "standard"},
                                                     "connect_timeout": connect, "read_timeout": 4 * connect})
            if endpoint:
                kwargs["endpoint_url"] = endpoint
        fs = fsspec.filesystem(proto if proto != "s3a" else "s3", **kwargs)
        if hasattr(fs, "retries"):
            fs.retries = 1  # s3fs's own retry loop; ours is the one that backs off and names the URL
        _clients[key] = fs
    return fs


def _retries() -> tuple[int, float]:
    return (max(1, int(os.environ.get("MAPSHARDS_STORAGE_RETRIES", "5"))),
            float(os.environ.get("MAPSHARDS_STORAGE_BACKOFF", "0.2")))


def _transient(exc: BaseException) -> bool:
    if isinstance(exc, (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError,
                        TypeError, AttributeError, NameError)):
        return False  # the request can never succeed, or our own bug
    return isinstance(exc, Exception)


def _call(url: str, what: str, fn, *args, **kwargs):
    """``fn(*args)`` with retries and backoff for transient failures; errors name ``url``."""
    attempts, delay = _retries()
    for i in range(attempts):
        try:
            return fn(*args, **kwargs)
        except FileNotFoundError as exc:
            raise FileNotFoundError(f"{url}: no such object ({what})") from exc
        except Exception as exc:  # noqa: BLE001 - any client error; classified below
            if not _transient(exc):
                raise
            if i + 1 == attempts:
                raise StorageError(f"{url}: {what} failed after {attempts} attempts: "
                                   f"{type(exc).__name__}: {exc}") from exc
            time.sleep(delay * (2 ** i))


def _key(url: str) -> str:
    """The path fsspec expects (``bucket/key`` for S3)."""
    return url.split("://", 1)[1] if _protocol(url) in ("s3", "s3a", "gs", "gcs", "az", "abfs") else url


# ---------------------------------------------------------------- reading

def exists(path: str) -> bool:
    if not is_url(path):
        return os.path.exists(path)
    return bool(_call(path, "exists", filesystem(path).exists, _key(path)))


def size(path: str) -> int:
    if not is_url(path):
        return os.path.getsize(path)
    return int(_call(path, "size", filesystem(path).size, _key(path)))


def read_bytes(path: str) -> bytes:
    if not is_url(path):
        with open(path, "rb") as f:
            return f.read()
    return _call(path, "GET", filesystem(path).cat_file, _key(path))


def read_range(path: str, offset: int, length: int) -> bytes:
    """``length`` bytes at ``offset``: one ranged GET for URLs, one seek and read locally."""
    if not is_url(path):
        with open(path, "rb") as f:
            f.seek(offset)
            return f.read(length)
    data = _call(path, f"GET bytes {offset}-{offset + length - 1}", filesystem(path).cat_file,
                 _key(path), start=offset, end=offset + length)
    return data


def read_text(path: str, encoding: str = "utf-8") -> str:
    return read_bytes(path).decode(encoding)


def listdir(path: str) -> list[str]:
    """Names (not paths) directly inside a folder or prefix, sorted; [] when there is none."""
    if not is_url(path):
        return sorted(os.listdir(path)) if os.path.isdir(path) else []
    fs = filesystem(path)
    try:
        entries = _call(path, "LIST", fs.ls, _key(path).rstrip("/"), detail=False)
    except FileNotFoundError:
        return []
    return sorted({basename(e) for e in entries if basename(e)})


def isdir(path: str) -> bool:
    if not is_url(path):
        return os.path.isdir(path)
    return bool(listdir(path))


def coalesce(ranges: list[tuple[int, int]], max_gap: int, max_length: int | None = None) -> list[tuple[int, int, list[int]]]:
    """Merge (offset, length) ranges of one object into fewer requests.

    Ranges are sorted by offset; one starting at most ``max_gap`` bytes after the end of the
    previous one (or overlapping it) joins its request, unless the request would grow past
    ``max_length``. Returns [(offset, length, indices into ``ranges``)], each request once.
    """
    out: list[tuple[int, int, list[int]]] = []
    for i in sorted(range(len(ranges)), key=lambda i: ranges[i][0]):
        off, n = ranges[i]
        if out:
            start, length, members = out[-1]
            end = max(start + length, off + n)
            if off - (start + length) <= max_gap and (max_length is None or end - start <= max_length):
                out[-1] = (start, end - start, members + [i])
                continue
        out.append((off, n, [i]))
    return out


def coalesce_gap() -> int:
    """``MAPSHARDS_COALESCE_GAP``: bytes of gap between two wanted ranges of one object that one
    GET reads through rather than making a second request (default 1 MiB; 0: only touching ranges)."""
    return int(os.environ.get("MAPSHARDS_COALESCE_GAP", 1 << 20))


class Pending:
    """The bytes of several ranges of objects, being fetched on the storage threads; ``result()``
    waits for them (and raises what a request raised, naming its URL)."""

    def __init__(self, parts: list[tuple[concurrent.futures.Future | bytes, int, int]]):
        self._parts = parts  # per wanted range: (request's bytes or future, start within it, length)

    def result(self) -> list[bytes]:
        out = []
        for data, start, n in self._parts:
            if isinstance(data, concurrent.futures.Future):
                data = data.result()
            out.append(data if start == 0 and len(data) == n else data[start:start + n])
        return out


def submit_ranges(requests: list[tuple[str, int, int]], max_gap: int | None = None) -> Pending:
    """Start fetching (path, offset, length) ranges; a ``Pending`` gives them back in order.

    For URLs, ranges of one object within ``max_gap`` bytes (``coalesce_gap()``) of each other
    share one ranged GET, and the GETs run concurrently on the storage threads. Local paths are
    read at once, each with its own seek and read, as ``read_range`` does. A range past the end of
    its object comes back short, as from ``read_range``.
    """
    if not any(is_url(p) for p, _, _ in requests):
        return Pending([(read_range(p, o, n), 0, n) for p, o, n in requests])
    gap = coalesce_gap() if max_gap is None else max_gap
    parts: list = [None] * len(requests)
    by_path: dict[str, list[int]] = {}
    for i, (p, _, _) in enumerate(requests):
        by_path.setdefault(p, []).append(i)
    for path, idx in by_path.items():
        wanted = [requests[i][1:] for i in idx]
        if not is_url(path):
            for i, (o, n) in zip(idx, wanted):
                parts[i] = (read_range(path, o, n), 0, n)
            continue
        for start, length, members in coalesce(wanted, gap, max_length=max(DEFAULT_CHUNK, gap)):
            future = thread_pool().submit(read_range, path, start, length)
            for m in members:
                o, n = wanted[m]
                parts[idx[m]] = (future, o - start, n)
    return Pending(parts)


_pools: dict[int, concurrent.futures.ThreadPoolExecutor] = {}


def thread_pool() -> concurrent.futures.ThreadPoolExecutor:
    """Threads for concurrent remote reads, one pool per process (never shared across a fork)."""
    pool = _pools.get(os.getpid())
    if pool is None:
        pool = _pools[os.getpid()] = concurrent.futures.ThreadPoolExecutor(
            int(os.environ.get("MAPSHARDS_READ_THREADS", "8")), thread_name_prefix="storage")
    return pool


DEFAULT_CHUNK = 8 << 20
DEFAULT_AHEAD = 4


class RangeStream(io.RawIOBase):
    """A sequential binary stream of one object read as ranged GETs of ``chunk`` bytes, keeping
    ``ahead`` chunks in flight on background threads (the read-ahead that hides request latency).

    Each chunk is retried on its own, so a transient failure mid-stream costs one chunk again, not
    the whole object; a failure that outlasts the retries raises ``StorageError`` naming the URL.
    """

    def __init__(self, url: str, chunk: int | None = None, ahead: int | None = None):
        super().__init__()
        self.url = url
        self.chunk = chunk or int(os.environ.get("MAPSHARDS_READ_CHUNK", DEFAULT_CHUNK))
        self.ahead = max(1, ahead or int(os.environ.get("MAPSHARDS_READ_AHEAD", DEFAULT_AHEAD)))
        self.total = size(url)
        self._pool = concurrent.futures.ThreadPoolExecutor(self.ahead, thread_name_prefix="readahead")
        self._futures: list = []
        self._next = 0  # next offset to request
        self._buf = memoryview(b"")

    def _fill(self):
        while len(self._futures) < self.ahead and self._next < self.total:
            n = min(self.chunk, self.total - self._next)
            self._futures.append(self._pool.submit(read_range, self.url, self._next, n))
            self._next += n

    def readable(self) -> bool:
        return True

    def readinto(self, b) -> int:
        if not self._buf:
            self._fill()
            if not self._futures:
                return 0
            self._buf = memoryview(self._futures.pop(0).result())
            self._fill()
        n = min(len(b), len(self._buf))
        b[:n] = self._buf[:n]
        self._buf = self._buf[n:]
        return n

    def close(self):
        if not self.closed:
            for f in self._futures:
                f.cancel()
            self._pool.shutdown(wait=False, cancel_futures=True)
        super().close()


def open_read(path: str, chunk: int | None = None, ahead: int | None = None):
    """A buffered sequential reader: ``open(path, 'rb')`` locally, a read-ahead ``RangeStream`` for URLs."""
    if not is_url(path):
        return open(path, "rb")
    return io.BufferedReader(RangeStream(path, chunk, ahead), buffer_size=1 << 20)


@contextlib.contextmanager
def local_copy(path: str):
    """A local file with the object's bytes: ``path`` itself when local, else a temporary download."""
    if not is_url(path):
        yield path
        return
    with tempfile.TemporaryDirectory(prefix="mapshards-") as tmp:
        local = os.path.join(tmp, basename(path))
        download(path, local)
        yield local


def download(url: str, local: str) -> None:
    """Copy an object to a local file (temporary name, then rename).

    An object up to one read chunk (every manifest) comes in one GET, a consistent snapshot even
    while another process replaces it; larger ones (shards, never rewritten with other bytes) as
    read-ahead ranged GETs."""
    tmp = f"{local}.tmp-{os.getpid()}"
    if is_url(url) and size(url) <= int(os.environ.get("MAPSHARDS_READ_CHUNK", DEFAULT_CHUNK)):
        with open(tmp, "wb") as dst:
            dst.write(read_bytes(url))
    else:
        with open_read(url) as src, open(tmp, "wb") as dst:
            shutil.copyfileobj(src, dst, 1 << 22)
    os.replace(tmp, local)


# ---------------------------------------------------------------- writing

def makedirs(path: str) -> None:
    """Create a local folder; a no-op for URLs (object stores have no folders)."""
    if not is_url(path):
        os.makedirs(path, exist_ok=True)


def write_atomic(path: str, data: bytes) -> None:
    """Write ``data`` so that readers see the old object or the whole new one, never a part."""
    if not is_url(path):
        tmp = f"{path}.tmp-{os.getpid()}"
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        return
    _call(path, "PUT", filesystem(path).pipe_file, _key(path), data)


def upload_atomic(local: str, path: str) -> None:
    """Copy a local file to ``path``: a single PUT or a multipart upload (visible only once completed)."""
    if not is_url(path):
        tmp = f"{path}.tmp-{os.getpid()}"
        shutil.copyfile(local, tmp)
        os.replace(tmp, path)
        return
    _call(path, "upload", filesystem(path).put_file, local, _key(path))


def remove(path: str, missing_ok: bool = True) -> None:
    if not is_url(path):
        try:
            os.remove(path)
        except FileNotFoundError:
            if not missing_ok:
                raise
        return
    try:
        _call(path, "DELETE", filesystem(path).rm_file, _key(path))
    except FileNotFoundError:
        if not missing_ok:
            raise
