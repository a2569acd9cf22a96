"""The temporal-stereo diagnostics of `smv2d eval` on a hand-made frame with known identities and depths."""

import math

import numpy as np
import pandas as pd
import pytest
import torch

from smv2d.engine.diagnostics import auc, headline, roi_records, summarise
from smv2d.model.supervision import matching_nll, matching_targets, oracle_assignment, roi_identities


def _frame():
    """Camera 0 = the ego frame rotated so that the camera looks along ego x (depth = ego x). Four GT objects
    at depths 10, 20, 30, 40 m; objects 0-2 were in the previous frame, object 3 is new; object 2 moves."""
    c2e = torch.tensor([[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 0], [0, 0, 0, 1]])
    centres = torch.tensor([[10.0, 0, 0], [20, 0, 0], [30, 0, 0], [40, 0, 0]])
    item = {
        "current": {"cam_to_ego": c2e[None]},
        "gt": {"centers": centres, "velocities": torch.tensor([[0.0, 0], [0, 0], [3, 0], [0, 0]])},
    }
    # RoIs: one per object plus a false positive (no GT); identities 100..103; previous RoIs: 100, 101, 102
    A = torch.tensor(
        [
            [0.9, 0.0, 0.0, 0.1],  # object 0: right match
            [0.0, 0.2, 0.7, 0.1],  # object 1: matched to object 2's RoI (wrong)
            [0.0, 0.0, 0.8, 0.2],  # object 2: right
            [0.1, 0.1, 0.0, 0.8],  # object 3: new, mostly dummy
            [0.3, 0.3, 0.3, 0.1],
        ]
    )  # false positive
    previous = torch.tensor([100, 101, 102])
    identity = torch.tensor([100, 101, 102, 103, -1])
    gt_index = torch.tensor([0, 1, 2, 3, -1])
    matched = A[:, :-1].argmax(1)
    ego = lambda d: torch.stack([d, torch.zeros_like(d), torch.zeros_like(d)], 1)  # noqa: E731
    aux = {
        "views": torch.zeros(5, dtype=torch.long),
        "identity": identity,
        "gt_index": gt_index,
        "p_mono": ego(torch.tensor([12.0, 25, 27, 44, 5])),
        "p_ref": ego(torch.tensor([10.5, 24, 29, 44, 5])),
        "A": A,
        "matched_identity": previous[matched],
        "identity_in_memory": (identity[:, None] == previous[None]).any(1),
        "history": torch.tensor([True, True, True, False, True]),
        "confidence": torch.tensor([0.9, 0.6, 0.8, 0.0, 0.5]),
        "matched_speed": torch.tensor([0.0, 3.0, 3.0, 0.0, 1.0]),  # predicted speed of the matched previous RoI
        "prior_depth": torch.tensor([11.0, 30, 31, 40, 9]),
        "stereo_depth": torch.tensor([10.2, 29, 30.5, 40, 9]),
        "window": torch.tensor([[9.0, 13], [25, 36], [26, 37], [33, 48], [7, 11]]),
    }
    return aux, item


