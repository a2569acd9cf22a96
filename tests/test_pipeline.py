"""The whole pipeline: the 2D metrics (pycocotools), the 2D detector's pretraining iterations, the frozen learned
detector of stage 2, and the oracle's proposals on a learned detector's checkpoint."""

import json

import numpy as np
import pytest
import torch
from test_engine import tiny

from smv2d.config import apply_overrides
from smv2d.engine.eval2d import DetectionSet, summary
from smv2d.engine.evaluate import evaluate, evaluate_2d, load_model
from smv2d.engine.train import Trainer
from smv2d.model.mmdet_weights import load_starting_weights

LEARNED = ["model.detector=faster_rcnn", "model.rpn_post_nms_top_n=50", "model.box_batch_size_per_image=16"]


def _metric(table, stage="proposals", classes="class-aware", cls="all", height="all", metric="AP50"):
    t = table[
        (table["stage"] == stage)
        & (table["classes"] == classes)
        & (table["class"] == cls)
        & (table["height"] == height)
    ]
    return float(t[metric].iloc[0])


def _one_view(ignored_boxes, first_score=0.9):
    """Three GT boxes (a 20-px car, a 6-px pedestrian, a 40-px car), detections: the first car exactly, the second
    car with the pedestrian's label, a box on an object that is not evaluable, a false positive."""
    found = DetectionSet(["car", "pedestrian"])
    gt = np.array([[0, 0, 10, 20], [50, 50, 60, 56], [100, 0, 140, 40]])
    det = np.array([[0, 0, 10, 20], [100, 0, 139, 41], [200, 0, 220, 30], [300, 0, 310, 10]])
    scores, labels = np.array([first_score, 0.8, 0.95, 0.6]), np.array([0, 1, 0, 0])
    stages = {"proposals": (det, scores, labels), "detections": (det[:0], scores[:0], labels[:0])}
    found.add_view(gt, np.array([0, 1, 0]), ignored_boxes, np.zeros(len(ignored_boxes)), stages)
    return found.evaluate()


def test_coco_metrics_by_class_and_height_with_ignored_objects():
    table = _one_view(np.array([[200, 0, 220, 30]]))
    # class-aware: car found once of twice (COCO's 101-point precision: 1 up to recall 0.5), pedestrian missed
    assert _metric(table, cls="car") == pytest.approx(51 / 101)
    assert _metric(table, cls="car", metric="recall50") == pytest.approx(0.5)
    assert _metric(table, cls="pedestrian") == 0.0
    assert _metric(table) == pytest.approx(51 / 101 / 2)  # the mean over classes, as COCO
    # by height (heights, not areas): the 20-px car is 16-32, the 40-px car >= 32, the pedestrian < 8
    assert _metric(table, height="16-32") == pytest.approx(1.0)
    assert _metric(table, classes="class-agnostic", height=">=16") == pytest.approx(1.0)
    assert _metric(table, classes="class-agnostic", height="<8", metric="recall50") == 0.0
    assert int(table[(table["class"] == "all") & (table["height"] == "all")]["gt"].iloc[0]) == 3
    # the top-scored box on the non-evaluable object is no false positive; without the ignore it is
    unignored = _one_view(np.zeros((0, 4)))
    assert _metric(unignored, classes="class-agnostic", height=">=16") < 0.8
    # no detections at all: zero where there are GT boxes
    assert _metric(table, stage="detections") == 0.0
    assert summary(table)["proposals"]["class-aware"]["per_class"]["car"]["gt"] == 2


def test_detector_pretraining_iterations_train_the_2d_stage_alone(nuscenes_world, tmp_path):
    cfg = tiny(nuscenes_world, "nuscenes", *LEARNED, "train.max_iters=4", "train.detector_pretrain_iters=2")
    trainer = Trainer(cfg, work_dir=tmp_path / "w", progress=False, device="cpu")
    three_d = [p for n, p in trainer.model.named_parameters() if n.startswith("head.")]
    before = [p.detach().clone() for p in three_d]
    trainer.run(stop_after=2)
    assert all(torch.equal(a, b) for a, b in zip(before, three_d))  # the 3D stage did not run
    trainer.run()
    assert not all(torch.equal(a, b) for a, b in zip(before, three_d))
    records = [json.loads(line) for line in (tmp_path / "w" / "metrics.jsonl").read_text().splitlines()]
    assert [("loss_3d" in r) for r in records] == [False, False, True, True]
    assert all("loss_cls2d" in r for r in records)


