import os

import pytest

from datasets import storage


def test_roundtrip_ranges_listing_and_missing(bucket, tmp_path):
    url = storage.join(bucket, "ds", "a.bin")
    data = os.urandom(3 << 20) + b"end"
    storage.write_atomic(url, data)
    assert storage.exists(url) and storage.size(url) == len(data)
    assert storage.read_bytes(url) == data
    assert storage.read_range(url, 12345, 1000) == data[12345:13345]
    with storage.open_read(url, chunk=1 << 20, ahead=2) as f:
        assert f.read(10) == data[:10]
        assert f.read() == data[10:]
    local = tmp_path / "b.bin"
    local.write_bytes(data[:5000])
    storage.upload_atomic(str(local), storage.join(bucket, "ds", "sub", "b.bin"))
    assert storage.listdir(storage.join(bucket, "ds")) == ["a.bin", "sub"]
    assert storage.listdir(storage.join(bucket, "nothing")) == []
    with pytest.raises(FileNotFoundError, match="nope.bin"):
        storage.read_bytes(storage.join(bucket, "ds", "nope.bin"))
    storage.remove(url)
    assert not storage.exists(url)


def test_local_paths_unchanged(tmp_path):
    p = str(tmp_path / "x.bin")
    storage.write_atomic(p, b"abc")
    assert open(p, "rb").read() == b"abc" and storage.read_range(p, 1, 1) == b"b"
    assert not storage.is_url(p) and storage.is_url("s3://b/k") and storage.join("s3://b/", "k") == "s3://b/k"


def test_mixture_terms_take_urls():
    from datasets.loader import parse_mixture

    entries = parse_mixture("1000 @ blendedmvs + 5 @ s3://b/other/mpsd")
    assert [(e.folder("s3://b/shards"), e.count) for e in entries] == [("s3://b/shards/blendedmvs", 1000),
                                                                       ("s3://b/other/mpsd", 5)]


def test_coalesce_merges_ranges_within_the_gap_and_up_to_the_length():
    ranges = [(5000, 100), (0, 1000), (1000, 500), (1600, 10), (9000, 50), (1200, 100)]
    assert storage.coalesce(ranges, max_gap=0) == [(0, 1500, [1, 2, 5]), (1600, 10, [3]), (5000, 100, [0]),
                                                   (9000, 50, [4])]
    assert storage.coalesce(ranges, max_gap=100) == [(0, 1610, [1, 2, 5, 3]), (5000, 100, [0]), (9000, 50, [4])]
    assert storage.coalesce(ranges, max_gap=10_000) == [(0, 9050, [1, 2, 5, 3, 0, 4])]
    assert storage.coalesce(ranges, max_gap=10_000, max_length=5100) == [(0, 5100, [1, 2, 5, 3, 0]), (9000, 50, [4])]


def test_submit_ranges_gives_the_bytes_of_each_range_with_fewer_gets(bucket, monkeypatch):
    a, b = storage.join(bucket, "r", "a.bin"), storage.join(bucket, "r", "b.bin")
    data = {a: os.urandom(1 << 20), b: os.urandom(300_000)}
    for url, d in data.items():
        storage.write_atomic(url, d)
    wanted = [(a, 5000, 100), (b, 10, 20), (a, 0, 1000), (a, 1000, 500), (a, 900_000, 1000), (a, 1200, 100),
              (b, 299_990, 10), (a, (1 << 20) - 10, 50)]  # overlapping, touching, far apart, past the end
    calls = []
    read_range = storage.read_range
    monkeypatch.setattr(storage, "read_range", lambda *x: calls.append(x) or read_range(*x))
    for gap, n_gets in ((0, 6), (8192, 5), (1 << 20, 2)):
        calls.clear()
        got = storage.submit_ranges(wanted, max_gap=gap).result()
        assert got == [data[u][o:o + n] for u, o, n in wanted]
        assert len(calls) == n_gets, (gap, calls)
    with pytest.raises(FileNotFoundError, match="r/missing.bin"):
        storage.submit_ranges([(storage.join(bucket, "r", "missing.bin"), 0, 10)]).result()


def test_submit_ranges_reads_local_files_in_place(tmp_path):
    p = tmp_path / "x.bin"
    p.write_bytes(bytes(range(256)) * 4)
    assert storage.submit_ranges([(str(p), 10, 3), (str(p), 1020, 10)]).result() == [bytes([10, 11, 12]),
                                                                                    bytes(range(252, 256))]


def test_read_ahead_stops_when_the_stream_is_closed(bucket, monkeypatch):
    import threading
    import time

    url = storage.join(bucket, "ra", "big.bin")
    data = os.urandom(4 << 20)
    storage.write_atomic(url, data)
    calls = []
    read_range = storage.read_range
    monkeypatch.setattr(storage, "read_range", lambda *x: calls.append(x) or read_range(*x))
    f = storage.open_read(url, chunk=64 << 10, ahead=3)
    assert f.read(1000) == data[:1000]
    f.close()
    deadline = time.time() + 10
    while any(t.name.startswith("readahead") for t in threading.enumerate()) and time.time() < deadline:
        time.sleep(0.05)
    assert not any(t.name.startswith("readahead") for t in threading.enumerate())
    issued = len(calls)
    assert issued <= 1 + 3 + 1  # the first chunk, the ones in flight, at most one queued behind them
    time.sleep(0.3)
    assert len(calls) == issued  # nothing more is requested once closed
