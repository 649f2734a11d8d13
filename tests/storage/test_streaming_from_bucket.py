"""Both loaders reading from a real S3 server: the same samples as from local disk, ranks and workers
on disjoint shards, and the faults (404, truncated object, the server going away)."""

import contextlib
import os

import pytest
import torch

from datasets import storage
from datasets.loader.multiview import LoaderConfig, MultiViewDataset
from datasets.loader.streaming import StreamingMultiView, StreamSource
from datasets.reader import ShardDataset
from tests.datasets.loader.loader_data import make_dataset
from tests.s3server import S3Server

RES = [(56, 42), (42, 56)]


def upload_folder(local: str, url: str) -> None:
    for folder, _, names in os.walk(local):
        for n in names:
            path = os.path.join(folder, n)
            storage.upload_atomic(path, storage.join(url, os.path.relpath(path, local).replace(os.sep, "/")))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    folder, _ = make_dataset(str(tmp_path_factory.mktemp("st")), n_scenes=4, n_frames=6, shard_bytes=50_000)
    return folder


@pytest.fixture
def remote(dataset, bucket):
    url = bucket + "/ds"
    upload_folder(dataset, url)
    return url


def _config(**kw):
    return LoaderConfig(split=None, resolutions=RES, num_views=(2, 3), min_overlap=0.5, **kw)


def _batches(ds, workers=2):
    return list(torch.utils.data.DataLoader(ds, batch_size=None, num_workers=workers))


def _same(a, b):
    assert len(a) == len(b) and a
    for va, vb in zip(a, b):
        for x, y in zip(va, vb):
            assert x["frame"] == y["frame"] and x["scene"] == y["scene"]
            assert torch.equal(x["img"], y["img"]) and torch.equal(x["depth_z"], y["depth_z"])


def test_streaming_two_ranks_two_workers_equal_local_disjoint_shards(dataset, remote):
    shards = [s["name"] for s in ShardDataset(remote).manifest["shards"]]
    assert len(shards) >= 8
    read = []
    for rank in (0, 1):
        s3 = StreamingMultiView([StreamSource.from_folder(remote)], _config(), images_per_batch=6,
                                sets_per_visit=2, rank=rank, world_size=2)
        assert all(u.startswith("s3://") for u in s3.sources[0].urls)
        local = StreamingMultiView([StreamSource.from_folder(dataset)], _config(), images_per_batch=6,
                                   sets_per_visit=2, rank=rank, world_size=2)
        _same(_batches(s3), _batches(local))
        assert s3.stats["corrupt"] == 0
        read += [storage.basename(u) for w in (0, 1) for u in s3.worker_shards(0, w, 2, epoch=0)]
    assert sorted(read) == sorted(shards)  # each shard read by exactly one (rank, worker)


def test_random_access_from_bucket_equals_local(dataset, remote):
    cfg = LoaderConfig(split=None, resolutions=RES, num_views=(2, 2), min_overlap=0.5)
    a = MultiViewDataset([(remote, 8)], cfg)
    b = MultiViewDataset([(dataset, 8)], cfg)
    for i in range(4):
        va, vb = a[(i, 0, 2, 0)], b[(i, 0, 2, 0)]
        for x, y in zip(va, vb):
            assert x["frame"] == y["frame"] and torch.equal(x["img"], y["img"])


def test_a_missing_shard_is_skipped_and_counted(dataset, remote):
    name = ShardDataset(remote).manifest["shards"][0]["name"]
    storage.remove(storage.join(remote, name))  # a 404 for one shard
    ds = StreamingMultiView([StreamSource.from_folder(remote)], _config(), images_per_batch=6, sets_per_visit=2)
    batches = _batches(ds, workers=0)
    assert batches and ds.stats["corrupt"] == 1
    assert not any(f.startswith(name) for views in batches for v in views for f in v["frame"])