def test_roi_records_and_summary_on_a_hand_made_frame():
    aux, item = _frame()
    df = roi_records(aux, item, sample=0)
    assert len(df) == 4  # the false positive has no GT
    np.testing.assert_allclose(df["gt_depth"], [10, 20, 30, 40], atol=1e-6)
    assert df["moving"].tolist() == [False, False, True, False]
    s = summarise(df)
    assert s["objects_in_both_frames"] == 3
    assert s["matching_top1_accuracy"] == pytest.approx(2 / 3, abs=1e-4)
    assert s["new_object_dummy_auc"] == 1.0  # the new object has the largest dummy mass
    assert s["history_rate_new_objects"] == 0.0
    # correct history: objects 0 and 2; GT depth inside the window for both
    assert s["window_hit_rate_correct_history"] == 1.0
    rows = {r["subset"]: r for r in s["depth_errors_m"]}
    good = rows["correct history"]
    assert good["RoIs"] == 2
    assert good["median mono"] == pytest.approx(2.5)  # |12-10|, |27-30|
    assert good["median stereo"] == pytest.approx(0.35)  # |10.2-10|, |30.5-30|
    assert good["mean prior"] == pytest.approx(1.0)
    assert rows["correct history, moving"]["RoIs"] == 1 and rows["correct history, static"]["RoIs"] == 1
    assert rows["new objects"]["RoIs"] == 1
    # the gate: stereo is closer for objects 0, 1 (|29-20| = 9 > |25-20|? no: mono closer), 2
    assert s["gate"]["stereo_closer_rate"] == pytest.approx(2 / 3, abs=1e-4)
    assert s["gate"]["mean_c_stereo_closer"] == pytest.approx(0.85)
    assert s["gate"]["mean_c_mono_closer"] == pytest.approx(0.6)
    # speeds as scores for "mono closer" (object 1): GT speeds 0 / 0 / 3 rank it at a tie with object 0 below
    # object 2; the matched previous RoIs' speeds 0 / 3 / 3 rank it at a tie with object 2 above object 0
    assert s["gate"]["auc_gt_speed_mono_closer"] == pytest.approx(0.25)
    assert s["gate"]["auc_matched_speed_mono_closer"] == pytest.approx(0.75)
    h = headline(s)
    assert h["median_depth_err_stereo_correct_history"] == pytest.approx(0.35)


def test_printed_depth_errors_are_whole_in_a_log():
    """Written to a file (a log, CI), the 12-column depth-error table is not cut to rich's 80 columns."""
    import io

    from rich.console import Console

    from smv2d.engine.diagnostics import print_summary

    aux, item = _frame()
    out = io.StringIO()
    print_summary(summarise(roi_records(aux, item, sample=0)), Console(file=out, width=80))
    text = out.getvalue()
    assert "…" not in text.split("Depth errors", 1)[1]
    assert "correct history, moving" in text and "median stereo" in text


def test_the_velocity_link_on_a_hand_made_frame():
    """Predicted velocities of 0 everywhere (what the S-config learns) against the matched displacement: the final
    centres equal the GT ones and the matched previous centres are where the objects were 0.5 s earlier, so the
    displacement is exact for the right matches (objects 0, 2) and the predicted speed tells nothing."""
    aux, item = _frame()
    centres = item["gt"]["centers"]
    aux["centre"] = torch.cat([centres, torch.tensor([[5.0, 0, 0]])])
    aux["velocity"] = torch.zeros(5, 2)
    aux["dt"] = torch.full((5,), 0.5)
    # object 0: static, right match; object 1: matched to object 2's previous centre; object 2: moved 1.5 m in x
    aux["matched_centre"] = torch.tensor([[10.0, 0, 0], [28.5, 0, 0], [28.5, 0, 0], [40, 0, 0], [5, 0, 0]])
    s = summarise(roi_records(aux, item, 0))
    v = s["velocity"]
    # the final centres are the GT ones: the last link of the depth chain (reference -> decoder -> box) is exact
    assert {r["subset"]: r for r in s["depth_errors_m"]}["all RoIs"]["median final"] == pytest.approx(0.0, abs=1e-6)
    assert "median final" not in summarise(roi_records(_frame()[0], item, 0))["depth_errors_m"][0]
    assert v["correct_history_rois"] == 2
    assert v["median_err_predicted_moving"] == pytest.approx(3.0)  # object 2's speed
    assert v["median_err_predicted_static"] == pytest.approx(0.0)
    assert v["median_err_displacement_correct_history_moving"] == pytest.approx(0.0, abs=1e-6)
    assert v["median_err_displacement_correct_history_static"] == pytest.approx(0.0, abs=1e-6)
    assert v["auc_displacement_correct_history_speed_moving"] == 1.0
    assert v["auc_predicted_speed_moving"] == 0.5  # all tied


