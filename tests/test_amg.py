"""The automatic-mask-generator steps of segprep.masks.amg, on hand-made arrays.

Where the official packages are installed, each step is also compared with its official
counterpart (segment_anything.utils.amg, torchvision NMS) on random inputs; and the torch
backend of every step is checked against the numpy one.
"""

import numpy as np
import pytest

from segprep.masks import amg

try:
    import torch
    from segment_anything.utils import amg as official
    from torchvision.ops import batched_nms
except ImportError:  # the official comparisons need the `export` extra
    torch = official = batched_nms = None

needs_official = pytest.mark.skipif(official is None, reason="segment_anything / torch not installed")


# ------------------------------------------------------------------------------------ grids, crops

def test_point_grid_values():
    g = amg.build_point_grid(4)
    side = np.array([1 / 8, 3 / 8, 5 / 8, 7 / 8])
    assert g.shape == (16, 2)
    np.testing.assert_allclose(g[:4, 0], side)  # x varies fastest
    np.testing.assert_allclose(g[:4, 1], 1 / 8)
    np.testing.assert_allclose(g[::4, 1], side)
    assert [len(x) for x in amg.build_all_layer_point_grids(16, 2, 2)] == [256, 64, 16]


def test_crop_boxes_layers_and_overlap():
    boxes, layers = amg.generate_crop_boxes((900, 1600), 1, 512 / 1500)
    assert boxes[0] == [0, 0, 1600, 900] and layers == [0, 1, 1, 1, 1]
    overlap = int(512 / 1500 * 900)  # 307
    crop_w, crop_h = -(-(overlap + 1600) // 2), -(-(overlap + 900) // 2)
    assert boxes[1:] == [[0, 0, crop_w, crop_h], [0, crop_h - overlap, crop_w, 900],
                         [crop_w - overlap, 0, 1600, crop_h], [crop_w - overlap, crop_h - overlap, 1600, 900]]
    b = np.array(boxes[1:])
    assert (b[0, 2] - b[2, 0]) == overlap and (b[0, 3] - b[1, 1]) == overlap  # neighbours overlap
    boxes2, layers2 = amg.generate_crop_boxes((900, 1600), 2, 512 / 1500)
    assert len(boxes2) == 1 + 4 + 16 and layers2.count(2) == 16


@needs_official
@pytest.mark.parametrize("size", [(225, 400), (900, 1600), (1200, 700), (333, 333)])
def test_grids_and_crops_equal_official(size):
    for n_layers in (0, 1, 2):
        assert amg.generate_crop_boxes(size, n_layers, 512 / 1500) == official.generate_crop_boxes(size, n_layers, 512 / 1500)
    for mine, theirs in zip(amg.build_all_layer_point_grids(32, 2, 2), official.build_all_layer_point_grids(32, 2, 2)):
        np.testing.assert_array_equal(mine, theirs)


def test_prompts_carry_the_padding_point():
    coords, labels = amg.point_prompts(np.array([[10.25, 20.5], [0.0, 1023.0]]))
    assert coords.shape == (2, 2, 2) and coords.dtype == np.float32 and labels.dtype == np.float32
    np.testing.assert_array_equal(coords[:, 1], 0)
    np.testing.assert_array_equal(labels, [[1, -1], [1, -1]])
    # the graph adds 0.5 in float32: it must land on float32(x + 0.5) computed in float64
    x = np.random.default_rng(0).uniform(0, 1024, 1000)
    c, _ = amg.point_prompts(np.stack([x, x], 1))
    np.testing.assert_array_equal(c[:, 0, 0] + np.float32(0.5), np.float32(x + 0.5))


# ------------------------------------------------------------------------------ scores and boxes

def test_stability_score():
    logits = np.full((3, 4, 5), -5.0, np.float32)
    logits[0, :2, :] = 5.0  # 10 px > +1, 10 px > -1
    logits[1, :2, :] = 5.0
    logits[1, 2, :] = 0.5  # 5 more px > -1 but not > +1
    s = amg.stability_score(logits, 0.0, 1.0)
    assert s.dtype == np.float32
    np.testing.assert_allclose(s[:2], [1.0, 10 / 15])
    assert np.isnan(s[2])  # empty: 0 / 0, filtered by any threshold


def test_boxes_inclusive_and_empty():
    m = np.zeros((3, 6, 8), bool)
    m[0, 1:3, 2:5] = True
    m[1, 5, 7] = True
    np.testing.assert_array_equal(amg.masks_to_boxes(m), [[2, 1, 4, 2], [7, 5, 7, 5], [0, 0, 0, 0]])
    assert amg.masks_to_boxes(np.zeros((0, 6, 8), bool)).shape == (0, 4)


def test_threshold_in_box_is_stability_boxes_and_crops_of_the_whole_mask():
    """The numpy backend's one-pass threshold: the same stability, boxes and crops as stability_score,
    masks_to_boxes and cropping the image-size mask, on blobs, an image-wide mask, an empty one and one
    that is empty at t but not at t - offset."""
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:60, 0:90]
    centres, radii = rng.uniform(0, 90, (12, 2)), rng.uniform(2, 30, 12)
    logits = (radii[:, None, None] - np.hypot(xx - centres[:, 0, None, None], yy - centres[:, 1, None, None]) * 0.8
              + rng.normal(0, 0.5, (12, 60, 90))).astype(np.float32)
    logits[9] = 5.0  # the whole image
    logits[10] = -9.0  # empty
    logits[11] = -9.0
    logits[11, 20:23, 30:40] = -0.5  # > t - offset only: stability 0, empty mask
    stability, boxes, tight = amg.threshold_in_box(logits, 0.0, 1.0)
    assert stability.tobytes() == amg.stability_score(logits, 0.0, 1.0).tobytes()  # the empty mask's NaN too
    masks = logits > 0.0
    np.testing.assert_array_equal(boxes, amg.masks_to_boxes(masks))
    for k, (x0, y0, x1, y1) in enumerate(boxes):
        np.testing.assert_array_equal(tight[k], masks[k, y0:y1 + 1, x0:x1 + 1], err_msg=str(k))
    assert np.isnan(stability[10]) and stability[11] == 0.0 and tight[11].shape == (1, 1)


