"""segprep's SAM / HQ-SAM automatic masks (ONNX, onnxruntime) against the official generators
(PyTorch) on the same tiny random weights, the same synthetic street image and the same parameters.

Random weights give random masks, most of which span the image: NMS at 0.7 keeps about one of
them, and every mask of a crop touches an inner crop edge. So most cases turn NMS off (threshold
1.0, nothing has IoU > 1) to compare dozens of masks, one case keeps the default NMS, and the crop
case switches the crop-edge filter off in both generators alike. NMS and the edge filter are
compared with their official versions on their own in test_amg.py.
"""

import hashlib

import numpy as np
import pytest

pytest.importorskip("segment_anything")
pytest.importorskip("segment_anything_hq")
pytestmark = pytest.mark.xdist_group("tiny-sam")  # one worker exports and uses the tiny models
torch = pytest.importorskip("torch")

from segprep.masks.sam_generator import SamMaskGenerator  # noqa: E402

H, W = 225, 400
BASE = dict(points_per_side=5, pred_iou_thresh=0.88, stability_score_thresh=0.5, box_nms_thresh=1.0)


def street_image() -> np.ndarray:
    """A forward camera view of the synthetic world (falls back to shapes if it is not importable)."""
    try:
        from segprep.synth.nuscenes import camera_K, sensor_T
        from segprep.synth.world import World
    except ImportError:
        import cv2

        rng = np.random.default_rng(0)
        img = np.full((H, W, 3), 120, np.uint8)
        for _ in range(30):
            x, y = (int(v) for v in rng.integers(0, (W, H)))
            cv2.rectangle(img, (x, y), (x + int(rng.integers(10, 120)), y + int(rng.integers(10, 80))),
                          rng.integers(0, 256, 3).tolist(), -1)
        return img
    world = World(seed=0, duration_s=1.0)
    return world.render(world.ego_pose(0.0) @ sensor_T("CAM_FRONT"), camera_K("CAM_FRONT", W / 1600), H, W)["rgb"]


class CachedPredictor:
    """The official SamPredictor with its encoder and decoder results memoised, so that several
    official generator runs on one image decode each prompt once (the generator logic is unchanged)."""

    def __init__(self, predictor, cache: dict):
        self._p, self._cache, self._key = predictor, cache, None

    def __getattr__(self, name):
        return getattr(self._p, name)

    def set_image(self, image, image_format="RGB"):
        self._key = hashlib.sha1(np.ascontiguousarray(image).tobytes() + str(image.shape).encode()).hexdigest()
        if ("image", self._key) not in self._cache:
            self._p.set_image(image, image_format)
            self._cache["image", self._key] = {k: getattr(self._p, k) for k in
                                               ("features", "interm_features", "original_size", "input_size",
                                                "is_image_set") if hasattr(self._p, k)}
        for k, v in self._cache["image", self._key].items():
            setattr(self._p, k, v)

    def predict_torch(self, point_coords, point_labels, *args, **kwargs):
        key = ("prompts", self._key, point_coords.numpy().tobytes(), repr(args), repr(sorted(kwargs.items())))
        if key not in self._cache:
            self._cache[key] = self._p.predict_torch(point_coords, point_labels, *args, **kwargs)
        return self._cache[key]

    def reset_image(self):
        self._p.reset_image()


@pytest.fixture(scope="module")
def setup(tiny_sam):
    from segprep.sam.export import build_official_model

    out = {"image": street_image(), "ours": {}}
    for v in ("sam", "hq"):
        d = tiny_sam(v)
        out[v] = (d, build_official_model(d), {})
    return out


def official_masks(setup, variant, **params):
    if variant == "hq":
        from segment_anything_hq import SamAutomaticMaskGenerator
    else:
        from segment_anything import SamAutomaticMaskGenerator
    _, model, cache = setup[variant]
    gen = SamAutomaticMaskGenerator(model, **params)
    gen.predictor = CachedPredictor(gen.predictor, cache)
    anns = gen.generate(setup["image"])
    masks = np.stack([a["segmentation"] for a in anns]) if anns else np.zeros((0, H, W), bool)
    return anns, masks