def test_a_run_resumes_from_a_checkpoint_of_its_detector_only_iterations(nuscenes_world, tmp_path):
    """A checkpoint written while the 2D detector trains alone (no frame memory yet) resumes, and the resumed run
    ends with the weights of an uninterrupted one."""
    cfg = tiny(
        nuscenes_world,
        "nuscenes",
        *LEARNED,
        "train.max_iters=4",
        "train.detector_pretrain_iters=3",
        "train.checkpoint_interval=2",
        "train.keep_checkpoints=0",
    )
    Trainer(cfg, work_dir=tmp_path / "straight", progress=False, device="cpu").run()
    resumed = Trainer(cfg, work_dir=tmp_path / "resumed", progress=False, device="cpu")
    resumed.load(tmp_path / "straight" / "iter_0000002.pth")  # iteration 2 of the 3 detector-only ones
    assert resumed.iteration == 2
    resumed.run()
    a = torch.load(tmp_path / "straight" / "latest.pth", weights_only=False)["model"]
    b = torch.load(tmp_path / "resumed" / "latest.pth", weights_only=False)["model"]
    for k in a:
        torch.testing.assert_close(a[k], b[k], atol=1e-6, rtol=1e-5, msg=k)


def _cli(argv) -> int:
    from smv2d.cli.app import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    return e.value.code or 0


def _image_stage(world, tmp_path):
    cfg = tiny(world, "nuscenes", *LEARNED, "train.max_iters=2")
    Trainer(cfg, work_dir=tmp_path / "image", progress=False, device="cpu").run()
    return tmp_path / "image" / "latest.pth"


def test_stage_two_reads_the_image_stage_detector_frozen_and_caches_its_boxes(nuscenes_world, tmp_path):
    ckpt = _image_stage(nuscenes_world, tmp_path)
    frozen = [
        f"model.pretrained={ckpt}",
        "model.freeze_image_stage=true",
        "model.freeze_detector2d=true",
        "model.feature_cache_mb=64",
    ]
    cfg = tiny(nuscenes_world, "nuscenes", *LEARNED, "train.max_iters=3", *frozen)
    trainer = Trainer(cfg, work_dir=tmp_path / "stereo", progress=False, device="cpu")
    trained = torch.load(ckpt, weights_only=False)["model"]
    detector = trainer.model.detector2d.state_dict()
    assert all(torch.equal(detector[k], trained[f"detector2d.{k}"]) for k in detector)
    trainer.run()
    after = trainer.model.detector2d.state_dict()
    assert all(torch.equal(after[k], trained[f"detector2d.{k}"]) for k in after)  # frozen: unchanged
    assert not trainer.model.detector2d.training
    cache = trainer.model.detection_cache
    assert cache.misses >= 1 and len(cache.items) >= 1
    # the oracle's proposals on this frozen-detector checkpoint, through the CLI (the frozen detector is replaced)
    stage2 = tmp_path / "stereo" / "latest.pth"
    code = _cli(["eval", "--checkpoint", str(stage2), "--set", "model.detector=oracle", "--out", str(tmp_path / "o")])
    assert code == 0 and (tmp_path / "o" / "metrics_2d.csv").is_file()
    # a detector with other settings does not fit: a clear error naming the file
    other = apply_overrides(cfg, ["model.box_head_dims=32"])
    with pytest.raises(Exception, match="freeze_detector2d"):
        load_starting_weights(Trainer(other, work_dir=tmp_path / "x", progress=False).model, ckpt)