@pytest.mark.parametrize("area", [1, 5, 30, 400])
def test_small_regions_in_box_equal_the_image_size_clean_up(area):
    """Holes then islands on the box padded with background give what they give on the whole image: blobs
    with holes and islands, inside the image and on its edges, one filling almost all of a small image."""
    rng = np.random.default_rng(area)
    for trial in range(40):
        h, w = (12, 14) if trial == 39 else (40, 50)
        full = np.zeros((h, w), bool)
        x0, y0 = (1, 1) if trial == 39 else rng.integers(0, [w - 5, h - 5])
        x1, y1 = (w - 2, h - 2) if trial == 39 else np.minimum(rng.integers([x0 + 4, y0 + 4], [x0 + 30, y0 + 30]),
                                                               [w - 1, h - 1])
        full[y0:y1 + 1, x0:x1 + 1] = rng.random((y1 - y0 + 1, x1 - x0 + 1)) < 0.6
        full[y0, x0] = full[y1, x1] = True  # the box is the mask's box
        want, holes = amg.remove_small_regions(full, area, "holes")
        want, islands = amg.remove_small_regions(want, area, "islands")
        tight, box, changed = amg.remove_small_regions_in_box(full[y0:y1 + 1, x0:x1 + 1], (x0, y0, x1, y1),
                                                              (h, w), area)
        np.testing.assert_array_equal(box, amg.masks_to_boxes(want[None])[0], err_msg=str(trial))
        bx0, by0, bx1, by1 = box
        np.testing.assert_array_equal(tight, want[by0:by1 + 1, bx0:bx1 + 1], err_msg=str(trial))
        assert changed == (holes or islands)
    # every island small and two of the largest size: the one kept is OpenCV's first label, as at image size
    tight = np.zeros((2, 3), bool)
    tight[0, 2] = tight[1, 0] = True
    want, _ = amg.remove_small_regions(np.pad(tight, ((6, 12), (5, 12))), 100, "islands")
    kept, box, changed = amg.remove_small_regions_in_box(tight, (5, 6, 7, 7), (20, 20), 100)
    np.testing.assert_array_equal(box, amg.masks_to_boxes(want[None])[0])
    assert kept.tolist() == [[True]] and changed