def best_iou(ref: np.ndarray, got: np.ndarray) -> np.ndarray:
    """For each reference mask, its best IoU with any of `got`."""
    if len(got) == 0:
        return np.zeros(len(ref))
    r = ref.reshape(len(ref), -1).astype(np.float32)
    g = got.reshape(len(got), -1).astype(np.float32)
    inter = r @ g.T
    union = r.sum(1)[:, None] + g.sum(1)[None] - inter
    return (np.where(union > 0, inter / np.maximum(union, 1), 1.0)).max(1)


def compare(setup, variant, min_masks=20, **params):
    anns, ref = official_masks(setup, variant, **params)
    ours = SamMaskGenerator(setup[variant][0], provider="cpu", **params).masks(setup["image"])
    setup["ours"][variant, repr(sorted(params.items()))] = ours
    matched = best_iou(ref, ours.masks) >= 0.9
    print(f"{variant} {params}: official {len(ref)}, segprep {len(ours)}, matched {matched.mean():.1%}")
    assert len(ref) >= min_masks
    assert matched.mean() >= 0.95
    assert abs(len(ours) - len(ref)) <= 0.05 * len(ref)
    return anns, ref, ours


def same_records(anns, ours):
    """Output order, predicted IoU, stability, boxes and points as the official records."""
    assert len(anns) == len(ours)
    np.testing.assert_allclose(ours.iou, [a["predicted_iou"] for a in anns], atol=1e-4)
    np.testing.assert_allclose(ours.stability, [a["stability_score"] for a in anns], atol=0.02)
    xywh = np.array([a["bbox"] for a in anns])
    np.testing.assert_allclose(ours.box[:, :2], xywh[:, :2], atol=2)
    np.testing.assert_allclose(ours.box[:, 2:] - ours.box[:, :2], xywh[:, 2:], atol=2)
    np.testing.assert_allclose(ours.point, [a["point_coords"][0] for a in anns], atol=1e-9)
    np.testing.assert_array_equal(ours.crop_box[:, 2:] - ours.crop_box[:, :2],
                                  np.array([a["crop_box"] for a in anns])[:, 2:])


@pytest.mark.parametrize("variant", ["sam", "hq"])
def test_parity(setup, variant):
    anns, ref, ours = compare(setup, variant, **BASE)
    same_records(anns, ours)


def test_parity_default_nms(setup):
    anns, ref, ours = compare(setup, "sam", min_masks=1, **{**BASE, "box_nms_thresh": 0.7})
    same_records(anns, ours)


def test_parity_crops(setup, monkeypatch):
    import segment_anything.automatic_mask_generator as official_amg

    import segprep.masks.sam_generator as ours_amg

    def no_edge_filter(boxes, crop_box, orig_box, atol=20.0):
        return boxes[:, 0] < -1  # all False, in the boxes' kind (numpy or torch)

    monkeypatch.setattr(official_amg, "is_box_near_crop_edge", no_edge_filter)
    monkeypatch.setattr(ours_amg, "is_box_near_crop_edge", no_edge_filter)
    params = {**BASE, "crop_n_layers": 1, "crop_n_points_downscale_factor": 2, "crop_nms_thresh": 1.0}
    anns, ref, ours = compare(setup, "sam", **params)
    same_records(anns, ours)
    assert len(np.unique(ours.crop_box, axis=0)) == 5  # masks from the image and all four crops


def test_parity_min_region_area(setup):
    anns, ref, ours = compare(setup, "sam", **{**BASE, "min_mask_region_area": 100})
    same_records(anns, ours)