def test_a_truncated_object_is_caught_by_the_tar_reader(dataset, remote):
    name = ShardDataset(remote).manifest["shards"][1]["name"]
    data = storage.read_bytes(storage.join(remote, name))
    storage.write_atomic(storage.join(remote, name), data[: len(data) // 2 + 7])
    ds = StreamingMultiView([StreamSource.from_folder(remote)], _config(), images_per_batch=6, sets_per_visit=2)
    assert _batches(ds, workers=0) and ds.stats["corrupt"] == 1


@contextlib.contextmanager
def _server_to_lose(monkeypatch, retries: int):
    """A second S3 server of the test's own (the shared one stays up), with quick retries."""
    server = S3Server().start()
    try:
        for k, v in server.env().items():
            monkeypatch.setenv(k, v)
        monkeypatch.setenv("MAPSHARDS_STORAGE_RETRIES", str(retries))
        monkeypatch.setenv("MAPSHARDS_STORAGE_BACKOFF", "0.05")
        storage._clients.clear()
        yield server
    finally:
        server.stop()
        storage._clients.clear()


def test_server_gone_mid_stream_retries_then_fails_naming_the_url(dataset, tmp_path, monkeypatch):
    """A second server of our own, stopped after the first batch: the read retries, then raises."""
    with _server_to_lose(monkeypatch, retries=3) as server:
        monkeypatch.setenv("MAPSHARDS_READ_CHUNK", "4096")  # many small ranged GETs per shard
        monkeypatch.setenv("MAPSHARDS_READ_AHEAD", "1")
        url = server.make_bucket("gone") + "/ds"
        upload_folder(dataset, url)
        ds = StreamingMultiView([StreamSource.from_folder(url)], _config(), images_per_batch=6, sets_per_visit=2)
        it = iter(ds)
        next(it)
        server.stop()
        with pytest.raises(storage.StorageError, match=r"s3://gone/ds/.*\.tar.*after 3 attempts"):
            for _ in it:
                pass


def _batch_frames(views):
    return [list(zip(v["scene"], v["frame"])) for v in views]


def test_random_access_batches_prefetch_the_same_samples(dataset, remote, monkeypatch):
    """A DynamicBatchSampler batch read with the next items' GETs in flight equals the same batch from
    local files and the items one by one from the bucket."""
    from datasets.loader.multiview import DynamicBatchSampler

    cfg = LoaderConfig(split=None, resolutions=RES, num_views=(2, 3), min_overlap=0.5)
    s3, local = MultiViewDataset([(remote, 40)], cfg), MultiViewDataset([(dataset, 40)], cfg)
    monkeypatch.setenv("MAPSHARDS_PREFETCH_ITEMS", "3")
    for batch in list(DynamicBatchSampler(40, cfg, images_per_batch=12))[:3]:
        a, b = s3.__getitems__(batch), local.__getitems__(batch)
        assert _batch_frames(a) == _batch_frames(b)
        for va, vb in zip(a, b):
            assert torch.equal(va["img"], vb["img"]) and torch.equal(va["depth_z"], vb["depth_z"])
        one_by_one = [s3[i] for i in batch]
        assert [[(v["scene"], v["frame"]) for v in item] for item in one_by_one] == \
            [list(x) for x in zip(*_batch_frames(a))]


def test_random_access_prefetch_skips_a_missing_shard_as_item_by_item(dataset, remote, monkeypatch):
    from datasets.loader.multiview import DynamicBatchSampler

    name = ShardDataset(remote).manifest["shards"][0]["name"]
    storage.remove(storage.join(remote, name))
    cfg = LoaderConfig(split=None, resolutions=RES, num_views=(2, 2), min_overlap=0.5)
    batches = list(DynamicBatchSampler(40, cfg, images_per_batch=16))[:2]
    got = {}
    for ahead in ("0", "8"):
        monkeypatch.setenv("MAPSHARDS_PREFETCH_ITEMS", ahead)
        ds = MultiViewDataset([(remote, 40)], cfg)
        got[ahead] = ([_batch_frames(ds.__getitems__(b)) for b in batches], ds.stats["corrupt"])
    assert got["0"] == got["8"] and got["8"][1] > 0
    assert not any(f.startswith(name) for b in got["8"][0] for v in b for _, f in v)


def test_random_access_batch_fails_naming_the_url_when_the_server_is_gone(dataset, monkeypatch):
    from datasets.loader.multiview import DynamicBatchSampler

    with _server_to_lose(monkeypatch, retries=2) as server:
        url = server.make_bucket("gone-random") + "/ds"
        upload_folder(dataset, url)
        cfg = LoaderConfig(split=None, resolutions=RES, num_views=(2, 2), min_overlap=0.5)
        ds = MultiViewDataset([(url, 40)], cfg)
        batch = next(iter(DynamicBatchSampler(40, cfg, images_per_batch=8)))
        src = ds.sources[0]
        for scene in src.scenes:  # covisibility and frame rows in memory: only the frames' GETs are left
            src.scores(scene.name), src.shards.frame_rows(scene.name)
        server.stop()
        with pytest.raises(storage.StorageError, match=r"s3://gone-random/ds/.*\.tar: GET bytes .* after 2 attempts"):
            ds.__getitems__(batch)


def test_random_access_batches_read_ahead_of_the_decoding(dataset, remote, monkeypatch):
    """While a batch's first item decodes, the reads of the next MAPSHARDS_PREFETCH_ITEMS items are out."""
    from datasets.loader import multiview
    from datasets.loader.multiview import DynamicBatchSampler

    cfg = LoaderConfig(split=None, resolutions=RES, num_views=(2, 2), min_overlap=0.5)
    batch = next(iter(DynamicBatchSampler(40, cfg, images_per_batch=12)))
    assert len(batch) == 6
    build = multiview.build_views
    for ahead, expected in (("3", 4), ("0", 1)):
        monkeypatch.setenv("MAPSHARDS_PREFETCH_ITEMS", ahead)
        ds = MultiViewDataset([(remote, 40)], cfg)
        submitted, at_build = [], []
        submit = ds.sources[0].shards.submit_fields_many
        monkeypatch.setattr(ds.sources[0].shards, "submit_fields_many", lambda *a: submitted.append(a) or submit(*a))
        monkeypatch.setattr(multiview, "build_views", lambda *a, **k: at_build.append(len(submitted)) or build(*a, **k))
        ds.__getitems__(batch)
        assert at_build[0] == expected and len(submitted) == len(batch)
