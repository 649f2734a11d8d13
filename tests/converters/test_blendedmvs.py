import os

import numpy as np
import pytest

from converters.blendedmvs import BlendedMVSConverter, parse_cam_txt
from fakes import blendedmvs as fake

from .harness import ConverterTestCase, convert


class TestBlendedMVS(ConverterTestCase):
    converter_class = BlendedMVSConverter

    def write_fake_raw(self, root):
        return fake.write(root, n_scenes=3, n_frames=3)

    def test_pfm_rows_flipped(self, converted):
        # Row 0 of the stored depth is the top of the image: the PFM's last row. An unflipped
        # reader gives the bottom row here, which the fake makes different (floor vs wall).
        st = next(iter(converted["truth"].scenes.values()))
        f = converted["ds"].read_frame(st.name, st.frames[0].name)
        np.testing.assert_allclose(f.depth[0, 10:], st.frames[0].depth[0, 10:], rtol=1e-6)
        assert not np.allclose(f.depth[0, 10:], st.frames[0].depth[-1, 10:], rtol=1e-2)

    def test_masked_images_and_pair_file_ignored(self, converted):
        for scene in converted["ds"].scenes():
            assert all("masked" not in n and "pair" not in n for n in scene.frame_names)

    def test_jpeg_passed_through_untouched(self, converted):
        st = next(iter(converted["truth"].scenes.values()))
        raw = open(os.path.join(converted["raw"], st.name, "blended_images", "00000001.jpg"), "rb").read()
        fields = converted["ds"].read_fields(st.name, "00000001")
        assert fields["image.jpg"] == raw

    def test_val_split_rule(self, converted):
        ds = converted["ds"]
        assert ds.scene("000000000000000000000014").split == "val"
        assert ds.scene("5a2a95f032a1c655cfe3de62").split == "train"


def test_cam_txt_errors_are_named():
    with pytest.raises(ValueError, match="extrinsic"):
        parse_cam_txt("intrinsic\n1 0 0\n0 1 0\n0 0 1\n")
    with pytest.raises(ValueError, match="4 rows"):
        parse_cam_txt("extrinsic\n1 0 0\n\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n")


def _damaged(s, victim):
    assert s.failed == 0 and s.exit_code == 1 and s.converted == 2
    assert [(f["scene"], f["kind"]) for f in s.failures] == [(victim, "damaged")]
    return s.failures[0]


def test_missing_depth_file_drops_only_that_frame(tmp_path):
    truth = fake.write(str(tmp_path / "raw"), n_scenes=2, n_frames=3)
    victim = sorted(truth.scenes)[0]
    os.remove(tmp_path / "raw" / victim / "rendered_depth_maps" / "00000001.pfm")
    s = convert(BlendedMVSConverter, str(tmp_path / "raw"), str(tmp_path / "out"))
    f = _damaged(s, victim)
    assert f["frame"] == "00000001" and f["file"] == f"{victim}/rendered_depth_maps/00000001.pfm"
    assert "missing" in f["error"]
    assert s.frames == 5


def test_corrupt_jpeg_in_the_middle_drops_only_that_frame(tmp_path):
    truth = fake.write(str(tmp_path / "raw"), n_scenes=2, n_frames=3)
    victim = sorted(truth.scenes)[1]
    path = tmp_path / "raw" / victim / "blended_images" / "00000001.jpg"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) * 2 // 3])
    s = convert(BlendedMVSConverter, str(tmp_path / "raw"), str(tmp_path / "out"))
    f = _damaged(s, victim)
    assert f["frame"] == "00000001" and f["file"].endswith("blended_images/00000001.jpg") and "truncated" in f["error"]
    from datasets.reader import ShardDataset
    assert ShardDataset(str(tmp_path / "out" / "blendedmvs")).scene(victim).frame_names == ["00000000", "00000002"]


