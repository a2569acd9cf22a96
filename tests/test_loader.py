"""The torch dataset (resize/crop with updated intrinsics and 2D boxes), collate and the samplers."""

import numpy as np
import pytest
import torch

from smv2d.data.loader import ResizeCrop, SceneOrderedSampler, TorchDataset, collate, make_sampler
from smv2d.data.nuscenes_dataset import NuScenesDataset
from smv2d.data.synth.nuscenes_writer import VERSION
from smv2d.geometry import invert_se3, transform_points


@pytest.fixture(scope="module")
def train(nuscenes_world):
    return NuScenesDataset(nuscenes_world, VERSION, "synth_train")


@pytest.mark.parametrize(
    "src, dst, bottom",
    [((1600, 900), (704, 256), True), ((160, 96), (64, 64), False), ((1550, 2048), (960, 640), True)],
)
def test_resize_crop_intrinsics_match_transforming_the_projection(src, dst, bottom):
    rc = ResizeCrop.fit(src, dst, bottom)
    K = np.array([[1266.0, 0, 816.0], [0, 1266.0, 491.0], [0, 0, 1]])
    X = np.array([[1.5, -0.4, 12.0], [-3.0, 1.0, 30.0]])
    uv = X @ K.T
    uv = uv / uv[:, 2:]
    expected = uv @ rc.matrix().T
    got = X @ rc.intrinsics(K).T
    np.testing.assert_allclose(got[:, :2] / got[:, 2:], expected[:, :2], atol=1e-9)
    im = rc.image(__import__("PIL").Image.new("RGB", src))
    assert im.size == dst
    if bottom:
        assert rc.y0 + dst[1] == int(round(src[1] * rc.scale))


def test_item_shapes_and_updated_calibration(train):
    ds = TorchDataset(train, (128, 64), previous_images=True)
    item = ds[1]
    cur = item["current"]
    assert cur["images"].shape == (6, 3, 64, 128) and cur["images"].dtype == torch.uint8
    assert item["previous"]["images"].shape == (6, 3, 64, 128) and not item["scene_start"]
    assert ds[0]["previous"] is None and ds[0]["scene_start"]
    # a GT centre projected with the updated intrinsics lands inside its (transformed) 2D box
    sample = train[1]
    checked = 0
    for c, (boxes, index) in enumerate(zip(item["boxes2d"], item["boxes2d_index"])):
        assert (boxes[:, 2] <= 128).all() and (boxes[:, 3] <= 64).all() and (boxes >= 0).all()
        ego_to_cam = invert_se3(cur["cam_to_ego"][c].double().numpy())
        for box, j in zip(boxes.numpy(), index.numpy()):
            p = transform_points(ego_to_cam, sample.gt.centers[j])
            if p[2] < 1.0:
                continue
            uv = cur["intrinsics"][c].double().numpy() @ p
            u, v = uv[:2] / uv[2]
            if 0 < u < 128 and 0 < v < 64:
                assert box[0] - 1 <= u <= box[2] + 1 and box[1] - 1 <= v <= box[3] + 1
                checked += 1
    assert checked > 0
    assert item["labels2d"][0].dtype == torch.int64


def test_collate_stacks_images_and_keeps_gt_lists(train):
    ds = TorchDataset(train, (64, 32))
    batch = collate([ds[0], ds[1]])
    assert batch["current"]["images"].shape == (2, 6, 3, 32, 64)
    assert batch["current"]["intrinsics"].shape == (2, 6, 3, 3)
    assert len(batch["gt"]) == 2 and batch["previous"][0] is None and batch["previous"][1] is not None
    assert "images" not in batch["previous"][1]  # streaming mode: poses only
    loader = torch.utils.data.DataLoader(
        ds, batch_size=1, sampler=make_sampler(train, "stream", shuffle=False), collate_fn=collate
    )
    assert sum(1 for _ in loader) == len(train)


def test_scene_ordered_sampler_streams_whole_scenes_and_shards_them():
    scenes = {f"s{i}": list(range(10 * i, 10 * i + 3)) for i in range(5)}
    sampler = SceneOrderedSampler(scenes, shuffle=True, seed=1)
    order = list(sampler)
    assert sorted(order) == sorted(sum(scenes.values(), []))
    for k in range(0, len(order), 3):
        assert order[k : k + 3] == list(range(order[k], order[k] + 3)), "frames of a scene stay contiguous, in order"
    sampler.set_epoch(1)
    assert list(sampler) != order and list(SceneOrderedSampler(scenes, True, 1)) == order
    shards = [list(SceneOrderedSampler(scenes, True, 1, rank=r, world_size=2)) for r in range(2)]
    assert not set(shards[0]) & set(shards[1]) and len(shards[0]) + len(shards[1]) == 15


