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
