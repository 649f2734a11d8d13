"""Deterministic tar writing with byte spans, and reading a span back.

Members are written with mtime 0, uid/gid 0, empty owner names and mode 0444, in the order given,
so the same samples always give the same bytes. Each sample is recorded as the byte span
(offset of its first header, length up to the end of its last member's padding); spans can be
copied verbatim into another tar, which is how scenes are packed into shards without re-encoding.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import hashlib
import io
import os
import sys
import tarfile

from . import storage

BLOCK = tarfile.BLOCKSIZE  # 512
END_OF_ARCHIVE = b"\0" * (2 * BLOCK)


_PADDING = [b"\0" * n for n in range(BLOCK)]


def _member_header(name: str, size: int) -> bytes:
    info = tarfile.TarInfo(name)
    info.size = size
    info.mtime = 0
    info.mode = 0o444
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    return info.tobuf(format=tarfile.PAX_FORMAT, encoding="utf-8", errors="strict")


def sample_chunks(key: str, members: list[tuple[str, bytes]]) -> list[bytes]:
    """``sample_bytes`` as the list of pieces (header, data, padding per member), not joined:
    a writer writes them in turn without copying megabytes of depth into one buffer."""
    chunks = []
    for field, data in members:
        chunks.append(_member_header(f"{key}.{field}", len(data)))
        chunks.append(data)
        pad = (-len(data)) % BLOCK
        if pad:
            chunks.append(_PADDING[pad])
    return chunks


def sample_bytes(key: str, members: list[tuple[str, bytes]]) -> bytes:
    """The raw tar bytes (headers, data, padding) of one sample: members named ``key.field``."""
    return b"".join(sample_chunks(key, members))


_RING = 3  # buffers in flight with hash_behind: one being hashed, one being copied, one spare


class _HashBehind:
    """sha256 updates on one thread, applied in the order given; ``wait`` for one buffer or all."""

    def __init__(self):
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="sha256")
        self._pending: dict[int, concurrent.futures.Future] = {}

    def update(self, turn: int, sha, view) -> None:
        self._pending[turn] = self._pool.submit(sha.update, view)

    def wait(self, turn: int | None = None) -> None:
        for t in ([turn] if turn is not None else list(self._pending)):
            future = self._pending.pop(t, None)
            if future is not None:
                future.result()

    def close(self) -> None:
        self.wait()
        self._pool.shutdown()


WRITEBACK_BYTES = 16 << 20
"""A durable writer starts the writeback of each this many bytes as they are written."""


def _writeback_starter():
    """``f(fd, offset, nbytes)`` starting asynchronous writeback of a file range (Linux
    ``sync_file_range(SYNC_FILE_RANGE_WRITE)``), or None where there is none. It does not wait for
    the disk and makes nothing durable: the ``fsync`` at close still does that."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.sync_file_range
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_int64, ctypes.c_int64, ctypes.c_uint]
    fn.restype = ctypes.c_int

    def start(fd: int, offset: int, nbytes: int) -> None:
        fn(fd, offset, nbytes, 2)  # SYNC_FILE_RANGE_WRITE; a failure only means no head start
    return start


_start_writeback = _writeback_starter()