def test_the_painted_map_and_its_records_are_the_masks_in_paint_order(setup):
    """What the store gets (SegmentMap, from __call__): segment id k is the k-th mask in paint order (area
    descending), and its records (iou, stability, area, box, point) are that mask's."""
    from segprep.masks.amg import paint_order, paint_segments

    gen = SamMaskGenerator(setup["sam"][0], provider="cpu", **BASE)
    ms = setup["ours"].get(("sam", repr(sorted(BASE.items())))) or gen.masks(setup["image"])  # test_parity's
    seg = gen(setup["image"])
    assert len(ms) >= 2 and len(np.unique(ms.area)) >= 2
    order = paint_order(ms.area)
    for name in ("iou", "stability", "area", "box", "point"):
        np.testing.assert_array_equal(getattr(seg, name), getattr(ms, name)[order].astype(getattr(seg, name).dtype),
                                      err_msg=name)
    tight = [ms.masks[k, y0:y1 + 1, x0:x1 + 1] for k, (x0, y0, x1, y1) in enumerate(ms.box)]
    np.testing.assert_array_equal(seg.segments, paint_segments(ms.masks.shape[1:], [tight[k] for k in order],
                                                               ms.box[order]))


@pytest.mark.parametrize("variant", ["sam", "hq"])
@pytest.mark.parametrize("crops", [dict(crop_n_layers=0), dict(crop_n_layers=1, crop_n_points_downscale_factor=2)])
def test_the_mask_bound_is_every_mask_the_decoder_returns(setup, variant, crops):
    """max_masks (the store's kmax) counts what the decoder gives for an image before any filter: SAM's three
    masks per prompt or HQ-SAM's one, over every crop's prompts."""
    from segprep.masks.store import mask_bound

    gen = SamMaskGenerator(setup[variant][0], provider="cpu", points_per_side=4, **crops)
    decoded, filter_batch = [], gen._filter_batch
    gen._filter_batch = lambda logits, iou, *a: (decoded.append(iou.size), filter_batch(logits, iou, *a))[1]
    gen.masks(setup["image"][:120, :200])
    assert mask_bound(gen) == gen.max_masks == sum(decoded) > 0


def test_torch_backend_equals_numpy(setup):
    """The device backend (IO binding into torch tensors, torch post-processing) run on the CPU."""
    a = setup["ours"].get(("sam", repr(sorted(BASE.items()))))
    if a is None:
        a = SamMaskGenerator(setup["sam"][0], provider="cpu", backend="numpy", **BASE).masks(setup["image"])
    b = SamMaskGenerator(setup["sam"][0], provider="cpu", backend="torch", **BASE).masks(setup["image"])
    assert len(a) > 20 and len(a) == len(b)
    assert (best_iou(a.masks, b.masks) >= 0.99).all()
    np.testing.assert_array_equal(a.box, b.box)
    np.testing.assert_allclose(a.iou, b.iou, atol=1e-5)


@pytest.mark.parametrize("name,value", [("pred_iou_thresh", float("nan")), ("pred_iou_thresh", -1.0),
                                        ("stability_score_thresh", 2.0), ("box_nms_thresh", 1.5),
                                        ("crop_overlap_ratio", -0.5), ("crop_nms_thresh", float("nan")),
                                        ("stability_score_offset", float("inf"))])
def test_a_threshold_out_of_range_is_refused(setup, name, value):
    """A NaN threshold filters nothing (no comparison holds) and an infinite one is stored as Infinity, which
    strict JSON readers refuse: every threshold is a finite number in its range."""
    from segprep.errors import InputError

    with pytest.raises(InputError, match=rf"{name} must be a number in \[0, "):
        SamMaskGenerator(setup["sam"][0], provider="cpu", **{**BASE, name: value})


def test_a_prompt_grid_past_the_segment_ids_is_refused_before_it_is_built(setup):
    from segprep.errors import InputError

    with pytest.raises(InputError, match="points_per_side 100000 gives 10000000000 prompts per image"):
        SamMaskGenerator(setup["sam"][0], provider="cpu", **{**BASE, "points_per_side": 100000})