def test_pair_mode_is_shuffled(train):
    sampler = make_sampler(train, "pair", seed=0)
    assert sorted(sampler) == list(range(len(train)))
    with pytest.raises(Exception, match="unknown sampling mode"):
        make_sampler(train, "random")


def test_a_portrait_camera_keeps_its_horizon_in_the_crop():
    landscape = ResizeCrop.fit((1600, 900), (704, 256), True, principal_y=450.0)
    assert landscape == ResizeCrop.fit((1600, 900), (704, 256), True)  # nuScenes: the bottom crop
    portrait = ResizeCrop.fit((1550, 2048), (960, 640), True, principal_y=1024.0)
    y = 1024.0 * portrait.scale - portrait.y0
    assert abs(y - 320) <= 1  # the principal point row is centred instead of cropped away


def test_reduced_jpeg_decode_matches_the_full_decode(train, tmp_path):
    """A JPEG shrunk by <= 1/2 decodes at a DCT scale (PIL draft) still >= the target size: same output size
    and nearly the same pixels as decoding in full then resizing; PNGs and mild shrinks decode in full."""
    from PIL import Image

    from smv2d.data.loader import load_image

    path = train[0].current.cameras[0].image_path
    with Image.open(path) as im:
        size, full = im.size, im.convert("RGB")
    full.save(tmp_path / "a.png")
    target = (size[0] * 44 // 100, size[1] * 28 // 100)  # as 800x450 -> 352x128
    rc = ResizeCrop.fit(size, target, True)
    reduced, full_size = load_image(path, rc.scale)
    assert full_size == size and reduced.size == (size[0] // 2, size[1] // 2)  # 1/2 is still >= the target
    fast = np.asarray(rc.load(path), dtype=float)
    slow = np.asarray(rc.image(full), dtype=float)
    assert fast.shape == slow.shape == (target[1], target[0], 3)
    assert 0 < np.abs(fast - slow).mean() < 2.5  # grey levels of 255 (1.5 on this 192x96 world; 0.2 at 800x450)
    assert load_image(str(tmp_path / "a.png"), rc.scale)[0].size == size
    assert load_image(path, 0.8)[0].size == size


def test_the_image_cache_returns_what_decoding_gives_within_its_budget(train):
    """data.image_cache_mb (ours, speed): the same items, cached or not; a hit is the same tensor as a fresh decode;
    the least recently used images leave first when the budget is full."""
    plain = TorchDataset(train, (352, 128), previous_images=True)
    cached = TorchDataset(train, (352, 128), previous_images=True, image_cache_mb=64)
    small = TorchDataset(train, (352, 128), previous_images=True, image_cache_mb=1)
    for i in (1, 2, 1):
        a, b, c = plain[i], cached[i], small[i]
        for frame in ("current", "previous"):
            assert torch.equal(a[frame]["images"], b[frame]["images"]) and torch.equal(
                a[frame]["images"], c[frame]["images"]
            )
    views = len(a["current"]["images"])
    # item 1: its frame and the previous one decoded; item 2: its previous frame is item 1's; item 1 again: all hits
    assert (cached.cache.misses, cached.cache.hits) == (3 * views, 3 * views)
    per_image = 3 * 352 * 128
    assert small.cache.used == per_image * len(small.cache.items) and len(small.cache.items) == 2**20 // per_image
    assert TorchDataset(train, (352, 128)).cache is None  # the default: off


def test_interleaved_streams_cover_every_frame_once_each_scene_in_time_order_from_a_random_start():
    scenes = {f"s{i}": list(range(10 * i, 10 * i + 4)) for i in range(5)}
    sampler = SceneOrderedSampler(scenes, shuffle=True, seed=1, streams=3)
    order = list(sampler)
    assert sorted(order) == sorted(sum(scenes.values(), [])) and len(order) == len(sampler)
    assert len({i // 10 for i in order[:3]}) == 3, "three scenes at once, one frame of each in turn"
    starts = []
    for frames in scenes.values():
        seen = [i for i in order if i in frames]
        start = frames.index(seen[0])
        starts.append(start)
        assert seen == frames[start:] + frames[:start], "a scene runs in time order from its start, then wraps"
    assert len(set(starts)) > 1, "the scenes start at different frames"
    assert list(SceneOrderedSampler(scenes, True, 1, streams=3)) == order, "seeded"
    sampler.set_epoch(1)
    assert list(sampler) != order
    assert list(SceneOrderedSampler(scenes, True, 1, streams=1)) == list(SceneOrderedSampler(scenes, True, 1))
