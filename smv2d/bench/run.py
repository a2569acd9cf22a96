"""`smv2d bench`: speed and memory of a preset, per module, and RoI-level against dense stereo.

What is measured (all in one process, variants interleaved frame by frame so that a noisy machine hits
them alike):
- per-module latency of the full pipeline (backbone, FPN, 2D detector, RoIAlign, ..., post-processing):
  median and spread over ``iters`` frames after ``warmup`` frames (CUDA synchronised around each module);
- FPS of the full pipeline and of the 3D stage from given 2D proposals (the paper's two figures);
- the same for the variants (MV2D = ``model.query=mono``, RoI-centre stereo, and ``--compare``), hence the
  stereo overhead ratio;
- peak memory of inference and of a training step (CUDA max allocated; on the CPU the allocator's peak
  from the profiler's allocation events), above the resident weights, and the stereo branch's share of it;
- the 3D-stage latency against the number of RoIs and against D;
- RTSM's RoI cost volume against a dense plane-sweep cost volume (``dense_stereo``) over image sizes,
  feature strides and RoI counts.

The 2D detector runs on every frame (its untrained weights find arbitrary boxes), but the proposals the
3D stage receives are replaced by ``rois`` fixed random boxes per frame, so that its load is the one named.
The input frames come from the small synthetic world (the cameras of the preset's dataset format).
"""

from __future__ import annotations

import dataclasses
import platform
import time
import warnings
from contextlib import ExitStack
from datetime import datetime, timezone
from pathlib import Path
from types import SimpleNamespace
from typing import Any, Callable

import torch

import smv2d.model.roi_features as roi_features_module
import smv2d.model.stereomv2d as stereomv2d_module
from smv2d.bench.dense_stereo import DensePlaneSweep, dense_bins
from smv2d.bench.timing import ModuleTimer, peak_allocated_mb, time_call
from smv2d.config import ExperimentConfig, apply_overrides, get_preset, to_dict
from smv2d.data.factory import build_dataset, dataset_format
from smv2d.data.loader import TorchDataset, collate
from smv2d.engine.checkpoint import git_commit
from smv2d.errors import ConfigError
from smv2d.model.build import build_model
from smv2d.model.queries import query_strategy
from smv2d.model.roi_features import equivalent_intrinsics
from smv2d.model.rtsm import StereoInputs
from smv2d.utils.memory import peak_memory_mb
from smv2d.utils.tensors import to_device

MODULES = (
    "backbone",
    "FPN",
    "2D detector",
    "2D: RPN",
    "2D: box head",
    "2D: proposal rules",
    "RoIAlign",
    "RoI features + PE",
    "mono generator",
    "MASM",
    "RTSM",
    "gating",
    "decoder",
    "heads",
    "post-processing",
)
STEREO_MODULES = ("MASM", "RTSM", "gating")
SCALING_ROIS = (50, 100, 150, 300, 450)
SCALING_DEPTHS = (4, 8, 16, 32)
SWEEP_SIZES = ((704, 256), (1600, 640))
SWEEP_STRIDES = (16, 8)
SWEEP_ROIS = (50, 150, 450)


@dataclasses.dataclass
class Variant:
    name: str
    cfg: ExperimentConfig
    model: Any = None
    timer: ModuleTimer | None = None


def parse_compare(base: ExperimentConfig, compare: list[str]) -> list[tuple[str, ExperimentConfig]]:
    """``--compare`` items: a preset name, or overrides joined by ``+`` (``model.query=mono+model.fusion=avg``)."""
    out = []
    for item in compare:
        item = item.strip()
        if not item:
            continue
        if "=" in item:
            out.append((item, apply_overrides(base, item.split("+"))))
        else:
            try:
                cfg = get_preset(item)
            except ConfigError as e:
                raise ConfigError(f"--compare {item!r}: {e}; or give overrides such as model.query=mono") from None
            out.append((item, dataclasses.replace(cfg, data=base.data)))
    return out


