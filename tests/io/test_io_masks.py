"""io.masks: where a photo's mask is, how it is read (white, RGBA alpha), resized and dilated."""

from __future__ import annotations

import cv2
import numpy as np

from mvs_pipeline.io.masks import dilate_mask, find_mask, load_folder_mask, read_mask, resize_mask, write_mask


def test_colmap_name_first_then_the_stem_with_any_extension(tmp_path):
    (tmp_path / "sub").mkdir()
    cv2.imwrite(str(tmp_path / "a.jpg.png"), np.full((4, 4), 255, np.uint8))
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((4, 4), np.uint8))
    cv2.imwrite(str(tmp_path / "b.JPG"), np.full((4, 4), 255, np.uint8))
    cv2.imwrite(str(tmp_path / "sub" / "c.bmp"), np.full((4, 4), 255, np.uint8))
    assert find_mask(tmp_path, "a.jpg").name == "a.jpg.png"  # COLMAP's convention wins
    assert find_mask(tmp_path, "a.heic").name == "a.png"
    assert find_mask(tmp_path, "b.png").name == "b.JPG"
    assert find_mask(tmp_path, "sub/c.jpg") == tmp_path / "sub" / "c.bmp"
    assert find_mask(tmp_path, "d.jpg") is None


def test_non_zero_any_channel_or_the_alpha_of_a_cutout(tmp_path):
    rgb = np.zeros((3, 3, 3), np.uint8)
    rgb[0, 0, 2] = 1
    cv2.imwrite(str(tmp_path / "rgb.png"), rgb)
    assert read_mask(tmp_path / "rgb.png").sum() == 1
    rgba = np.full((3, 3, 4), 200, np.uint8)
    rgba[..., 3] = 0
    rgba[1, 1, 3] = 255
    cv2.imwrite(str(tmp_path / "cut.png"), rgba)
    assert read_mask(tmp_path / "cut.png").tolist() == [[False] * 3, [False, True, False], [False] * 3]
    (tmp_path / "bad.png").write_bytes(b"not a png")
    assert read_mask(tmp_path / "bad.png") is None


def test_write_resize_and_dilate(tmp_path):
    mask = np.zeros((40, 60), bool)
    mask[10:30, 20:40] = True
    write_mask(tmp_path / "m.png", mask)
    stored = cv2.imread(str(tmp_path / "m.png"), cv2.IMREAD_UNCHANGED)
    assert stored.dtype == np.uint8 and set(np.unique(stored)) == {0, 255}
    half = resize_mask(mask, (20, 30))
    assert half.sum() == 100 and half[5:15, 10:20].all()
    assert resize_mask(mask, (80, 120)).sum() == 4 * mask.sum()
    grown = dilate_mask(mask, 3)
    assert grown[7:33, 20:40].all() and grown[10:30, 17:43].all() and not grown[5, 20] and not grown[7, 17]
    assert load_folder_mask(tmp_path, "m.jpg", (20, 30)).sum() == 100