def test_oracle_proposals_on_a_learned_detector_checkpoint(nuscenes_world, tmp_path):
    ckpt = _image_stage(nuscenes_world, tmp_path)
    learned, _, _ = load_model(ckpt)
    oracle, cfg, _ = load_model(ckpt, overrides=["model.detector=oracle"])
    assert cfg.model.detector == "oracle" and getattr(oracle.detector2d, "reads_ground_truth", False)
    images = torch.rand(2, 3, 64, 128)
    a, b = learned.backbone(images), oracle.backbone(images)
    assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)  # the same image stage, stride 32 too
    with pytest.raises(Exception, match="only be swapped"):
        load_model(ckpt, overrides=["model.detector=yolox"])
    out = evaluate(ckpt, out_dir=tmp_path / "oracle", overrides=["model.detector=oracle"], progress=False)
    summary2d = out["detection_2d"]
    # the oracle proposes the GT boxes (5 % jitter): almost every box of at least 16 px is found
    assert summary2d["proposals"]["class-agnostic"][">=16"]["recall50"] > 0.9
    written = json.loads((tmp_path / "oracle" / "metrics_summary.json").read_text())
    assert written["detection_2d"] == summary2d
    assert (tmp_path / "oracle" / "metrics_2d.csv").is_file()
    assert "2D detection" in (tmp_path / "oracle" / "metrics.md").read_text()


def test_eval_2d_alone_scores_raw_detections_and_proposals(nuscenes_world, tmp_path):
    ckpt = _image_stage(nuscenes_world, tmp_path)
    result = evaluate_2d(ckpt, out_dir=tmp_path / "e2d", progress=False)
    for stage in ("proposals", "detections"):
        for classes in ("class-aware", "class-agnostic"):
            entry = result["summary"][stage][classes]
            assert entry["all"]["gt"] > 0 and 0.0 <= entry["all"]["recall50"] <= 1.0
    assert {"provenance", "proposals", "detections"} <= set(
        json.loads((tmp_path / "e2d" / "metrics_2d.json").read_text())
    )


def test_box_score_times_the_proposal_score_ranks_boxes_from_doubtful_proposals_last():
    """model.box_score = 3d_x_2d (ours): the 3D class probability times the proposal's 2D score. A query sure in 3D
    but lifted from a doubtful proposal (2D score 0.1) ranks below a less sure one from a sure proposal."""
    from smv2d.model.head import postprocess

    logits = torch.tensor([[2.0, -9.0], [1.0, -9.0]])  # query 0: p = 0.88, query 1: p = 0.73 (class 0)
    boxes = torch.zeros(2, 10)
    boxes[:, 0] = torch.tensor([1.0, 2.0])  # tell the queries apart by x
    paper = postprocess(logits, boxes, max_boxes=2)
    ours = postprocess(logits, boxes, max_boxes=2, query_scores=torch.tensor([0.1, 0.9]))
    assert paper.centers[0, 0] == 1.0 and ours.centers[0, 0] == 2.0
    assert ours.scores[0] == pytest.approx(torch.sigmoid(torch.tensor(1.0)).item() * 0.9, rel=1e-6)


def test_box_score_reaches_the_detections_of_the_model(nuscenes_world):
    """The model multiplies by the scores of the proposals its per-RoI queries came from (aux scores2d): with an
    untrained Faster R-CNN (2D scores about 0.15) every box score shrinks by about that factor."""
    from smv2d.data.loader import TorchDataset, collate
    from smv2d.data.nuscenes_dataset import NuScenesDataset
    from smv2d.data.synth.nuscenes_writer import VERSION
    from smv2d.model.build import build_model

    batch = collate([TorchDataset(NuScenesDataset(nuscenes_world, VERSION, "synth_train"), (128, 64))[0]])
    out = {}
    for box_score in ("3d", "3d_x_2d"):
        torch.manual_seed(0)
        cfg = tiny(nuscenes_world, "nuscenes", *LEARNED, f"model.box_score={box_score}", "model.query=mono")
        model = build_model(cfg).eval()
        with torch.no_grad():
            out[box_score] = model(batch, None, compute_loss=False)
    s2d = out["3d"]["aux"][0]["scores2d"]
    assert len(s2d) > 0 and float(s2d.max()) < 0.5
    paper, ours = out["3d"]["detections"][0].scores, out["3d_x_2d"]["detections"][0].scores
    assert ours.max() <= paper.max() * float(s2d.max()) + 1e-6
    assert ours.max() >= paper.min() * float(s2d.min()) - 1e-6