def fixed_proposals(image_size: tuple[int, int], views: int, total: int, seed: int = 0) -> Callable:
    """A stand-in for ``select_proposals`` returning ``total`` random boxes spread over the views (the same
    boxes on every call)."""
    W, H = image_size
    g = torch.Generator().manual_seed(seed)
    per_view = [total // views + (1 if v < total % views else 0) for v in range(views)]
    boxes = []
    for n in per_view:
        wh = torch.rand(n, 2, generator=g) * torch.tensor([0.25 * W, 0.35 * H]) + torch.tensor([0.04 * W, 0.08 * H])
        xy = torch.rand(n, 2, generator=g) * (torch.tensor([W, H]) - wh)
        boxes.append(torch.cat([xy, xy + wh], dim=1))
    labels = [torch.randint(0, 10, (len(b),), generator=g) for b in boxes]

    def select(detections, targets, cfg):
        device = detections[0]["boxes"].device if detections else torch.device("cpu")
        return [
            dict(
                boxes=b.to(device),
                scores=torch.ones(len(b), device=device),
                labels=l.to(device),
                is_gt=torch.zeros(len(b), dtype=torch.bool, device=device),
            )
            for b, l in zip(boxes, labels)
        ]

    return select


def train_step_peak_mb(model, batch: dict, memory, dev: torch.device) -> float:
    """The allocator peak (MiB, ``peak_allocated_mb``) of one training step of ``model`` on ``batch`` with the
    previous frame's ``memory``: forward + backward from a zero-grad state (the gradient buffers are part of the
    peak). The model is left in eval mode, its gradients cleared."""
    model.zero_grad(set_to_none=True)
    model.train()

    def step():
        model(batch, memory)["losses"]["loss"].backward()

    try:
        return peak_allocated_mb(step, dev)
    finally:
        model.zero_grad(set_to_none=True)
        model.eval()


def checkpoint_train_step_memory(checkpoint: str | Path, rois: int = 300, device: str = "cpu") -> dict[str, Any]:
    """Ours (measurement; the ablations' Memory column): the allocator peak of one training step of a checkpoint's
    model, as `smv2d bench`'s memory table measures it: two frames of the small synthetic world at the model's
    image size, ``rois`` fixed proposals, forward + backward. Two rows so compare what their modules allocate,
    not the process around them (the process's peak RSS also holds the data pipeline, caches and weights)."""
    from smv2d.engine.evaluate import load_model

    dev = torch.device(device)
    no_store = ["model.feature_cache_dir=", "model.feature_cache_mb=0"]  # the row's feature caches stay untouched
    model, cfg, _ = load_model(checkpoint, None, device, no_store)
    torch.manual_seed(0)
    b0, b1 = (to_device(b, dev) for b in _frames(cfg, progress=False))
    select = fixed_proposals(cfg.data.image_size, b1["current"]["images"].shape[1], rois)
    previous = stereomv2d_module.select_proposals
    stereomv2d_module.select_proposals = select
    try:
        with torch.no_grad():
            memory = model(b0, None)["memory"]
        peak = train_step_peak_mb(model, b1, memory, dev)
    finally:
        stereomv2d_module.select_proposals = previous
    return {"train_step_mb": round(peak, 1), "rois": rois, "frames": "2, small synthetic world", "device": str(dev)}


def _fingerprint(x: Any) -> tuple:
    """A content key for an input batch (the model normalises its images into a new tensor on every call, so
    identity cannot serve): shape and two sums over a strided subset."""
    t = x if torch.is_tensor(x) else next(iter(x.values()))
    flat = t.detach().flatten()
    sub = flat[:: max(1, flat.numel() // 4096)].double()
    return tuple(t.shape), float(sub.sum()), float(sub.abs().sum())


def memoise_image_stage(model) -> Callable[[], None]:
    """Make the backbone and the 2D detector return their first output for each input batch (keyed by its
    content), so that repeated frames time the 3D stage alone. Returns the undo."""
    cache: dict[tuple, Any] = {}

    def memo(module, name):
        forward = module.forward

        def call(x, *args, **kwargs):
            key = (name, _fingerprint(x))
            if key not in cache:
                cache[key] = forward(x, *args, **kwargs)
            return cache[key]

        module.forward = call

    memo(model.backbone, "backbone")
    memo(model.detector2d, "detector")

    def undo():
        del model.backbone.forward, model.detector2d.forward
        cache.clear()

    return undo


def _instrument(model, device: torch.device) -> ModuleTimer:
    t = ModuleTimer(device)
    t.wrap(model.backbone.body, "forward", "backbone")
    t.wrap(model.backbone.fpn, "forward", "FPN")
    t.wrap(model.detector2d, "forward", "2D detector")
    if hasattr(model.detector2d, "rpn"):  # Faster R-CNN's two parts (YOLOX's head is one)
        t.wrap(model.detector2d.rpn, "forward", "2D: RPN")
        t.wrap(model.detector2d.roi_heads, "forward", "2D: box head")
    t.wrap(model.roi_features, "forward", "RoI features + PE")
    t.wrap(model.mono_generator, "forward", "mono generator")
    t.wrap(model.masm, "embed", "MASM")
    t.wrap(model.masm, "forward", "MASM")
    t.wrap(model.rtsm, "forward", "RTSM")
    t.wrap(model.gate, "forward", "gating")
    t.wrap(model.decoder, "forward", "decoder")
    t.wrap(model.head, "forward", "heads")
    t.wrap(model, "_sample", "3D stage")
    t.wrap(model, "forward", "full pipeline")
    return t


def _frames(cfg: ExperimentConfig, progress: bool) -> tuple[dict, dict]:
    """Two consecutive frames of one scene of the small synthetic world, at the preset's image size."""
    fmt = dataset_format(cfg.data.dataset)
    data = dataclasses.replace(
        cfg.data, dataset="synth" if fmt == "nuscenes" else "synth-av2", dataroot="", version="", synth_world="small"
    )
    source = build_dataset(data, "synth_train" if fmt == "nuscenes" else "train", progress)
    ds = TorchDataset(source, cfg.data.image_size, cfg.data.crop_bottom)
    return collate([ds[0]]), collate([ds[1]])


def bench(
    cfg: ExperimentConfig,
    device: str = "cpu",
    iters: int = 20,
    warmup: int = 1,
    rois: int = 300,
    compare: list[str] | None = None,
    sweep: bool = True,
    out_dir: Path | None = Path("reports"),
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    if iters < 1 or warmup < 0 or rois < 1:
        raise ConfigError(f"--iters must be >= 1, --warmup >= 0 and --rois >= 1 (got {iters}, {warmup}, {rois})")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is visible; use --device cpu")
    started = time.perf_counter()
    clock = lambda: f"{time.perf_counter() - started:.0f} s"  # noqa: E731
    warnings.filterwarnings(
        "ignore", message="model.frozen_bn = true without model.pretrained"
    )  # weights are irrelevant here
    torch.manual_seed(0)
    b0, b1 = (to_device(b, dev) for b in _frames(cfg, progress))
    views = b1["current"]["images"].shape[1]
    select = fixed_proposals(cfg.data.image_size, views, rois)
    base_stereo = query_strategy(cfg.model.query).reads_history
    variants = [Variant(cfg.name, cfg)]
    if cfg.model.query != "mono":  # MV2D, the baseline the stereo branch is measured against
        variants.append(Variant("MV2D (query=mono)", apply_overrides(cfg, ["model.query=mono"])))
    if base_stereo and cfg.model.stereo_region != "center":
        variants.append(Variant("RoI-centre stereo", apply_overrides(cfg, ["model.stereo_region=center"])))
    variants += [Variant(n, c) for n, c in parse_compare(cfg, compare or [])]

    # "module_order": the rows of the per-module table, in pipeline order (the report formats, it does not know
    # the pipeline)
    results: dict[str, Any] = {
        "module_order": [*MODULES, "3D stage", "full pipeline"],
        "variants": {},
        "memory": {},
        "scaling_rois": [],
        "scaling_depths": [],
        "sweep": [],
    }
    with ExitStack() as stack:
        stack.callback(setattr, stereomv2d_module, "select_proposals", stereomv2d_module.select_proposals)
        stereomv2d_module.select_proposals = select
        for v in variants:
            torch.manual_seed(0)
            v.model = build_model(v.cfg).to(dev).eval()
        memories = {}
        with torch.no_grad():
            for v in variants:
                memories[v.name] = v.model(b0, None)["memory"]

        # -- latency: the main model's full pipeline and every variant's 3D stage, interleaved -------
        log(
            f"latency: {warmup} warm-up + {iters} frames of the full pipeline and of the 3D stage of "
            f"{len(variants) - 1} variant(s), {rois} RoIs per frame ({clock()})"
        )
        with ExitStack() as timing, torch.no_grad():
            for i, v in enumerate(variants):
                if i > 0:  # the variants differ in the 3D stage only: time that, on memoised image features
                    timing.callback(memoise_image_stage(v.model))
                v.timer = _instrument(v.model, dev)
                timing.callback(v.timer.restore)
            roi_align, post = roi_features_module.roi_align, stereomv2d_module.postprocess
            timing.callback(setattr, roi_features_module, "roi_align", roi_align)
            timing.callback(setattr, stereomv2d_module, "postprocess", post)
            for i in range(warmup + iters):
                for v in variants:
                    _route(v.timer, roi_align, post)
                    if i < warmup:
                        v.model(b1, memories[v.name])
                        continue
                    with v.timer.frame():
                        v.model(b1, memories[v.name])
        for v in variants:
            summary = v.timer.summary()
            results["variants"][v.name] = {"modules": summary, "config": to_dict(v.cfg)["model"]}
        results["variants"][cfg.name]["modules"]["2D: proposal rules"] = _proposal_rules(
            variants[0].model, b1, dev, iters
        )

        # -- memory: inference and one training step ------------------------------------------
        log(f"memory: inference of the main model, a training step per variant ({clock()})")
        for i, v in enumerate(variants):
            m = v.model
            infer = float("nan")
            if i == 0:  # the variants' inference differs by the 3D stage's few MiB; the training step is what counts
                with torch.no_grad():
                    infer = peak_allocated_mb(lambda: m(b1, memories[v.name]), dev)  # noqa: B023 (called here)
            train = train_step_peak_mb(m, b1, memories[v.name], dev)
            results["memory"][v.name] = {"inference_mb": infer, "train_step_mb": train}

        # -- scaling of the 3D stage (backbone and detector outputs cached) -----------------------
        log(f"scaling: 3D-stage latency against RoIs and D ({clock()})")
        torch.manual_seed(0)
        fresh = build_model(cfg).to(dev).eval()  # not instrumented
        stack.callback(memoise_image_stage(fresh))
        with torch.no_grad():
            fresh(b0, None), fresh(b1, None)  # fill the memo with both frames' image features
        n_iters, n_warm = min(iters, 2), 0  # computing the previous frame's memory is the warm-up
        results["scaling_rois"] = [
            {
                "rois": n,
                **_three_d_stage(fresh, b0, b1, fixed_proposals(cfg.data.image_size, views, n), dev, n_iters, n_warm),
            }
            for n in SCALING_ROIS
        ]
        if base_stereo:
            for D in SCALING_DEPTHS:
                if cfg.model.stereo_regularizer == "cnn3d":  # D-independent weights: the same model, D hypotheses
                    model, restore = fresh, fresh.rtsm.depths
                    fresh.rtsm.depths = D
                else:
                    torch.manual_seed(0)
                    model, restore = (
                        build_model(apply_overrides(cfg, [f"model.stereo_depths={D}"])).to(dev).eval(),
                        None,
                    )
                    stack.callback(memoise_image_stage(model))
                results["scaling_depths"].append(
                    {"D": D, **_three_d_stage(model, b0, b1, select, dev, n_iters, n_warm)}
                )
                if restore is not None:
                    fresh.rtsm.depths = restore

    # -- RoI cost volume against the dense plane sweep --------------------------------------------
    if sweep and base_stereo:
        log(f"cost volumes: RoI-level (RTSM) against a dense plane sweep ({clock()})")
        results["sweep"] = cost_volume_sweep(variants[0].model, b1, cfg, dev, 1 if dev.type == "cpu" else min(iters, 5))
    results["ratios"] = _ratios(results, variants)
    log(f"measured in {clock()}")
    results["provenance"] = {
        "preset": cfg.name,
        "image_size": "x".join(map(str, cfg.data.image_size)),
        "backbone": cfg.model.backbone,
        "detector": cfg.model.detector,
        "stereo_depths": cfg.model.stereo_depths,
        "stereo_alpha": cfg.model.stereo_alpha,
        "rois_per_frame": rois,
        "views": views,
        "iters": iters,
        "warmup": warmup,
        "device": _device_name(dev),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "torchvision": _version("torchvision"),
        "python": platform.python_version(),
        "commit": git_commit(),
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "process_peak_rss_mb": round(peak_memory_mb("cpu"), 1),
    }
    if out_dir is not None:
        from smv2d.report.bench import write_bench_report

        results["files"] = write_bench_report(results, Path(out_dir))
    return results


def _proposal_rules(model, batch, dev: torch.device, iters: int) -> dict[str, float]:
    """The real proposal rules (``select_proposals``, inference: no GT added) on the detector's own detections of
    ``batch`` (the benchmark's 3D stage reads fixed boxes instead)."""
    from smv2d.model.detector2d import select_proposals

    cur = batch["current"]
    with torch.no_grad():
        features = model.image_features(cur)
        detections, _ = model._detect(features, batch, tuple(cur["images"].shape[-1:-3:-1]), False)
    return time_call(lambda: select_proposals(detections, None, model.options.proposal_cfg), dev, iters, 1)


def _route(timer: ModuleTimer, roi_align, post) -> None:
    """Point the module-level functions (RoIAlign, post-processing) at this variant's timer."""
    roi_features_module.roi_align = timer.timed(roi_align, "RoIAlign")
    stereomv2d_module.postprocess = timer.timed(post, "post-processing")


def _three_d_stage(model, b0, b1, select, dev, iters, warmup) -> dict[str, float]:
    """Latency of the 3D stage alone on a memoised model (see ``memoise_image_stage``), with ``select``'s RoIs."""
    previous = stereomv2d_module.select_proposals
    stereomv2d_module.select_proposals = select
    try:
        with torch.no_grad():
            memory = model(b0, None)["memory"]
            return time_call(lambda: model(b1, memory), dev, iters, warmup)
    finally:
        stereomv2d_module.select_proposals = previous


def cost_volume_sweep(model, batch, cfg: ExperimentConfig, dev: torch.device, iters: int) -> list[dict[str, Any]]:
    """RTSM on M RoIs vs the dense plane sweep on the full stride-s maps, on the same random features (the
    preset's channel count) and the batch's cameras rescaled to each image size; inference, no gradients."""
    rtsm = model.rtsm
    C, r, D, alpha = cfg.model.fpn_channels, cfg.model.roi_size, cfg.model.stereo_depths, cfg.model.stereo_alpha
    bins = dense_bins(alpha, D)
    K0 = batch["current"]["intrinsics"][0].float()
    c2e = batch["current"]["cam_to_ego"][0].float()
    W0, H0 = cfg.data.image_size
    N = K0.shape[0]
    E = torch.eye(4, device=dev)
    E[0, 3] = 4.0  # 4 m of forward motion between the frames (8 m/s at 2 Hz)
    g = torch.Generator(device="cpu").manual_seed(0)
    rows = []
    roi_cost = {}
    for M in SWEEP_ROIS:
        boxes = fixed_proposals((W0, H0), N, M)([{"boxes": torch.zeros(0, 4, device=dev)}], None, None)
        views = torch.cat([torch.full((len(p["boxes"]),), v, dtype=torch.long) for v, p in enumerate(boxes)]).to(dev)
        boxes = torch.cat([p["boxes"] for p in boxes]).to(dev)
        Keq = equivalent_intrinsics(K0[views], boxes, r)
        current = {"features": torch.randn(M, C, r, r, generator=g).to(dev), "Keq": Keq, "cam_to_ego": c2e[views]}
        depth = 5 + 45 * torch.rand(M, generator=g).to(dev)
        centre = torch.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2], 1)
        rays = torch.einsum(
            "mij,mj->mi", torch.linalg.inv(K0[views]), torch.cat([centre, torch.ones(M, 1, device=dev)], 1)
        )
        cam = torch.cat([rays * depth[:, None], torch.ones(M, 1, device=dev)], 1)
        aligned = torch.einsum("mij,mj->mi", c2e[views], cam)[:, :3]  # the matched history points, ego frame
        A = torch.cat([torch.eye(M, device=dev), torch.zeros(M, 1, device=dev)], 1)
        prev = torch.randn(M, C, r, r, generator=g).to(dev)
        pixels, previous_pixels = (
            (
                torch.randn(M, 3, r, r, generator=g).to(dev),  # model.stereo_pixels (ours): crops
                torch.randn(M, 3, r, r, generator=g).to(dev),
            )
            if rtsm.pixels
            else (None, None)
        )
        memory = SimpleNamespace(features=prev, Keq=Keq, cam_to_ego=c2e[views], pixels=previous_pixels)
        inputs = StereoInputs(A=A, aligned=aligned, current=current, previous=memory, E=E, pixels=pixels)
        call = lambda x=inputs: rtsm(x)  # noqa: E731
        with torch.no_grad():
            t = time_call(call, dev, iters, 1)
            mem = peak_allocated_mb(call, dev)
        roi_cost[M] = {"ms": t["median_ms"], "mb": mem, "pixel_depths": M * r * r * D}
    for W, H in SWEEP_SIZES:
        for s in SWEEP_STRIDES:
            h, w = H // s, W // s
            K = K0.clone()
            K[:, 0] *= (W / W0) / s
            K[:, 1] *= (H / H0) / s
            Kf = torch.eye(4, device=dev).repeat(N, 1, 1)
            Kf[:, :3, :3] = K
            dense = DensePlaneSweep(bins).to(dev).eval()
            cur = torch.randn(N, C, h, w, generator=g).to(dev)
            prv = torch.randn(N, C, h, w, generator=g).to(dev)

            def per_view(dense=dense, cur=cur, prv=prv, Kf=Kf):
                return [dense(cur[v : v + 1], prv[v : v + 1], Kf[v : v + 1], c2e[v : v + 1], E) for v in range(N)]

            with torch.no_grad():
                mem = peak_allocated_mb(per_view, dev)  # also the warm-up
                t = time_call(per_view, dev, iters, 0)
            for M in SWEEP_ROIS:
                rc = roi_cost[M]
                rows.append(
                    {
                        "image_size": f"{W}x{H}",
                        "stride": s,
                        "rois": M,
                        "dense_bins": bins,
                        "dense_pixel_depths": N * h * w * bins,
                        "roi_pixel_depths": rc["pixel_depths"],
                        "dense_ms": t["median_ms"],
                        "roi_ms": rc["ms"],
                        "dense_mb": mem,
                        "roi_mb": rc["mb"],
                        "time_ratio": t["median_ms"] / rc["ms"],
                        "memory_ratio": mem / rc["mb"] if rc["mb"] else float("nan"),
                    }
                )
    return rows


def _ratios(results: dict[str, Any], variants: list[Variant]) -> dict[str, Any]:
    main = variants[0].name
    mods = results["variants"][main]["modules"]
    med = lambda name, v=main: results["variants"][v]["modules"].get(name, {}).get("median_ms", float("nan"))  # noqa: E731
    out: dict[str, Any] = {
        "fps_full": 1000 / med("full pipeline"),
        "fps_3d": 1000 / med("3D stage"),
        "stereo_share_3d": sum(mods.get(n, {}).get("median_ms", 0.0) for n in STEREO_MODULES) / med("3D stage"),
    }
    names = [v.name for v in variants]
    if "MV2D (query=mono)" in names:
        mono = "MV2D (query=mono)"
        out["stereo_overhead_3d"] = med("3D stage") / med("3D stage", mono) - 1
        out["stereo_overhead_full"] = (med("3D stage") - med("3D stage", mono)) / med("full pipeline")
        mm, mo = results["memory"][main]["train_step_mb"], results["memory"][mono]["train_step_mb"]
        out["stereo_share_train_memory"] = (mm - mo) / mm if mm else float("nan")
    if "RoI-centre stereo" in names:
        c = "RoI-centre stereo"
        out["centre_vs_roi_time"] = med("RTSM", c) / med("RTSM")
        out["centre_vs_roi_train_memory"] = (
            results["memory"][c]["train_step_mb"] / results["memory"][main]["train_step_mb"]
        )
    return out


def _device_name(dev: torch.device) -> str:
    if dev.type == "cuda":
        return torch.cuda.get_device_name(dev)
    return f"cpu ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def _version(module: str) -> str:
    try:
        return __import__(module).__version__
    except Exception:
        return "unknown"