class HashingWriter:
    """Append-only file writer that tracks the position and the sha256 of everything written.

    ``durable=False`` skips the fsync on close: for files that are a cache of work a re-run can
    redo (a scene's staging tar), never for what a manifest lists.
    """

    def __init__(self, path: str, hashing: bool = True, durable: bool = True, hash_behind: bool = False):
        self.path = path
        self._f = open(path, "wb")
        self._sha = hashlib.sha256() if hashing else None
        self.durable = durable
        self.size = 0
        self._buffers = [bytearray() for _ in range(_RING if hash_behind and hashing else 1)]
        self._turn = 0
        self._behind = _HashBehind() if hash_behind and hashing else None
        self._written_back = 0  # writeback of [0, this) has been started (durable files)

    def write(self, data: bytes) -> int:
        offset = self.size
        self._f.write(data)
        if self._sha is not None:
            if self._behind is not None:
                self._behind.wait()
            self._sha.update(data)
        self.size += len(data)
        self._start_writeback()
        return offset

    def write_chunks(self, chunks: list[bytes]) -> tuple[int, int]:
        """Write pieces back to back; returns (offset of the first, total length)."""
        offset = self.size
        for c in chunks:
            self.write(c)
        return offset, self.size - offset

    def copy_from(self, src, offset: int, length: int) -> int:
        """Append ``length`` bytes of the open binary file ``src`` from ``offset``; returns where they went.

        Through reused buffers: packing copies every staged frame, and a fresh ``bytes`` per
        frame costs an allocation and its page faults each time. With ``hash_behind`` the sha256
        of the copy is computed on a thread while the next span is read and written (hashing
        releases the GIL; it is most of a packed frame's time), in order, on a ring of buffers."""
        turn = self._turn
        if self._behind is not None:
            self._behind.wait(turn)  # this buffer's previous contents are hashed
        if len(self._buffers[turn]) < length:
            self._buffers[turn] = bytearray(length)
        view = memoryview(self._buffers[turn])[:length]
        src.seek(offset)
        got = src.readinto(view)
        if got != length:
            raise ValueError(f"{getattr(src, 'name', src)}: span at {offset}+{length} runs past the end of the file")
        if self._behind is None:
            return self.write(view)
        at = self.size
        self._f.write(view)
        self._behind.update(turn, self._sha, view)
        self._turn = (turn + 1) % len(self._buffers)
        self.size += length
        self._start_writeback()
        return at

    def _start_writeback(self) -> None:
        """Durable files: ask the kernel to start writing what is written so far, every
        ``WRITEBACK_BYTES``, so the fsync at close finds little left to write (the disk works while
        the CPU converts, instead of after it)."""
        if self.durable and self.size - self._written_back >= WRITEBACK_BYTES and _start_writeback is not None:
            self._f.flush()
            _start_writeback(self._f.fileno(), self._written_back, self.size - self._written_back)
            self._written_back = self.size

    def flush(self) -> None:
        """Hand what was written to the OS, so another process can read it (no fsync)."""
        self._f.flush()

    def mark(self) -> tuple:
        """The writer's state now, for ``rewind``."""
        if self._behind is not None:
            self._behind.wait()
        return self.size, (self._sha.copy() if self._sha is not None else None)

    def rewind(self, mark: tuple) -> None:
        """Forget everything written since ``mark``: the file is truncated and the hash restored."""
        size, sha = mark
        if self._behind is not None:
            self._behind.wait()
        self._f.flush()
        self._f.truncate(size)
        self._f.seek(size)
        self._written_back = min(self._written_back, size)
        self.size, self._sha = size, sha

    def close(self) -> str | None:
        """Terminate the archive, fsync (if durable) and close; returns the hex sha256 of the whole file (if hashing)."""
        self.write(END_OF_ARCHIVE)
        self._f.flush()
        if self.durable:
            os.fsync(self._f.fileno())
        self._f.close()
        if self._behind is not None:
            self._behind.close()
        return self._sha.hexdigest() if self._sha is not None else None

    def abort(self) -> None:
        if self._behind is not None:
            self._behind.close()
        self._f.close()
        if os.path.exists(self.path):
            os.remove(self.path)


def read_span(path: str, offset: int, length: int) -> bytes:
    """One frame's bytes: a seek and read locally, one ranged GET for a URL (``datasets.storage``)."""
    if storage.is_url(path):
        data = storage.read_range(path, offset, length)
    else:
        with open(path, "rb") as f:
            f.seek(offset)
            data = f.read(length)
    if len(data) != length:
        raise ValueError(f"{path}: span at {offset}+{length} runs past the end of the file")
    return data


def parse_sample(span: bytes) -> dict[str, bytes]:
    """Members of one sample span as {member name: bytes}; raises ValueError on a corrupt span.

    Through ``iter_members`` (5x faster than ``tarfile`` on a 5-member frame)."""
    try:
        return dict(iter_members(io.BytesIO(span)))
    except ValueError as exc:
        raise ValueError(f"corrupt tar span: {exc}") from exc


# ---------------------------------------------------------------- streaming reads

_REGULAR = (b"0", b"\0", b"7")  # regular file, old-style regular file, contiguous file
_MAX_META = 1 << 20  # a pax or GNU long-name record larger than this is not a header we wrote