def test_track_velocity_follows_the_matched_chain():
    """model.track_velocity (ours): displacement / dt, smoothed with the matched RoI's own track velocity where
    that was measured, zero without history."""
    from smv2d.model.memory import track_velocity

    centres = torch.tensor([[13.0, 0, 0], [20, 1, 0], [5, 5, 0]])
    matched = torch.tensor([[10.0, 0, 0], [20, 0, 0], [0, 0, 0]])
    previous = torch.tensor([[0.0, 0], [2, 0], [9, 9]])
    v, known = track_velocity(
        centres,
        matched,
        previous,
        torch.tensor([False, True, True]),
        torch.tensor([True, True, False]),
        dt=0.5,
        alpha=0.5,
    )
    torch.testing.assert_close(v, torch.tensor([[6.0, 0], [1, 1], [0, 0]]))
    assert known.tolist() == [True, True, False]


def test_motion_velocity_picks_what_the_compensation_follows():
    """model.motion_velocity (ours): the memory's compensation velocities are the decoded ones (None: the paper's
    memory), the tracker's where the RoI had history, or its GT object's (the oracle) where it has one."""
    from types import SimpleNamespace

    from smv2d.model.memory import FrameMemory
    from smv2d.model.stereomv2d import ModelOptions, StereoMV2D
    from smv2d.model.supervision import RoITruth

    decoded = torch.tensor([[0.1, 0.0], [0.2, 0.0], [0.3, 0.0]])
    track, known = torch.tensor([[1.0, 0], [2, 0], [3, 0]]), torch.tensor([True, False, True])
    gt_index = torch.tensor([1, -1, 0])
    truth = RoITruth(gt_index, gt_index, velocities=torch.tensor([[5.0, 1.0], [6.0, 2.0]]))

    def pick(mode, noise=0.0):
        model = SimpleNamespace(options=ModelOptions(motion_velocity=mode, oracle_velocity_noise=noise))
        return StereoMV2D._motion_velocities(model, decoded, track, known, truth)

    assert pick("predicted") is None
    torch.testing.assert_close(pick("track"), torch.tensor([[1.0, 0], [0.2, 0], [3, 0]]))
    torch.testing.assert_close(pick("oracle"), torch.tensor([[6.0, 2], [0.2, 0], [5, 1]]))
    torch.manual_seed(0)
    noisy = pick("oracle", noise=1.0)
    assert not torch.allclose(noisy[[0, 2]], torch.tensor([[6.0, 2], [5, 1]])) and torch.equal(noisy[1], decoded[1])
    memory = FrameMemory(*[torch.zeros(3, 3), decoded] + [None] * 8 + [0.0, "s"])
    assert memory.compensation_velocities is decoded
    memory.motion_velocities = pick("oracle")
    torch.testing.assert_close(memory.compensation_velocities, pick("oracle"))


def test_frames_without_memory_do_not_count_in_the_matching_numbers():
    aux, item = _frame()
    first = {k: aux[k] for k in ("views", "identity", "gt_index", "p_mono", "p_ref")}  # a scene start
    df = pd.concat([roi_records(first, item, 0), roi_records(aux, item, 1)], ignore_index=True)
    s = summarise(df)
    assert s["rois_with_gt"] == 8 and s["rois_with_memory"] == 4
    assert s["matching_top1_accuracy"] == pytest.approx(2 / 3, abs=1e-4)


def test_auc_counts_ties_as_half():
    assert auc(np.array([0.1, 0.2, 0.3, 0.4]), np.array([0, 0, 1, 1])) == 1.0
    assert auc(np.array([0.5, 0.5]), np.array([0, 1])) == 0.5
    assert auc(np.array([0.1, 0.2]), np.array([1, 1])) is None