def test_depth_size_mismatch_is_named(tmp_path):
    truth = fake.write(str(tmp_path / "raw"), n_scenes=2, n_frames=2)
    victim = sorted(truth.scenes)[1]
    from datasets import io
    io.write_pfm(tmp_path / "raw" / victim / "rendered_depth_maps" / "00000000.pfm", np.ones((10, 10), np.float32))
    s = convert(BlendedMVSConverter, str(tmp_path / "raw"), str(tmp_path / "out"))
    assert "10x10" in _damaged(s, victim)["error"]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_depth_drops_the_frame_naming_its_pfm(tmp_path, bad):
    truth = fake.write(str(tmp_path / "raw"), n_scenes=2, n_frames=2)
    victim = sorted(truth.scenes)[0]
    d = truth.scenes[victim].frames[0].depth.copy()
    d[5, 5] = d[7, 1] = bad
    from datasets import io
    io.write_pfm(tmp_path / "raw" / victim / "rendered_depth_maps" / "00000000.pfm", d)
    s = convert(BlendedMVSConverter, str(tmp_path / "raw"), str(tmp_path / "out"))
    f = _damaged(s, victim)
    assert f["file"] == f"{victim}/rendered_depth_maps/00000000.pfm"
    assert "2 non-finite depth values" in f["error"]


def test_negative_and_minus_zero_depth_are_stored_as_invalid_plus_zero(tmp_path):
    truth = fake.write(str(tmp_path / "raw"), n_scenes=1, n_frames=2)
    scene = sorted(truth.scenes)[0]
    d = truth.scenes[scene].frames[0].depth.copy()
    d[3, :10], d[4, :10] = -2.5, -0.0
    from datasets import io
    io.write_pfm(tmp_path / "raw" / scene / "rendered_depth_maps" / "00000000.pfm", d)
    s = convert(BlendedMVSConverter, str(tmp_path / "raw"), str(tmp_path / "out"))
    assert s.exit_code == 0 and not s.failures
    from datasets.reader import ShardDataset
    got = ShardDataset(str(tmp_path / "out" / "blendedmvs")).read_frame(scene, "00000000").depth
    assert not np.signbit(got[3:5, :10]).any() and (got[3:5, :10] == 0).all()
    keep = np.ones(d.shape, bool)
    keep[3:5, :10] = False
    np.testing.assert_array_equal(got[keep], d[keep])


def test_a_scene_left_without_frames_fails(tmp_path):
    truth = fake.write(str(tmp_path / "raw"), n_scenes=2, n_frames=2)
    victim = sorted(truth.scenes)[0]
    for n in ("00000000", "00000001"):
        os.remove(tmp_path / "raw" / victim / "rendered_depth_maps" / f"{n}.pfm")
    s = convert(BlendedMVSConverter, str(tmp_path / "raw"), str(tmp_path / "out"))
    assert s.failed == 1 and s.converted == 1 and s.exit_code == 1
    scene_failure = [f for f in s.failures if "frame" not in f]
    assert [f["scene"] for f in scene_failure] == [victim] and "0 valid frames" in scene_failure[0]["error"]


def test_summary_lists_scenes_that_lost_frames(tmp_path, capsys):
    truth = fake.write(str(tmp_path / "raw"), n_scenes=2, n_frames=3)
    victim = sorted(truth.scenes)[1]
    os.remove(tmp_path / "raw" / victim / "rendered_depth_maps" / "00000002.pfm")
    from converters.blendedmvs import main
    assert main(["--root", str(tmp_path / "raw"), "--out", str(tmp_path / "out"), "--no-progress"]) == 1
    out = capsys.readouterr().out
    assert "0 known holes (listed in the manifest), 1 damaged" in out
    assert f"  {victim}: 0 skipped (known holes), 1 damaged" in out


def test_validate_lists_scenes_that_lost_frames(tmp_path, capsys):
    truth = fake.write(str(tmp_path / "raw"), n_scenes=2, n_frames=3)
    victim = sorted(truth.scenes)[0]
    os.remove(tmp_path / "raw" / victim / "blended_images" / "00000001.jpg")
    convert(BlendedMVSConverter, str(tmp_path / "raw"), str(tmp_path / "out"))
    from datasets import validate
    capsys.readouterr()
    assert validate.main([str(tmp_path / "out" / "blendedmvs"), "--no-progress"]) == 0
    assert f"  {victim}: 0 frames skipped (known holes), 1 damaged" in capsys.readouterr().out


def test_command_line_exit_codes(tmp_path, capsys):
    fake.write(str(tmp_path / "raw"), n_scenes=2, n_frames=2)
    from converters.blendedmvs import main
    assert main(["--root", str(tmp_path / "raw"), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    assert "2 scenes converted" in capsys.readouterr().out
    assert main(["--root", str(tmp_path / "nope"), "--out", str(tmp_path / "out")]) == 2
    assert main(["--root", str(tmp_path / "raw"), "--out", str(tmp_path / "out"), "--scenes", "bogus"]) == 2
