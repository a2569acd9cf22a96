"""torch side of the data: a Dataset that loads and resizes/crops images to the configured input size
(updating the intrinsics and 2D boxes), a collate function, and the two sampling modes: scene-ordered
streaming for the temporal model (memory reset at a scene start; scenes sharded across ranks) and
shuffled samples."""

from __future__ import annotations

import collections
import hashlib
from dataclasses import dataclass
from types import SimpleNamespace
from typing import Any, Iterator, Sequence

import numpy as np
import torch
from PIL import Image, UnidentifiedImageError

from smv2d.data.base import SceneDataset
from smv2d.data.projection import projected_boxes
from smv2d.data.sample import CameraView, Frame, Sample
from smv2d.errors import DataError
from smv2d.utils.lru import ByteBudgetLRU
from smv2d.utils.once import warn_once


@dataclass(frozen=True)
class ResizeCrop:
    """Resize by ``scale`` (so the image covers the target), then crop ``(x0, y0)`` to the target size."""

    scale: float
    x0: int
    y0: int
    size: tuple[int, int]  # target (width, height)
    source: tuple[int, int] | None = None  # the recorded image size (width, height) that scale applies to

    @staticmethod
    def fit(
        src_wh: tuple[int, int], dst_wh: tuple[int, int], crop_bottom: bool = True, principal_y: float | None = None
    ) -> "ResizeCrop":
        """``crop_bottom`` keeps the bottom rows (the road), unless that would leave the principal point
        (about the horizon) in the top eighth of the crop or above it, as for AV2's portrait front camera:
        then the crop is centred on it."""
        (sw, sh), (dw, dh) = src_wh, dst_wh
        scale = max(dw / sw, dh / sh)
        rw, rh = int(round(sw * scale)), int(round(sh * scale))
        x0 = (rw - dw) // 2
        y0 = rh - dh if crop_bottom else (rh - dh) // 2
        if crop_bottom and principal_y is not None and principal_y * scale - y0 < dh / 8:
            y0 = int(min(max(principal_y * scale - dh / 2, 0), rh - dh))
        return ResizeCrop(scale, x0, y0, (dw, dh), (sw, sh))

    def matrix(self) -> np.ndarray:
        """The 3x3 pixel transform: new pixel = M @ old pixel (homogeneous)."""
        return np.array([[self.scale, 0.0, -self.x0], [0.0, self.scale, -self.y0], [0.0, 0.0, 1.0]])

    def intrinsics(self, K: np.ndarray) -> np.ndarray:
        return self.matrix() @ K

    def boxes(self, boxes: np.ndarray, min_side: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Transform and clip (K, 4) boxes; returns the boxes kept and their indices."""
        b = boxes * self.scale - np.array([self.x0, self.y0, self.x0, self.y0])
        w, h = self.size
        b = np.clip(b, 0, [w, h, w, h])
        keep = np.nonzero((b[:, 2] - b[:, 0] >= min_side) & (b[:, 3] - b[:, 1] >= min_side))[0]
        return b[keep], keep

    def image(self, image: Image.Image, full_size: tuple[int, int] | None = None) -> Image.Image:
        """Resize + crop; ``full_size`` is the decoded image's size before a JPEG draft reduced it. An image
        decoded smaller or larger than its record (a uniformly rescaled copy, checked by ``load_image``) is
        resized to the recorded size times ``scale``, so the recorded intrinsics and 2D boxes stay exact."""
        w, h = self.source or full_size or image.size
        rw, rh = int(round(w * self.scale)), int(round(h * self.scale))
        if (rw, rh) != image.size:
            image = image.resize((rw, rh), Image.BILINEAR)
        return image.crop((self.x0, self.y0, self.x0 + self.size[0], self.y0 + self.size[1]))

    def load(self, path: str) -> Image.Image:
        """Decode, resize and crop one image (see ``load_image`` for the reduced JPEG decode)."""
        image, full_size = load_image(path, self.scale, self.source)
        return self.image(image, full_size)


def size_mismatch(decoded: tuple[int, int], recorded: tuple[int, int]) -> str | None:
    """None if an image decoded at ``decoded`` can stand for its record: the same size, or a uniform rescale
    of it (both sides by one factor, to the pixel); otherwise why not."""
    (dw, dh), (rw, rh) = decoded, recorded
    if (dw, dh) == (rw, rh) or abs(round(rh * dw / rw) - dh) <= 1:
        return None
    return (
        f"decoded {dw}x{dh}, but its record says {rw}x{rh}: not a uniform rescale of it (width x{dw / rw:.3f}, "
        f"height x{dh / rh:.3f}), so the recorded intrinsics do not apply"
    )


def load_image(
    path: str, scale: float = 1.0, recorded: tuple[int, int] | None = None
) -> tuple[Image.Image, tuple[int, int]]:
    """RGB image and its decoded full size. ``scale`` applies to the ``recorded`` size (the calibration's; by
    default the decoded one). An image decoded at another size than its record is read as a uniformly
    rescaled copy (e.g. nuScenes JPEGs downsampled to 800x450 with records of 1600x900), said once per pair
    of sizes; one whose aspect differs stops with a DataError. A JPEG to be shrunk by <= 1/2 is decoded at
    the smallest 1/2^k scale still at least the resized size (libjpeg's DCT scaling, PIL's ``draft``): 2x
    faster at the synthetic world's 800x450 -> 352x198, nothing below the network's resolution lost."""
    try:
        with Image.open(path) as im:
            full_size = im.size
            recorded = tuple(recorded or full_size)
            if full_size != recorded:
                problem = size_mismatch(full_size, recorded)
                if problem:
                    raise DataError(f"{path}: {problem} (`smv2d data check` lists every such image)")
                warn_once(
                    ("rescaled", recorded, full_size),
                    f"{path}: decoded {full_size[0]}x{full_size[1]}, recorded {recorded[0]}x{recorded[1]}: read as "
                    "a uniformly rescaled copy (intrinsics and boxes as recorded); said once for every image "
                    "of these sizes",
                )
            target = (int(round(recorded[0] * scale)), int(round(recorded[1] * scale)))
            if im.format == "JPEG" and target[0] <= full_size[0] / 2:
                im.draft("RGB", target)
            return im.convert("RGB"), full_size
    except FileNotFoundError:
        raise DataError(f"{path}: image missing") from None
    except (UnidentifiedImageError, OSError) as e:
        raise DataError(f"{path}: image unreadable: {e}") from None


class ImageCache(ByteBudgetLRU):
    """Ours (speed, the same pixels): the network-input images (uint8, after resize and crop) of the most recently
    read files, up to ``megabytes``; the least recently used go first. Resize and crop are deterministic (no
    augmentation), so a hit returns exactly what decoding again would. Lives in the loading process (with
    DataLoader workers, each has its own for one epoch)."""

    def __init__(self, megabytes: int):
        super().__init__(megabytes, lambda image: image.numel())

    def get(self, path: str, rc: "ResizeCrop") -> torch.Tensor:
        return super().get((path, rc), lambda: torch.from_numpy(np.array(rc.load(path))).permute(2, 0, 1).contiguous())


def frame_tensors(
    frame: Frame, size: tuple[int, int], crop_bottom: bool, with_images: bool = True, cache: ImageCache | None = None
) -> dict[str, Any]:
    """Images (N, 3, H, W) uint8, intrinsics (N, 3, 3), camera->ego (N, 4, 4) and the frame's pose and time."""
    images, Ks, transforms = [], [], []
    for cam in frame.cameras:
        rc = ResizeCrop.fit(cam.image_size, size, crop_bottom, float(cam.K[1, 2]))
        Ks.append(rc.intrinsics(cam.K))
        transforms.append(rc)
        if with_images and cache is not None:
            images.append(cache.get(cam.image_path, rc))
        elif with_images:
            im = rc.load(cam.image_path)
            images.append(torch.from_numpy(np.array(im)).permute(2, 0, 1))
    out = {
        "token": frame.token,
        "scene": frame.scene,
        "timestamp": frame.timestamp,
        "ego_to_global": torch.from_numpy(frame.ego_to_global).float(),
        "intrinsics": torch.from_numpy(np.stack(Ks)).float(),
        "cam_to_ego": torch.from_numpy(np.stack([c.cam_to_ego for c in frame.cameras])).float(),
        "camera_names": [c.name for c in frame.cameras],
    }
    if with_images:
        out["images"] = torch.stack(images)
    out["_transforms"] = transforms
    return out


def _boxes2d(transforms: list[ResizeCrop], gt) -> tuple[list, list, list]:
    """Per camera: the GT 2D boxes in the network input (resized, cropped, clipped), their labels and 3D indices."""
    boxes2d, labels2d, index2d = [], [], []
    for rc, boxes, index in zip(transforms, gt.boxes2d, gt.boxes2d_index):
        b, keep = rc.boxes(boxes)
        boxes2d.append(torch.from_numpy(b).float())
        index2d.append(torch.from_numpy(index[keep]))
        labels2d.append(torch.from_numpy(gt.labels[index[keep]]))
    return boxes2d, labels2d, index2d


NO_IDENTITY = -1
"""The track identity of a box or RoI without one."""


def identity_hash(token: str) -> int:
    """A stable non-negative int64 for a track identity string (the same in every process)."""
    return int.from_bytes(hashlib.blake2b(token.encode(), digest_size=8).digest(), "little") >> 1


def instance_tensor(gt) -> torch.Tensor:
    """(N,) int64 track identity per GT box (hashed instance token / track uuid; -1 where the dataset has none)."""
    ids = list(gt.instance_ids) if len(gt.instance_ids) == len(gt) else [None] * len(gt)
    return torch.tensor([identity_hash(t) if t else NO_IDENTITY for t in ids], dtype=torch.int64)


class TorchDataset(torch.utils.data.Dataset):
    """Wraps a SceneDataset; item ``i`` is a dict of tensors (see ``frame_tensors``) plus the GT.

    ``previous_images``: also load the previous frame's images (pair mode); its poses and
    calibration are always included (streaming mode only needs those)."""

    def __init__(
        self,
        source: SceneDataset,
        image_size: tuple[int, int],
        crop_bottom: bool = True,
        previous_images: bool = False,
        previous_history: bool = False,
        image_cache_mb: int = 0,
        ignored_boxes: bool = False,
    ):
        self.source = source
        self.ignored_boxes = ignored_boxes  # the 2D evaluation's: boxes of objects the 3D evaluators do not count
        self.cache = ImageCache(image_cache_mb) if image_cache_mb > 0 else None
        self.image_size = tuple(image_size)
        self.crop_bottom = crop_bottom
        self.previous_images = previous_images
        self.previous_history = previous_history and previous_images

    def __len__(self) -> int:
        return len(self.source)

    def __getitem__(self, i: int) -> dict[str, Any]:
        sample: Sample = self.source[i]
        cur = frame_tensors(sample.current, self.image_size, self.crop_bottom, cache=self.cache)
        transforms = cur.pop("_transforms")
        boxes2d, labels2d, index2d = _boxes2d(transforms, sample.gt)
        extra = {}
        if self.ignored_boxes:  # per view, the boxes (and labels) of the objects that are not evaluable
            g = sample.gt
            ignored = SimpleNamespace(labels=g.labels)
            ignored.boxes2d, ignored.boxes2d_index = projected_boxes(g, sample.current.cameras, ~np.asarray(g.valid))
            extra["ignored2d"], extra["ignored2d_labels"], _ = _boxes2d(transforms, ignored)
        prev = self._run_frame(i - 1, sample.previous, self.previous_images)
        if prev is not None and self.previous_history:  # ours: the frame before the previous one, too
            prev["previous"] = self._run_frame(i - 2, self.source[i - 1].previous, True)
        g = sample.gt
        return {
            "index": i,
            "index_in_scene": sample.index_in_scene,
            "scene_start": sample.is_scene_start,
            "current": cur,
            "previous": prev,
            "gt": {
                "centers": torch.tensor(g.centers, dtype=torch.float32),
                "sizes": torch.tensor(g.sizes, dtype=torch.float32),
                "yaws": torch.tensor(g.yaws, dtype=torch.float32),
                "velocities": torch.tensor(g.velocities, dtype=torch.float32),
                "labels": torch.tensor(g.labels, dtype=torch.int64),
                "valid": torch.tensor(g.valid, dtype=torch.bool),
                "instance": instance_tensor(g),
            },
            "boxes2d": boxes2d,
            "labels2d": labels2d,
            "boxes2d_index": index2d,
            **extra,
        }

    def _run_frame(self, i: int, frame: Frame | None, with_images: bool) -> dict[str, Any] | None:
        """Sample ``i``'s frame as the previous frame of a later one: poses and calibration; with images (pair
        mode: it is run too) also its GT 2D boxes (they feed an oracle detector), GT centres and identities."""
        if frame is None:
            return None
        out = frame_tensors(frame, self.image_size, self.crop_bottom, with_images, self.cache)
        transforms = out.pop("_transforms")
        if with_images:
            gt = self.source[i].gt
            out["boxes2d"], out["labels2d"], out["boxes2d_index"] = _boxes2d(transforms, gt)
            out["gt"] = {
                "centers": torch.tensor(gt.centers, dtype=torch.float32).reshape(-1, 3),
                "instance": instance_tensor(gt),
            }
        return out


def collate(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack what has a common shape (images, calibration); keep per-sample lists for the rest."""

    def stack_frames(frames):
        out = {k: [f[k] for f in frames] for k in frames[0]}
        for k in ("images", "intrinsics", "cam_to_ego", "ego_to_global"):
            if k in out:
                out[k] = torch.stack(out[k])
        return out

    batch = {
        "index": [it["index"] for it in items],
        "index_in_scene": [it["index_in_scene"] for it in items],
        "scene_start": torch.tensor([it["scene_start"] for it in items]),
        "current": stack_frames([it["current"] for it in items]),
        "previous": [it["previous"] for it in items],
        "gt": [it["gt"] for it in items],
        "boxes2d": [it["boxes2d"] for it in items],
        "labels2d": [it["labels2d"] for it in items],
        "boxes2d_index": [it["boxes2d_index"] for it in items],
    }
    return batch


class SceneOrderedSampler(torch.utils.data.Sampler[int]):
    """Streaming order: whole scenes, frames in time order; scene order reshuffled each epoch (seeded);
    scenes sharded across ``world_size`` ranks so each rank streams complete scenes.

    ``streams`` > 1 (ours, ``train.stream_scenes``): that many scenes are streamed at once, one frame of each
    in turn (as the released code's GPUs each stream a scene, here interleaved in one process); a scene that
    ends hands its stream to the next scene of the epoch. Each scene then starts at a seeded random frame
    per epoch and its earlier frames follow its last one (from a scene start), so the streams are not all at
    the same frame of their scenes."""

    def __init__(
        self,
        scene_indices: dict[str, list[int]],
        shuffle: bool = True,
        seed: int = 0,
        rank: int = 0,
        world_size: int = 1,
        streams: int = 1,
    ):
        if world_size > len(scene_indices):
            raise DataError(f"{len(scene_indices)} scenes cannot be sharded across {world_size} ranks")
        if streams < 1:
            raise DataError(f"streams = {streams}: stream at least one scene at a time")
        self.scene_indices = scene_indices
        self.shuffle, self.seed, self.rank, self.world_size = shuffle, seed, rank, world_size
        self.streams = streams
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _scenes(self) -> list[str]:
        scenes = list(self.scene_indices)
        if self.shuffle:
            g = np.random.default_rng([self.seed, self.epoch])
            scenes = [scenes[i] for i in g.permutation(len(scenes))]
        return scenes[self.rank :: self.world_size]

    def __iter__(self) -> Iterator[int]:
        if self.streams == 1:
            for scene in self._scenes():
                yield from self.scene_indices[scene]
            return
        g = np.random.default_rng([self.seed, self.epoch, self.rank, 1])
        queue = collections.deque()
        for scene in self._scenes():
            frames = self.scene_indices[scene]
            start = int(g.integers(len(frames))) if self.shuffle else 0
            queue.append(iter(frames[start:] + frames[:start]))
        active = [queue.popleft() for _ in range(min(self.streams, len(queue)))]
        while active:
            for k in range(len(active)):
                while active[k] is not None:
                    index = next(active[k], None)
                    if index is not None:
                        yield index
                        break
                    active[k] = queue.popleft() if queue else None
            active = [a for a in active if a is not None]

    def __len__(self) -> int:
        return sum(len(self.scene_indices[s]) for s in self._scenes())


def make_sampler(
    source: SceneDataset,
    mode: str,
    seed: int = 0,
    rank: int = 0,
    world_size: int = 1,
    shuffle: bool = True,
    streams: int = 1,
) -> torch.utils.data.Sampler[int]:
    """``stream``: SceneOrderedSampler (``streams`` scenes at once); ``pair``: shuffled samples
    (DistributedSampler across ranks)."""
    if mode == "stream":
        return SceneOrderedSampler(source.scene_indices(), shuffle, seed, rank, world_size, streams)
    if mode == "pair":
        return torch.utils.data.DistributedSampler(
            source, num_replicas=world_size, rank=rank, shuffle=shuffle, seed=seed, drop_last=False
        )
    raise DataError(f"unknown sampling mode {mode!r}; valid: stream, pair")


__all__ = ["CameraView", "ResizeCrop", "TorchDataset", "collate", "SceneOrderedSampler", "make_sampler"]
