"""HashingWriter: the sha256 it reports is the file's, whatever mix of writes, copies and rewinds made it."""

import hashlib
import os
import random

import pytest

from datasets import tarfiles


@pytest.mark.parametrize("hash_behind", [False, True], ids=["inline", "hash-behind"])
@pytest.mark.parametrize("seed", range(12))
def test_reported_sha256_is_the_files(tmp_path, seed, hash_behind):
    rng = random.Random(seed)
    src_path = tmp_path / "src.bin"
    src_path.write_bytes(rng.randbytes(1 << 16))
    out = str(tmp_path / "out.tar")
    w = tarfiles.HashingWriter(out, hash_behind=hash_behind)
    marks = []
    with open(src_path, "rb") as src:
        for _ in range(rng.randint(5, 30)):
            op = rng.random()
            if op < 0.5:
                n = rng.randint(1, 9000)
                at = w.copy_from(src, rng.randint(0, (1 << 16) - n), n)
                assert at == w.size - n
            elif op < 0.7:
                w.write(rng.randbytes(rng.randint(0, 700)))
            elif op < 0.85:
                marks.append(w.mark())
            elif marks:
                w.rewind(marks.pop(rng.randrange(len(marks))))
                marks = [m for m in marks if m[0] <= w.size]
        sha = w.close()
    data = open(out, "rb").read()
    assert len(data) == w.size
    assert data.endswith(tarfiles.END_OF_ARCHIVE)
    assert sha == hashlib.sha256(data).hexdigest()


def test_copy_past_the_end_names_the_file(tmp_path):
    src_path = tmp_path / "staged.tar"
    src_path.write_bytes(b"x" * 100)
    w = tarfiles.HashingWriter(str(tmp_path / "out.tar"), hash_behind=True)
    with open(src_path, "rb") as src, pytest.raises(ValueError, match="staged.tar"):
        w.copy_from(src, 50, 100)
    w.abort()
    assert not os.path.exists(tmp_path / "out.tar")


@pytest.mark.parametrize("seed", range(6))
def test_writeback_is_started_behind_the_writes_of_durable_files_only(tmp_path, monkeypatch, seed):
    """Each started range begins where the last ended (or where a rewind cut the file), is at
    least WRITEBACK_BYTES and lies inside what was written and handed to the OS; the bytes and
    sha256 are those written without it."""
    monkeypatch.setattr(tarfiles, "WRITEBACK_BYTES", 4096)
    started = []

    def spy(fd, offset, nbytes):
        assert os.fstat(fd).st_size >= offset + nbytes  # flushed to the OS before it is started
        started.append((fd, offset, nbytes))
    rng = random.Random(seed)
    src_path = tmp_path / "src.bin"
    src_path.write_bytes(rng.randbytes(1 << 16))
    results = {}
    for mode in ("durable", "cache", "none"):
        started.clear()
        monkeypatch.setattr(tarfiles, "_start_writeback", None if mode == "none" else spy)
        r = random.Random(seed)
        w = tarfiles.HashingWriter(str(tmp_path / f"{mode}.tar"), durable=mode != "cache", hash_behind=True)
        expected_start, mark = 0, None
        with open(src_path, "rb") as src:
            for _ in range(60):
                seen = len(started)
                op = r.random()
                if op < 0.6:
                    n = r.randint(1, 3000)
                    w.copy_from(src, r.randint(0, (1 << 16) - n), n)
                elif op < 0.85:
                    w.write(r.randbytes(r.randint(0, 2000)))
                elif mark is None:
                    mark = w.mark()
                else:
                    w.rewind(mark)
                    expected_start = min(expected_start, mark[0])
                    mark = None
                assert len(started) - seen <= 1
                for _, offset, nbytes in started[seen:]:
                    assert offset == expected_start and nbytes >= 4096 and offset + nbytes == w.size
                    expected_start = w.size
        sha = w.close()
        results[mode] = (open(tmp_path / f"{mode}.tar", "rb").read(), sha)
        if mode == "durable":
            assert len(started) >= 3
        if mode == "cache":
            assert started == []  # a staging cache is never pushed to the disk
    assert results["durable"] == results["cache"] == results["none"]


def test_writeback_starter_runs_here():
    """On Linux the real ``sync_file_range`` is found and accepts a range (a no-op elsewhere)."""
    import sys
    if not sys.platform.startswith("linux"):
        assert tarfiles._start_writeback is None
        return
    assert tarfiles._start_writeback is not None
    import tempfile
    with tempfile.TemporaryFile() as f:
        f.write(b"x" * 10000)
        f.flush()
        tarfiles._start_writeback(f.fileno(), 0, 10000)