def test_identities_targets_nll_and_oracle():
    boxes = torch.tensor([[0.0, 0, 10, 10], [20, 20, 30, 30], [50, 50, 60, 60]])
    views = torch.tensor([0, 0, 1])
    gt_boxes = [torch.tensor([[0.5, 0, 10, 10.5], [21, 20, 30, 31]]), torch.tensor([[0.0, 0, 5, 5]])]
    gt_index = [torch.tensor([1, 0]), torch.tensor([2])]
    index, ident = roi_identities(boxes, views, gt_boxes, gt_index, torch.tensor([7, 8, 9]))
    assert index.tolist() == [1, 0, -1] and ident.tolist() == [8, 7, -1]
    targets, rows = matching_targets(torch.tensor([7, 8, -1]), torch.tensor([8, 5]))
    assert targets.tolist() == [[False, False, True], [True, False, False], [False, False, False]]
    assert rows.tolist() == [True, True, False]
    A = torch.tensor([[0.1, 0.1, 0.8], [0.5, 0.25, 0.25], [0.3, 0.3, 0.4]])
    assert matching_nll(A, targets, rows).item() == pytest.approx(-(math.log(0.8) + math.log(0.5)) / 2, rel=1e-5)
    oracle = oracle_assignment(torch.tensor([7, 8, -1]), torch.tensor([8, 5]))
    assert oracle.tolist() == [[0, 0, 1], [1, 0, 0], [0, 0, 1]]


def test_the_roi_heading_diagnostic_on_a_hand_made_frame():
    """Ours (model.roi_heading_loss_weight): front / back accuracy of the RoI head against the GT allocentric
    heading, over the RoIs of objects with a front and a back (object 3 here is a symmetric class)."""
    from smv2d.model.roi_heading import ray_azimuth

    aux, item = _frame()
    c2e = item["current"]["cam_to_ego"][0]
    yaws = torch.tensor([0.0, 1.0, -2.0, 0.5])
    item["gt"]["yaws"] = yaws
    alpha = yaws - ray_azimuth(item["gt"]["centers"], c2e.expand(4, 4, 4))
    turn = torch.tensor([0.1, math.pi, 0.3, math.pi])  # object 1 backwards; object 3 backwards but not counted
    pred = torch.stack([(alpha + turn).sin(), (alpha + turn).cos()], dim=-1)
    aux["roi_heading"] = torch.cat([pred, torch.tensor([[0.0, 1.0]])])
    aux["heading_directed"] = torch.tensor([True, True, True, False, False])
    s = summarise(roi_records(aux, item, 0))
    assert s["roi_heading"]["rois"] == 3
    assert s["roi_heading"]["front_back_accuracy"] == pytest.approx(2 / 3, abs=1e-4)
    assert s["roi_heading"]["median_error_rad"] == pytest.approx(0.3, abs=1e-4)
    assert headline(s)["roi_heading_front_back"] == pytest.approx(2 / 3, abs=1e-4)
    assert "roi_heading" not in summarise(roi_records(_frame()[0], item, 0))


def test_the_proposal_link_on_a_hand_made_frame():
    """Two views: view 0 has three GT boxes (one 1 px tall, under the 2-px rule) and two proposals, one on a GT box
    (IoU 0.81) and one on nothing; view 1 has one GT box and no proposal."""
    from smv2d.engine.diagnostics import proposal_counts, proposal_summary

    gt = [torch.tensor([[0.0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 41]]), torch.tensor([[5.0, 5, 15, 15]])]
    aux = {"boxes": torch.tensor([[0.0, 0, 9, 9], [60, 60, 70, 70]]), "views": torch.tensor([0, 0])}
    counts = proposal_counts(aux, {"boxes2d": gt}, min_size=2.0)
    assert counts == dict(views=2, proposals=2, proposals_on_gt=1, gt=4, gt_found=1, gt_min_size=3, gt_min_size_found=1)
    moved = {"boxes": torch.tensor([[0.0, 0, 9, 9]]) + 3, "views": torch.tensor([0])}  # IoU 0.29: not found
    summary = proposal_summary([counts, proposal_counts(moved, {"boxes2d": gt}, min_size=2.0)])
    assert summary == {
        "per_view_mean": 0.75,
        "gt_boxes": 8,
        "recall_iou50": 0.125,
        "recall_iou50_min_size": 0.1667,
        "precision_iou50": 0.3333,
    }
    assert headline({"proposals": summary})["proposal_recall"] == 0.125
    assert proposal_summary([]) == {}