def test_near_crop_edge():
    crop, orig = [100, 50, 300, 200], [0, 0, 300, 200]  # right and bottom crop edges are image edges
    boxes = np.array([[0, 0, 10, 10],  # at the crop's left/top: inner edges -> near
                      [50, 50, 100, 100],  # 30 px from every inner edge -> kept
                      [150, 100, 199, 149]])  # at the image's right/bottom edges -> kept
    np.testing.assert_array_equal(amg.is_box_near_crop_edge(boxes, crop, orig), [True, False, False])


def test_uncrop():
    crop = [10, 20, 14, 23]
    np.testing.assert_array_equal(amg.uncrop_boxes(np.array([[0, 0, 3, 2]]), crop), [[10, 20, 13, 22]])
    np.testing.assert_array_equal(amg.uncrop_points(np.array([[1.5, 2.0]]), crop), [[11.5, 22.0]])


# ------------------------------------------------------------------------------------------- NMS

def test_nms_hand_case():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 10, 10], [20, 20, 30, 30], [0, 0, 10, 10], [5, 5, 5, 5]])
    scores = np.array([0.5, 0.9, 0.8, 0.5, 0.1], np.float32)
    # 1 (0.9) suppresses 0 and 3 (IoU 0.81); 2 is elsewhere; the zero-area box 4 has IoU 0/0 with itself: kept
    np.testing.assert_array_equal(amg.nms(boxes, scores, 0.7), [1, 2, 4])
    np.testing.assert_array_equal(amg.nms(boxes, scores, 0.85), [1, 2, 0, 4])  # 0 and 3 tie: input order, 3 goes
    iou = amg.box_iou_matrix(boxes[:2])
    np.testing.assert_allclose(iou[0, 1], 81 / 100)


@needs_official
def test_nms_equals_torchvision_with_ties():
    rng = np.random.default_rng(0)
    for n, ties in [(50, False), (300, True), (1500, True)]:  # > 1000 boxes: torchvision's other code path
        xy = rng.integers(0, 200, (n, 2))
        boxes = np.concatenate([xy, xy + rng.integers(0, 60, (n, 2))], 1)
        scores = (rng.integers(0, 4, n) / 4 if ties else rng.random(n)).astype(np.float32)
        want = batched_nms(torch.as_tensor(boxes).float(), torch.as_tensor(scores), torch.zeros(n), 0.7).numpy()
        got = amg.nms(boxes, scores, 0.7)
        assert set(got) == set(want)  # the same survivors; order: by score, ties by input order
        assert np.all(np.diff(scores[got]) <= 0)


# --------------------------------------------------------------------------- upsampling and regions

@needs_official
@pytest.mark.parametrize("crop_size", [(225, 400), (900, 1600), (400, 225), (1024, 1024)])
def test_upsample_matches_postprocess_masks(crop_size):
    from segment_anything.utils.transforms import ResizeLongestSide

    rng = np.random.default_rng(1)
    low = (rng.normal(size=(3, 256, 256)) * 4).astype(np.float32)
    input_size = ResizeLongestSide.get_preprocess_shape(*crop_size, 1024)
    t = torch.from_numpy(low)[:, None]
    ref = torch.nn.functional.interpolate(t, (1024, 1024), mode="bilinear", align_corners=False)
    ref = torch.nn.functional.interpolate(ref[..., : input_size[0], : input_size[1]], crop_size, mode="bilinear",
                                          align_corners=False)[:, 0].numpy()
    got = amg.upsample_logits(low, input_size, crop_size)
    assert got.shape == (3, *crop_size)
    assert np.abs(got - ref).max() < 2e-3  # cv2 rounds source positions differently when shrinking
    assert ((got > 0) != (ref > 0)).mean() < 1e-4
    np.testing.assert_array_equal(amg.upsample_logits(torch.from_numpy(low), input_size, crop_size).numpy(), ref)


