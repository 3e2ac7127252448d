"""Dataset readers: round trips of small files written here, layout detection, clear errors."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from cot_stereo_ros.datasets.torch_datasets import FolderStereoDataset
from cot_stereo_ros.datasets.readers import (
    DatasetError,
    detect_layout,
    open_folder,
    read_kitti_disparity,
    read_pfm,
    save_aloe_folder,
    save_motorcycle_folder,
    save_synthetic_folder,
    write_image,
    write_kitti_disparity,
    write_pfm,
)
from cot_stereo_ros.synthetic.scenes import render_pair

H, W = 12, 20


def _img(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (H, W, 3), dtype=np.uint8)


def _disp(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(0.5, 60, (H, W)).astype(np.float32)


def test_pfm_round_trip_grey_and_colour(tmp_path):
    d = _disp(1)
    d[0, 0] = np.inf
    write_pfm(tmp_path / "a.pfm", d)
    back = read_pfm(tmp_path / "a.pfm")
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, d)
    c = np.random.default_rng(2).random((H, W, 3)).astype(np.float32)
    write_pfm(tmp_path / "c.pfm", c)
    np.testing.assert_array_equal(read_pfm(tmp_path / "c.pfm"), c)
    # big-endian files (positive scale) as some tools write them
    raw = b"Pf\n3 2\n1.0\n" + np.arange(6, dtype=">f4").tobytes()
    (tmp_path / "be.pfm").write_bytes(raw)
    np.testing.assert_array_equal(read_pfm(tmp_path / "be.pfm"), [[3, 4, 5], [0, 1, 2]])  # bottom-up rows
    (tmp_path / "bad.pfm").write_bytes(b"P6\n1 1\n255\n\x00")
    with pytest.raises(DatasetError, match="not a PFM"):
        read_pfm(tmp_path / "bad.pfm")
    (tmp_path / "short.pfm").write_bytes(b"Pf\n4 4\n-1.0\n" + b"\x00" * 8)
    with pytest.raises(DatasetError, match="truncated"):
        read_pfm(tmp_path / "short.pfm")


def test_kitti_disparity_png_round_trip(tmp_path):
    d = np.round(_disp(3) * 256) / 256
    valid = np.ones_like(d, bool)
    valid[2:4, 5:9] = False
    write_kitti_disparity(tmp_path / "d.png", d, valid)
    back, v = read_kitti_disparity(tmp_path / "d.png")
    np.testing.assert_array_equal(v, valid)
    np.testing.assert_allclose(back[valid], d[valid], atol=1e-6)
    assert (back[~valid] == 0).all()


@pytest.mark.parametrize("layout", ["kitti2015", "kitti2012"])
def test_kitti_layouts(tmp_path, layout):
    root = tmp_path / "kitti"
    names = (("image_2", "image_3", "disp_occ_0", "disp_noc_0") if layout == "kitti2015"
             else ("colored_0", "colored_1", "disp_occ", "disp_noc"))
    base = root / "training"
    for i in range(2):
        n = f"{i:06d}_10.png"
        write_image(base / names[0] / n, _img(i))
        write_image(base / names[1] / n, _img(10 + i))
        write_image(base / names[0] / f"{i:06d}_11.png", _img(20 + i))  # second frame: not a pair
        d = np.round(_disp(i) * 256) / 256
        occ_valid = np.ones((H, W), bool)
        occ_valid[0] = False
        noc_valid = occ_valid.copy()
        noc_valid[:, :3] = False  # "occluded": in disp_occ, not in disp_noc
        write_kitti_disparity(base / names[2] / n, d, occ_valid)
        write_kitti_disparity(base / names[3] / n, d, noc_valid)
    assert detect_layout(root) == layout
    r = open_folder(root)
    assert len(r) == 2 and r.names == ["000000_10", "000001_10"]
    p = r[1]
    np.testing.assert_array_equal(p.left, _img(1))
    np.testing.assert_array_equal(p.right, _img(11))
    assert p.valid[0].sum() == 0 and p.valid[1:].all()
    np.testing.assert_array_equal(p.occ, p.valid & ~np.pad(np.ones((H - 1, W - 3), bool), ((1, 0), (3, 0))))
    np.testing.assert_allclose(p.disp[p.valid], (np.round(_disp(1) * 256) / 256)[p.valid], atol=1e-6)


def test_kitti_grey_2012_and_testing_split_without_truth(tmp_path):
    for side in ("image_0", "image_1"):
        grey = np.random.default_rng(5).integers(0, 256, (H, W), dtype=np.uint8)
        write_image(tmp_path / side / "000003_10.png", grey)
    r = open_folder(tmp_path)
    assert r.layout == "kitti2012" and not r.has_ground_truth
    p = r[0]
    assert p.left.shape == (H, W, 3) and p.disp is None and (p.left[..., 0] == p.left[..., 2]).all()


def test_middlebury_layouts(tmp_path):
    # MiddEval3 / 2014: im0, im1, disp0GT.pfm (inf = invalid), mask0nocc.png
    s = tmp_path / "mb" / "Scene1"
    write_image(s / "im0.png", _img(1))
    write_image(s / "im1.png", _img(2))
    d = _disp(3)
    d[1, 1] = np.inf
    write_pfm(s / "disp0GT.pfm", d)
    mask = np.full((H, W), 255, np.uint8)
    mask[:, :2] = 128
    mask[5, 5] = 0
    write_image(s / "mask0nocc.png", mask)
    # 2005/2006 third size: disp1.png stores 3 * d
    o = tmp_path / "mb" / "Art"
    write_image(o / "view1.png", np.zeros((370, 463, 3), np.uint8))
    write_image(o / "view5.png", np.zeros((370, 463, 3), np.uint8))
    dd = np.zeros((370, 463), np.uint8)
    dd[10, 10] = 90
    write_image(o / "disp1.png", dd)
    # 2003 quarter size: disp2.png stores 4 * d
    t = tmp_path / "mb" / "teddy"
    write_image(t / "im2.png", np.zeros((375, 450, 3), np.uint8))
    write_image(t / "im6.png", np.zeros((375, 450, 3), np.uint8))
    dt = np.zeros((375, 450), np.uint8)
    dt[3, 4] = 200
    write_image(t / "disp2.png", dt)
    root = tmp_path / "mb"
    assert detect_layout(root) == "middlebury"
    r = open_folder(root)
    assert r.names == ["Art", "Scene1", "teddy"]
    art, scene, teddy = r[0], r[1], r[2]
    assert art.disp[10, 10] == pytest.approx(30.0) and not art.valid[0, 0] and art.valid[10, 10]
    assert teddy.disp[3, 4] == pytest.approx(50.0)
    assert not scene.valid[1, 1] and not scene.valid[5, 5] and scene.valid[2, 3]
    np.testing.assert_array_equal(scene.disp[scene.valid], d[scene.valid])
    assert scene.occ[:, :2].all() and not scene.occ[:, 2:].any()
    assert open_folder(s).names == ["Scene1"]  # a single scene folder works too
    nested = tmp_path / "MiddEval3"
    (nested / "trainingQ").mkdir(parents=True)
    s.rename(nested / "trainingQ" / "Scene1")
    assert detect_layout(nested) == "middlebury"
    assert open_folder(nested).names == ["trainingQ/Scene1"]


def test_sceneflow_layout(tmp_path):
    for seq in ("A/0000", "B/0001"):
        for side, seed in (("left", 1), ("right", 2)):
            write_image(tmp_path / "frames_cleanpass" / "TRAIN" / seq / side / "0006.png", _img(seed))
        write_pfm(tmp_path / "disparity" / "TRAIN" / seq / "left" / "0006.pfm", _disp(4))
    assert detect_layout(tmp_path) == "sceneflow"
    r = open_folder(tmp_path)
    assert r.names == ["TRAIN/A/0000/0006.png", "TRAIN/B/0001/0006.png"]
    p = r[0]
    np.testing.assert_array_equal(p.disp, _disp(4))
    assert p.valid.all() and p.occ is None


def test_synthetic_folder_round_trip_and_dataset(tmp_path):
    samples = [render_pair(s, {"render_scale": 0.1}) for s in (1, 2)]
    save_synthetic_folder(samples, tmp_path / "syn")
    r = open_folder(tmp_path / "syn")
    assert r.layout == "synthetic" and len(r) == 2
    assert r.meta["rig"]["width"] == samples[0].rig.width
    p = r[1]
    np.testing.assert_array_equal(p.left, samples[1].left)
    np.testing.assert_array_equal(p.right, samples[1].right)
    np.testing.assert_array_equal(p.disp, samples[1].disp_left)
    np.testing.assert_array_equal(p.occ, samples[1].occ_left)
    np.testing.assert_array_equal(read_pfm(tmp_path / "syn" / "disp_right" / "000001.pfm"), samples[1].disp_right)
    ds = FolderStereoDataset(tmp_path / "syn")
    x = ds[0]
    assert set(x) == {"left", "right", "disp", "valid", "occ"}
    assert x["left"].shape == (3, *samples[0].disp_left.shape) and x["occ"].dtype == torch.bool
    torch.testing.assert_close(x["disp"][0], torch.from_numpy(samples[0].disp_left))


def test_bad_folders_are_clear_errors(tmp_path):
    with pytest.raises(DatasetError, match="no such directory"):
        open_folder(tmp_path / "missing")
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "readme.txt").write_text("hello")
    with pytest.raises(DatasetError, match="no known stereo dataset layout"):
        detect_layout(tmp_path / "junk")
    with pytest.raises(DatasetError, match="unknown dataset layout"):
        open_folder(tmp_path / "junk", layout="eth3d")
    (tmp_path / "k" / "image_2").mkdir(parents=True)
    (tmp_path / "k" / "image_3").mkdir()
    with pytest.raises(DatasetError, match="no stereo pairs"):
        open_folder(tmp_path / "k")
    assert issubclass(DatasetError, ValueError)


def test_a_pair_of_two_sizes_names_both_files_within_the_folder(tmp_path):
    for side, h in (("left", 24), ("right", 20)):
        (tmp_path / "p" / side).mkdir(parents=True)
        cv2.imwrite(str(tmp_path / "p" / side / "0.png"), np.zeros((h, 32, 3), np.uint8))
    reader = open_folder(tmp_path / "p")
    with pytest.raises(DatasetError, match=r"^left/0.png is 32x24 but right/0.png is 32x20$"):
        reader.images(0)


def test_real_motorcycle_pair_reads_as_middlebury(tmp_path):
    from cot_stereo_ros.baselines import sgbm_disparity
    from cot_stereo_ros.metrics import disparity_metrics

    root = save_motorcycle_folder(tmp_path / "mb")
    r = open_folder(root)
    assert r.layout == "middlebury" and r.names == ["Motorcycle"]
    p = r[0]
    assert p.left.shape == (500, 741, 3) and 0.8 < p.valid.mean() < 1.0  # inf = unknown
    assert 5 < p.disp[p.valid].min() and p.disp[p.valid].max() < 100
    m = disparity_metrics(sgbm_disparity(p.left, p.right, num_disp=96), p.disp, p.valid)
    assert m["bad3_all"] < 30  # the truth lines up with the photographs


def test_opencv_aloe_sample_is_written_at_half_size_with_its_unknowns(tmp_path):
    rng = np.random.default_rng(0)
    src = tmp_path / "data"
    src.mkdir()
    left = rng.integers(0, 255, (40, 61, 3), np.uint8)
    cv2.imwrite(str(src / "aloeL.jpg"), left)
    cv2.imwrite(str(src / "aloeR.jpg"), np.roll(left, -6, axis=1))
    truth = np.full((40, 61), 6, np.uint8)
    truth[:10, :10] = 0  # unknown
    with pytest.raises(DatasetError, match="no aloeGT.png"):
        save_aloe_folder(src, tmp_path / "out")
    cv2.imwrite(str(src / "aloeGT.png"), truth)
    r = open_folder(save_aloe_folder(src, tmp_path / "out"))
    assert r.layout == "middlebury" and r.names == ["Aloe"]
    p = r[0]
    assert p.left.shape == (20, 30, 3) and p.right.shape == (20, 30, 3)
    assert not p.valid[:5, :5].any() and p.valid[5:, 5:].all()
    assert np.all(p.disp[p.valid] == 3.0)  # full-size disparities halved