def _number(field: bytes, what: str) -> int:
    """A tar numeric field: NUL/space-terminated octal, or GNU base-256 when the top bit is set."""
    if field[0] & 0x80:
        n = int.from_bytes(field[1:], "big")
        return n - (1 << (8 * len(field) - 8)) if field[0] & 0x40 else n
    text = field.split(b"\0", 1)[0].strip()
    try:
        return int(text, 8) if text else 0
    except ValueError:
        raise ValueError(f"tar header has a bad {what} field {field!r}") from None


def _read_exact(stream, n: int, what: str) -> bytes:
    data = stream.read(n)
    if len(data) != n:
        raise ValueError(f"tar truncated: {len(data)} of {n} bytes of {what}")
    return data


def _pax_records(data: bytes) -> dict[str, str]:
    """The ``length key=value\n`` records of a pax extended header."""
    out, i = {}, 0
    while i < len(data) and data[i:i + 1] != b"\0":
        space = data.index(b" ", i)
        length = int(data[i:space])
        if length <= 0:
            raise ValueError("tar pax record with a bad length")
        key, _, value = data[space + 1:i + length - 1].partition(b"=")
        out[key.decode("utf-8")] = value.decode("utf-8")
        i += length
    return out


def iter_members(stream):
    """(name, bytes) of each regular-file member of a tar read front to back from ``stream``.

    For streaming shards (a file, an HTTP body, a pipe): each header is one 512-byte read and each
    member's data one read, instead of ``tarfile``'s 10 KiB record reads. Understands what tar
    writers emit for long names (pax ``path``/``size`` records, GNU ``././@LongLink``); skips
    directories, links and other non-files. Raises ValueError on a bad header checksum, an
    unreadable field or truncated data; stops at the end-of-archive block or at a clean EOF.
    """
    pending: dict[str, str] = {}
    while True:
        header = stream.read(BLOCK)
        if not header:
            return
        if len(header) != BLOCK:
            raise ValueError(f"tar truncated: a {len(header)}-byte header block")
        if header == b"\0" * BLOCK:
            return  # end of archive (the second zero block need not be read)
        stored = _number(header[148:156], "checksum")
        blank = header[:148] + b" " * 8 + header[156:]
        if stored != sum(blank) and stored != sum(b - 256 if b > 127 else b for b in blank):  # signed: old tars
            raise ValueError(f"tar header checksum mismatch (stored {stored}, computed {sum(blank)})")
        size = _number(header[124:136], "size")
        kind = header[156:157]
        name = header[:100].split(b"\0", 1)[0]
        if header[257:263] == b"ustar\0" and header[345]:  # POSIX prefix field
            name = header[345:500].split(b"\0", 1)[0] + b"/" + name
        name = name.decode("utf-8", "surrogateescape")
        if kind in (b"x", b"L") and size > _MAX_META:
            raise ValueError(f"tar {kind.decode()} header of {size} bytes")
        if kind not in _REGULAR:  # metadata for the next member, or something to skip
            data = _read_exact(stream, size + (-size) % BLOCK, f"a {kind!r} member")[:size]
            if kind == b"x":
                pending.update(_pax_records(data))
            elif kind == b"L":
                pending["path"] = data.split(b"\0", 1)[0].decode("utf-8", "surrogateescape")
            elif kind != b"g":  # a skipped directory or link uses up the records meant for it
                pending = {}
            continue
        if "size" in pending:
            size = int(pending["size"])
        name = pending.get("path", name)
        pending = {}
        data = _read_exact(stream, size, f"member {name}")
        if size % BLOCK:
            _read_exact(stream, BLOCK - size % BLOCK, f"the padding of member {name}")
        yield name, data


def iter_samples(stream):
    """(key, {member name: bytes}) of each sample: consecutive members sharing a key, webdataset's
    grouping (the key is the path up to the first dot of the file name)."""
    key, members = None, {}
    for name, data in iter_members(stream):
        folder, _, base = name.rpartition("/")
        stem = base.split(".", 1)[0]
        k = f"{folder}/{stem}" if folder else stem
        if k != key and members:
            yield key, members
            members = {}
        key = k
        members[name] = data
    if members:
        yield key, members


def file_sha256(path: str, chunk: int = 1 << 22) -> str:
    sha = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            sha.update(block)
    return sha.hexdigest()
