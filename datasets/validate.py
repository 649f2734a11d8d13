"""``python -m datasets.validate shards/<dataset>``: check every byte of a converted dataset.

Checks: manifest schema; each shard's size and sha256 against the manifest; every sample decodes
(meta JSON, image, EXR depth, masks) and has the fields its meta promises; the meta schema; finite,
non-negative depth with 0 where the valid mask is false; a proper rotation in ``world_from_cam``
(orthonormal, det +1); positive focal lengths; image size equal to the depth and mask size; keys
legal for webdataset; the manifest's frame offsets point at the right samples. Prints one line per
problem (shard, key, what is wrong) and exits non-zero if there is any.
"""

from __future__ import annotations

import argparse
import os
import sys
import tarfile

import numpy as np
from tqdm import tqdm

from . import format as fmt
from . import manifest as mf
from . import tarfiles
from .geometry import rotation_error
from .reader import decode_fields, split_fields

META_REQUIRED = {
    "schema_version": int, "dataset": str, "scene": str, "scene_key": str, "frame": str, "frame_key": str,
    "split": str, "width": int, "height": int, "K": list, "world_from_cam": list, "camera_model": str,
    "has_depth": bool, "depth_kind": str, "depth_unit": str, "is_metric": bool, "is_synthetic": bool,
    "image_format": str, "masks": list, "source_files": list, "transforms": list, "converter_version": str,
}
MANIFEST_REQUIRED = ("schema_version", "dataset", "license", "is_metric", "converter_version", "shards",
                     "scenes", "failures", "covisibility")


def check_meta(meta: dict) -> list[str]:
    problems = []
    for k, typ in META_REQUIRED.items():
        if k not in meta:
            problems.append(f"meta.json lacks {k!r}")
        elif not isinstance(meta[k], typ) or (typ is int and isinstance(meta[k], bool)):
            problems.append(f"meta.json {k!r} should be {typ.__name__}, is {type(meta[k]).__name__}")
    if problems:
        return problems
    if meta["schema_version"] != fmt.SCHEMA_VERSION:
        problems.append(f"schema_version {meta['schema_version']} != {fmt.SCHEMA_VERSION}")
    if meta["depth_kind"] != fmt.DEPTH_KIND:
        problems.append(f"depth_kind {meta['depth_kind']!r} != {fmt.DEPTH_KIND!r}")
    if meta["depth_unit"] != ("m" if meta["is_metric"] else "arbitrary"):
        problems.append(f"depth_unit {meta['depth_unit']!r} disagrees with is_metric={meta['is_metric']}")
    T = np.asarray(meta["world_from_cam"], dtype=np.float64)
    K = np.asarray(meta["K"], dtype=np.float64)
    if T.shape != (4, 4) or K.shape != (3, 3):
        return problems + [f"world_from_cam {T.shape} / K {K.shape}: need 4x4 / 3x3"]
    if not (np.isfinite(T).all() and np.isfinite(K).all()):
        problems.append("non-finite world_from_cam or K")
    else:
        err, det = rotation_error(T[:3, :3])
        if err > 1e-4 or abs(det - 1) > 1e-4:
            problems.append(f"world_from_cam rotation not proper (orthonormality error {err:.1e}, det {det:+.4f})")
        if not np.allclose(T[3], [0, 0, 0, 1]):
            problems.append("world_from_cam last row is not 0 0 0 1")
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            problems.append(f"non-positive focal length fx={K[0, 0]} fy={K[1, 1]}")
    return problems


def check_sample(key: str, fields: dict[str, bytes], dataset: str) -> list[str]:
    problems = []
    stem = key.rsplit("/", 1)[-1]
    if not all(c.isalnum() or c in "_-" for c in stem) or stem.count("__") != 1:
        problems.append(f"key {key!r} is not <scene_key>__<frame_key> of [A-Za-z0-9_-]")
    try:
        frame = decode_fields(fields)
    except ValueError as exc:
        return problems + [str(exc)]
    meta = frame.meta
    problems += check_meta(meta)
    if problems:
        return problems
    if meta["dataset"] != dataset:
        problems.append(f"dataset {meta['dataset']!r} != manifest's {dataset!r}")
    if fmt.sample_key(meta["scene_key"], meta["frame_key"]) != stem:
        problems.append(f"key does not match meta scene_key/frame_key ({meta['scene_key']}/{meta['frame_key']})")
    H, W = frame.image.shape[:2]
    if (W, H) != (meta["width"], meta["height"]):
        problems.append(f"image is {W}x{H} but meta says {meta['width']}x{meta['height']}")
    if frame.depth is not None:
        d = frame.depth
        if d.shape != (H, W):
            problems.append(f"depth is {d.shape[1]}x{d.shape[0]} but image is {W}x{H}")
        elif not np.isfinite(d).all():
            problems.append(f"depth has {int((~np.isfinite(d)).sum())} non-finite values")
        elif (d < 0).any():
            problems.append(f"depth has {int((d < 0).sum())} negative values")
        elif frame.valid.shape != d.shape:
            problems.append(f"valid mask is {frame.valid.shape}, depth {d.shape}")
        elif (d[~frame.valid] != 0).any():
            problems.append("depth is non-zero where the valid mask is false")
        elif (d[frame.valid] <= 0).any():
            problems.append("valid mask is true where depth is 0")
    for name, m in frame.masks.items():
        if m.shape != (H, W):
            problems.append(f"mask {name!r} is {m.shape}, image ({H}, {W})")
    known = {fmt.META_FIELD, f"image.{meta['image_format']}", fmt.DEPTH_FIELD, fmt.VALID_FIELD} | \
        {fmt.mask_field(n) for n in meta["masks"]}
    for f in sorted(set(fields) - known):
        problems.append(f"unknown member field {f!r}")
    return problems