def test_small_regions():
    m = np.zeros((20, 20), bool)
    m[2:12, 2:12] = True
    m[5, 5] = False  # a 1-px hole
    m[15:17, 15:17] = True  # a 4-px island
    filled, changed = amg.remove_small_regions(m, 5, "holes")
    assert changed and filled[5, 5] and filled[15:17, 15:17].all()
    cleaned, changed = amg.remove_small_regions(filled, 5, "islands")
    assert changed and not cleaned[15:17, 15:17].any() and cleaned[2:12, 2:12].all()
    same, changed = amg.remove_small_regions(cleaned, 5, "islands")
    assert not changed and same is cleaned
    tiny = np.zeros((10, 10), bool)
    tiny[0, 0] = True
    tiny[5:7, 5:7] = True
    kept, changed = amg.remove_small_regions(tiny, 100, "islands")  # all small: keep the largest
    assert changed and kept.sum() == 4 and kept[5:7, 5:7].all()


@needs_official
def test_small_regions_equal_official():
    rng = np.random.default_rng(2)
    for _ in range(20):
        m = rng.random((40, 50)) < rng.uniform(0.2, 0.8)
        for mode in ("holes", "islands"):
            mine, c1 = amg.remove_small_regions(m, 6, mode)
            theirs, c2 = official.remove_small_regions(m, 6, mode)
            assert c1 == c2 and np.array_equal(mine, theirs)


@needs_official
def test_torch_backend_equals_numpy():
    rng = np.random.default_rng(3)
    logits = (rng.normal(size=(5, 60, 80)) * 3).astype(np.float32)
    t = torch.from_numpy(logits)
    np.testing.assert_array_equal(amg.stability_score(t, 0.0, 1.0).numpy(), amg.stability_score(logits, 0.0, 1.0))
    masks = logits > 2
    masks[4] = False
    np.testing.assert_array_equal(amg.masks_to_boxes(torch.from_numpy(masks)).numpy(), amg.masks_to_boxes(masks))
    np.testing.assert_array_equal(amg.masks_to_boxes(torch.from_numpy(masks)).numpy(),
                                  official.batched_mask_to_box(torch.from_numpy(masks)).numpy())
    boxes = amg.masks_to_boxes(masks)
    crop = [10, 5, 70, 60]
    np.testing.assert_array_equal(amg.is_box_near_crop_edge(torch.from_numpy(boxes), crop, [0, 0, 80, 60]).numpy(),
                                  official.is_box_near_crop_edge(torch.from_numpy(boxes), crop, [0, 0, 80, 60]).numpy())
    scores = rng.random(5).astype(np.float32)
    np.testing.assert_array_equal(amg.nms(torch.from_numpy(boxes), torch.from_numpy(scores), 0.5).numpy(),
                                  amg.nms(boxes, scores, 0.5))


# -------------------------------------------------------------------------------------- painting

def test_paint_smallest_wins_and_ids_in_paint_order():
    big = np.ones((4, 6), bool)
    small = np.zeros((4, 6), bool)
    small[1:3, 1:3] = True
    masks = [small, big]  # generator order: small first
    area = np.array([m.sum() for m in masks])
    order = amg.paint_order(area)
    np.testing.assert_array_equal(order, [1, 0])  # big painted first
    boxes = amg.masks_to_boxes(np.stack(masks))
    seg = amg.paint_segments((4, 6), [masks[i][boxes[i, 1]:boxes[i, 3] + 1, boxes[i, 0]:boxes[i, 2] + 1] for i in order],
                             boxes[order])
    assert seg.dtype == np.uint16
    assert (seg[1:3, 1:3] == 2).all() and seg[0, 0] == 1  # id 1 = big (painted first), 2 = small on top
    np.testing.assert_array_equal(amg.paint_order([5, 7, 5]), [1, 0, 2])  # ties keep generator order


def test_paint_more_than_255_segments():
    k = 700
    masks = [np.ones((1, 1), bool)] * k
    boxes = np.array([[i % 100, i // 100, i % 100, i // 100] for i in range(k)])
    seg = amg.paint_segments((7, 100), masks, boxes)
    assert seg.dtype == np.uint16 and seg.max() == k and len(np.unique(seg)) == k