def test_the_ideal_two_view_sweep_gets_static_objects_right_and_moving_ones_as_their_motion_fakes():
    """A camera looking left (ego y) at an object abeam at D = 12 m; the ego drove b = 4 m forward (ego x).
    Static: the sweep finds D. Moving forward by m metres over the frame: the previous view is that of a static
    object at D b / (b - m) (m = 2: 24 m; m = -4, towards the ego's rear: 6 m)."""
    from smv2d.engine.two_view import static_world_depth

    D, b = 12.0, 4.0
    origin, axis, target = np.zeros((3, 3)), np.tile([0.0, 1.0, 0.0], (3, 1)), np.tile([0.0, D, 0.0], (3, 1))
    previous_origin = np.tile([-b, 0.0, 0.0], (3, 1))
    previous_target = np.array([[0.0, D, 0.0], [-2.0, D, 0.0], [4.0, D, 0.0]])
    depth = static_world_depth(origin, axis, target, previous_origin, previous_target)
    np.testing.assert_allclose(depth, [D, D * b / (b - 2.0), D * b / (b + 4.0)], rtol=3e-3)
    # an object that keeps pace with the ego shows no parallax: the sweep runs to its farthest hypothesis
    pace = static_world_depth(origin[:1], axis[:1], target[:1], previous_origin[:1], np.array([[-b, D, 0.0]]))
    assert pace[0] > 100.0


def test_two_view_depth_joins_the_diagnostics_rois_to_the_world(nuscenes_world):
    """On the small synthetic world (exact GT): a static RoI's ideal two-view depth is its GT depth; the
    baseline alignment is NaN at rest and in [0, 1] for moving objects."""
    from smv2d.data.nuscenes_dataset import NuScenesDataset
    from smv2d.engine.two_view import add_two_view_depth
    from smv2d.model.geometry import camera_depth
    from smv2d.model.supervision import identity_hash

    dataset = NuScenesDataset(nuscenes_world, "v1.0-synth", "synth_val")
    rows = []
    for i in range(1, min(len(dataset), 4)):
        sample = dataset[i]
        gt = sample.gt
        for v, index in enumerate(gt.boxes2d_index):
            for g in index:
                c2e = torch.as_tensor(sample.current.cameras[v].cam_to_ego, dtype=torch.float64)
                depth = float(camera_depth(torch.as_tensor(gt.centers[g][None], dtype=torch.float64), c2e[None])[0])
                rows.append(
                    {
                        "sample": i,
                        "camera": v,
                        "identity": identity_hash(gt.instance_ids[g]),
                        "gt_depth": depth,
                        "moving": bool(np.hypot(*gt.velocities[g]) > 0.5),
                        "history": True,
                    }
                )
    out = add_two_view_depth(pd.DataFrame(rows), dataset)
    known = out.dropna(subset=["depth_two_view"])
    static = known[~known["moving"]]
    assert len(static) > 5 and len(known[known["moving"]]) > 0
    np.testing.assert_allclose(static["depth_two_view"], static["gt_depth"], rtol=5e-3)
    assert static["motion_along_baseline"].isna().all()
    assert known[known["moving"]]["motion_along_baseline"].between(0, 1).all()


def test_the_moving_head_and_the_branch_on_a_hand_made_frame():
    """Ours (model.moving_head_loss_weight, stereo_static_only): the head's AUC and calls against the GT motion, and
    the branch's depth on the right matches counting the mono prior where the branch declined the sweep."""
    aux, item = _frame()
    aux["moving_prob"] = torch.tensor([0.1, 0.6, 0.9, 0.2, 0.5])  # object 1 is called moving but stands still
    aux["history"] = torch.tensor([True, True, False, False, True])  # object 2 (moving) declined: mono prior
    s = summarise(roi_records(aux, item, sample=0))
    head = s["moving_head"]
    assert head["auc_moving"] == 1.0  # the moving object has the highest probability
    assert head["called_moving_rate"] == 0.5 and head["recall_moving"] == 1.0
    assert head["false_moving_rate_static"] == pytest.approx(1 / 3, abs=1e-4)
    branch = s["branch"]
    # right matches: objects 0 (stereo 10.2, err 0.2) and 2 (declined: mono 27, err 3); mono errors 2 and 3
    assert branch["correct_match_rois"] == 2 and branch["correct_match_history_rate"] == 0.5
    assert branch["median_depth_err_branch_correct_match"] == pytest.approx(1.6)
    assert branch["median_depth_err_mono_correct_match"] == pytest.approx(2.5)
    assert branch["branch_to_mono_correct_match"] == pytest.approx(0.64)
    # the depth table's "correct history" leaves the declined RoI out
    assert {r["subset"]: r for r in s["depth_errors_m"]}["correct history"]["RoIs"] == 1
    row = headline(s)  # the flat metrics row carries both: every right match and the correct-history subset
    assert row["median_depth_err_branch_right_match"] == pytest.approx(1.6)
    assert row["median_depth_err_mono_right_match"] == pytest.approx(2.5)