def validate(folder: str, progress: bool = True) -> list[str]:
    """All problems found in a converted dataset folder, as 'shard key: what' lines."""
    problems: list[str] = []
    try:
        manifest = mf.load(folder)
    except (OSError, ValueError) as exc:
        return [f"{folder}: manifest: {exc}"]
    for k in MANIFEST_REQUIRED:
        if k not in manifest:
            problems.append(f"{fmt.MANIFEST_NAME}: lacks {k!r}")
    if problems:
        return problems
    dataset = manifest["dataset"]
    by_key: dict[tuple[str, str], tuple[str, int, int, str]] = {}
    for scene, entry in manifest["scenes"].items():
        try:
            rows = mf.read_frame_rows(folder, entry)
        except (OSError, ValueError, KeyError) as exc:
            problems.append(f"{entry.get('frames_file', fmt.MANIFEST_NAME)}: scene {scene!r}: unreadable frame rows ({exc})")
            continue
        if entry["frame_count"] != len(rows):
            problems.append(f"{entry['frames_file']}: scene {scene!r} frame_count {entry['frame_count']} "
                            f"!= {len(rows)} rows")
        for name, key, shard, offset, length in rows:
            by_key[(shard, fmt.sample_key(entry["key"], key))] = (scene, name, offset, length)
    seen = set()
    total = sum(s["samples"] for s in manifest["shards"])
    bar = tqdm(total=total, desc=f"validate {dataset}", unit="frame", disable=not progress)
    for shard in manifest["shards"]:
        path = os.path.join(folder, shard["name"])
        if not os.path.exists(path):
            problems.append(f"{shard['name']}: missing shard file")
            continue
        if os.path.getsize(path) != shard["bytes"]:
            problems.append(f"{shard['name']}: size {os.path.getsize(path)} != manifest {shard['bytes']}")
        if tarfiles.file_sha256(path) != shard["sha256"]:
            problems.append(f"{shard['name']}: sha256 differs from the manifest")
        count = 0
        try:
            for key, members, start, end in _samples(path):
                count += 1
                bar.update(1)
                fields = split_fields(members)
                for p in check_sample(key, fields, dataset):
                    problems.append(f"{shard['name']} {key}: {p}")
                where = by_key.get((shard["name"], key))
                if where is None:
                    problems.append(f"{shard['name']} {key}: sample not listed in the manifest")
                elif (where[2], where[3]) != (start, end - start):
                    problems.append(f"{shard['name']} {key}: manifest offset {where[2]}+{where[3]} "
                                    f"but the sample is at {start}+{end - start}")
                seen.add((shard["name"], key))
        except (tarfile.TarError, OSError, ValueError) as exc:
            problems.append(f"{shard['name']}: unreadable tar after {count} samples: {exc}")
        if count != shard["samples"]:
            problems.append(f"{shard['name']}: {count} samples, manifest says {shard['samples']}")
    bar.close()
    for (shard, key) in sorted(set(by_key) - seen):
        problems.append(f"{shard} {key}: listed in the manifest but not found in the shard")
    return problems


def _samples(path: str):
    """(key, {member name: bytes}, start offset, end offset) of each sample in a shard, in order."""
    with tarfile.open(path, "r:") as tf:
        key, members, start, end = None, {}, 0, 0
        for m in tf:
            if not m.isfile():
                continue
            k = m.name.split(".", 1)[0]
            if k != key:
                if key is not None:
                    yield key, members, start, end
                key, members, start = k, {}, m.offset
            members[m.name] = tf.extractfile(m).read()
            end = m.offset_data + m.size + (-m.size) % tarfiles.BLOCK
        if key is not None:
            yield key, members, start, end


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m datasets.validate", description=__doc__.split("\n")[0])
    ap.add_argument("folders", nargs="+", help="converted dataset folders, e.g. shards/blendedmvs")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    bad = 0
    for folder in args.folders:
        problems = validate(folder, progress=not args.no_progress)
        for p in problems:
            print(p)
        bad += len(problems)
        m = None if problems and problems[0].startswith(folder) else mf.load(folder)
        frames = sum(e["frame_count"] for e in m["scenes"].values()) if m else 0
        print(f"{folder}: {'OK' if not problems else f'{len(problems)} problems'}"
              + (f" ({len(m['scenes'])} scenes, {frames} frames, {len(m['shards'])} shards)" if m else ""),
              file=sys.stderr if problems else sys.stdout)
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())

