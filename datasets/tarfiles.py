"""Deterministic tar writing with byte spans, and reading a span back.

Members are written with mtime 0, uid/gid 0, empty owner names and mode 0444, in the order given,
so the same samples always give the same bytes. Each sample is recorded as the byte span
(offset of its first header, length up to the end of its last member's padding); spans can be
copied verbatim into another tar, which is how scenes are packed into shards without re-encoding.
"""

from __future__ import annotations

import hashlib
import io
import os
import tarfile

BLOCK = tarfile.BLOCKSIZE  # 512
END_OF_ARCHIVE = b"\0" * (2 * BLOCK)


def _member_bytes(name: str, data: bytes) -> bytes:
    info = tarfile.TarInfo(name)
    info.size = len(data)
    info.mtime = 0
    info.mode = 0o444
    info.uid = info.gid = 0
    info.uname = info.gname = ""
    header = info.tobuf(format=tarfile.PAX_FORMAT, encoding="utf-8", errors="strict")
    pad = (-len(data)) % BLOCK
    return header + data + b"\0" * pad


def sample_bytes(key: str, members: list[tuple[str, bytes]]) -> bytes:
    """The raw tar bytes (headers, data, padding) of one sample: members named ``key.field``."""
    return b"".join(_member_bytes(f"{key}.{field}", data) for field, data in members)


class HashingWriter:
    """Append-only file writer that tracks the position and the sha256 of everything written."""

    def __init__(self, path: str, hashing: bool = True):
        self.path = path
        self._f = open(path, "wb")
        self._sha = hashlib.sha256() if hashing else None
        self.size = 0

    def write(self, data: bytes) -> int:
        offset = self.size
        self._f.write(data)
        if self._sha is not None:
            self._sha.update(data)
        self.size += len(data)
        return offset

    def close(self) -> str | None:
        """Terminate the archive, fsync and close; returns the hex sha256 of the whole file (if hashing)."""
        self.write(END_OF_ARCHIVE)
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        return self._sha.hexdigest() if self._sha is not None else None

    def abort(self) -> None:
        self._f.close()
        if os.path.exists(self.path):
            os.remove(self.path)


def read_span(path: str, offset: int, length: int) -> bytes:
    with open(path, "rb") as f:
        f.seek(offset)
        data = f.read(length)
    if len(data) != length:
        raise ValueError(f"{path}: span at {offset}+{length} runs past the end of the file")
    return data


def parse_sample(span: bytes) -> dict[str, bytes]:
    """Members of one sample span as {member name: bytes}; raises ValueError on a corrupt span."""
    try:
        with tarfile.open(fileobj=io.BytesIO(span + END_OF_ARCHIVE), mode="r:") as tf:
            return {m.name: tf.extractfile(m).read() for m in tf.getmembers() if m.isfile()}
    except (tarfile.TarError, OSError) as exc:
        raise ValueError(f"corrupt tar span: {exc}") from exc


def file_sha256(path: str, chunk: int = 1 << 22) -> str:
    sha = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            sha.update(block)
    return sha.hexdigest()