def test_moving_targets_and_loss():
    from smv2d.model.moving_head import moving_loss, moving_targets

    velocities = torch.tensor([[0.0, 0.0], [0.3, 0.5], [2.0, 0.0], [float("nan"), 0.0]])
    target, known = moving_targets(velocities, torch.tensor([0, 1, 2, 3, -1]))
    assert target[:3].tolist() == [0.0, 1.0, 1.0] and known.tolist() == [True, True, True, False, False]
    logits = torch.tensor([-10.0, 10.0, 10.0, 0.0, 0.0], requires_grad=True)
    loss = moving_loss(logits, velocities, torch.tensor([0, 1, 2, 3, -1]))
    assert (
        loss.item() < 1e-3
    )  # right and confident on the three known; the NaN velocity and the RoI without GT left out
    loss.backward()
    assert logits.grad[3:].abs().sum() == 0
    assert moving_loss(logits, torch.zeros(0, 2), torch.tensor([-1, -1, -1, -1, -1])).item() == 0.0


def test_the_sweeps_motion_evidence_and_the_moving_head_reading_it():
    from smv2d.model.moving_head import SWEEP_EVIDENCE, MovingHead
    from smv2d.model.rtsm import MOTION_EVIDENCE
    from smv2d.model.rtsm import RoITemporalStereo as RTSM

    depths = torch.tensor([[8.0, 9.0, 10.0, 11.0, 12.0], [8.0, 9.0, 10.0, 11.0, 12.0]])
    # RoI 0: the photometry peaks at the prior (a static object); RoI 1: 2 m beyond it (its own motion)
    zncc = torch.tensor([[0.1, 0.3, 0.9, 0.2, 0.0], [0.0, 0.1, 0.2, 0.4, 0.8]])
    d_prior, d_mono, d_stereo = torch.tensor([10.2, 10.0]), torch.tensor([10.0, 12.0]), torch.tensor([10.0, 11.0])
    e = RTSM.motion_evidence(zncc, depths, d_prior, d_mono, d_stereo)
    assert e.shape == (2, MOTION_EVIDENCE)
    expected = [
        [0.9, 0.9, math.log(10.0 / 10.2), math.log(10.2 / 10.0), 0.0],
        [0.2, 0.8, math.log(12.0 / 10.0), math.log(10.0 / 12.0), math.log(11.0 / 12.0)],
    ]
    assert torch.allclose(e, torch.tensor(expected), atol=1e-6)
    assert RTSM.motion_evidence(None, depths, d_prior, None, d_stereo).abs().sum() == 0  # nothing to say: zeros
    head = MovingHead(8, sweep=True)
    embedding, position, displacement = torch.zeros(2, 8), torch.zeros(2, 3), torch.zeros(2, 2)
    evidence = torch.cat([e, torch.zeros(2, SWEEP_EVIDENCE - MOTION_EVIDENCE)], dim=1)
    matched = torch.tensor([True, False])
    with_evidence = head(embedding, position, displacement, matched, evidence=evidence)
    without = head(embedding, position, displacement, matched)
    assert with_evidence[0] != without[0]  # a matched RoI's evidence reaches the logit ...
    assert with_evidence[1] == without[1]  # ... an unmatched one's does not
