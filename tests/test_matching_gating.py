"""MASM's Sinkhorn (eq. 8) and the confidence gate (eq. 16-20) on constructed cases."""

import pytest
import torch

from smv2d.model.gating import ConfidenceGate, association_statistics, fuse
from smv2d.model.masm import log_sinkhorn, released_sinkhorn


@pytest.mark.parametrize("M, Mp", [(5, 4), (30, 25), (3, 10), (12, 3), (1, 1)])
def test_sinkhorn_rows_sum_to_one_and_real_columns_to_at_most_one(M, Mp):
    g = torch.Generator().manual_seed(M * 100 + Mp)
    A = log_sinkhorn(torch.randn(M, Mp + 1, generator=g) * 3, torch.tensor(0.0), 20)
    torch.testing.assert_close(A.sum(dim=1), torch.ones(M), atol=1e-5, rtol=0)
    assert float(A[:, :Mp].sum(dim=0).max()) <= 1 + 1e-5
    assert (A >= 0).all()


def test_a_new_objects_mass_goes_to_the_dummy_column():
    # current 0 and 1 look like previous 0 and 1; current 2 is new (similar to nothing)
    S = torch.tensor([[8.0, 0.0, 0.0], [0.0, 8.0, 0.0], [0.0, 0.0, 0.0]])
    A = log_sinkhorn(S, torch.tensor(0.0), 20)
    assert A[0, 0] > 0.9 and A[1, 1] > 0.9
    assert A[2, 2] > 0.9 and A[2, :2].sum() < 0.1


def test_released_sinkhorn_keeps_the_row_and_column_constraints():
    A = released_sinkhorn(torch.randn(6, 5) * 2, temperature=0.25)
    torch.testing.assert_close(A.sum(1), torch.ones(6), atol=1e-5, rtol=0)
    assert float(A.min()) >= 0.05 / 5 - 1e-7  # the 5 % uniform mix


def test_statistics():
    A = torch.tensor([[0.7, 0.2, 0.1], [0.0, 0.0, 1.0]])
    s = association_statistics(A, 1e-6)
    torch.testing.assert_close(s["rho_real"], torch.tensor([0.9, 0.0]))
    torch.testing.assert_close(s["gap"], torch.tensor([0.5, 0.0]))
    torch.testing.assert_close(s["rho_max"], torch.tensor([0.7, 0.0]))
    expected_h = -(0.7 * torch.log(torch.tensor(0.7 + 1e-6)) + 0.2 * torch.log(torch.tensor(0.2 + 1e-6)))
    assert float(s["entropy"][0]) == pytest.approx(float(expected_h), abs=1e-6)


@pytest.mark.parametrize("fusion", ["statistic", "avg", "attn"])
@pytest.mark.parametrize("clamp", [False, True])
def test_gate_is_exactly_zero_without_real_mass(fusion, clamp):
    torch.manual_seed(0)
    gate = ConfidenceGate(8, 8, fusion, clamp=clamp)
    A = torch.tensor([[0.6, 0.3, 0.1], [0.0, 0.0, 1.0], [5e-7, 4e-7, 1 - 9e-7]])
    out = gate(A, torch.randn(3, 8, 7, 7), torch.randn(2, 8, 7, 7), torch.randn(3, 8), torch.randn(2, 8))
    c = out["confidence"]
    assert c[1] == 0.0 and c[2] == 0.0  # rho_real <= eps: the monocular prior (eq. 20)
    assert 0.0 < c[0] < 1.0
    p_stereo, p_mono = torch.ones(3, 3), torch.zeros(3, 3)
    torch.testing.assert_close(fuse(p_stereo, p_mono, c)[1:], torch.zeros(2, 3))  # eq. 16


def test_the_gate_reads_the_sweep_statistics_only_when_asked():
    """gate_stereo_confidence (ours): two RoIs with the same match but a peaked / a flat depth distribution get
    different confidences; the paper's gate cannot tell them apart."""
    torch.manual_seed(0)
    A = torch.tensor([[0.7, 0.2, 0.1], [0.7, 0.2, 0.1]])
    feats, prev = torch.randn(1, 8, 7, 7).expand(2, 8, 7, 7), torch.randn(2, 8, 7, 7)
    emb, prev_emb = torch.randn(1, 8).expand(2, 8), torch.randn(2, 8)
    sweep = torch.tensor([[0.9, 0.1, 0.4, 0.0], [0.125, 1.0, 0.4, 0.5]])  # peak, entropy, log-width, disagreement
    paper = ConfidenceGate(8, 8, "statistic")(A, feats, prev, emb, prev_emb, sweep=sweep)["confidence"]
    assert paper[0] == paper[1]
    ours = ConfidenceGate(8, 8, "statistic", sweep_statistics=True)
    assert ours.mlp[0].in_features == 9
    c = ours(A, feats, prev, emb, prev_emb, sweep=sweep)["confidence"]
    assert c[0] != c[1] and bool(((c > 0) & (c < 1)).all())


def test_the_gate_reads_the_matched_objects_speed_only_when_asked():
    """gate_motion (ours): two RoIs alike in everything but the speed of the object each is matched to get
    different confidences; without the switch (the paper) the same."""
    torch.manual_seed(0)
    A = torch.tensor([[0.7, 0.2, 0.1], [0.2, 0.7, 0.1]])
    feats, prev = torch.randn(1, 8, 7, 7).expand(2, 8, 7, 7), torch.randn(1, 8, 7, 7).expand(2, 8, 7, 7)
    emb, prev_emb = torch.randn(1, 8).expand(2, 8), torch.randn(1, 8).expand(2, 8)
    velocities = torch.tensor([[0.0, 0.0], [6.0, 8.0]])  # the first previous object parked, the second at 10 m/s
    paper = ConfidenceGate(8, 8, "statistic")(A, feats, prev, emb, prev_emb, previous_velocities=velocities)[
        "confidence"
    ]
    assert torch.allclose(paper[0], paper[1])
    ours = ConfidenceGate(8, 8, "statistic", motion=True)
    assert ours.mlp[0].in_features == 6
    c = ours(A, feats, prev, emb, prev_emb, previous_velocities=velocities)["confidence"]
    assert not torch.allclose(c[0], c[1]) and bool(((c > 0) & (c < 1)).all())


def test_the_distance_term_matches_identical_looking_objects_by_where_they_are():
    """matching_distance (ours): three previous objects with the same embedding; the current RoIs' mono priors
    lie near one each, so with the centre-distance term every row's top-1 is its own object."""
    from smv2d.model.masm import MotionAwareSoftMatching
    from smv2d.model.memory import FrameMemory

    torch.manual_seed(0)
    centres = torch.tensor([[10.0, 0.0, 0.5], [14.0, 3.0, 0.5], [20.0, -4.0, 0.5]])
    n = len(centres)
    memory = FrameMemory(
        centres,
        torch.zeros(n, 2),
        torch.ones(n, 16),
        torch.zeros(n, 8, 7, 7),
        torch.eye(4).repeat(n, 1, 1),
        torch.eye(4).repeat(n, 1, 1),
        torch.zeros(n, 4),
        torch.zeros(n, dtype=torch.long),
        (64, 32),
        torch.eye(4),
        0.0,
        "s",
    )
    current = centres[[2, 0, 1]] + torch.tensor([0.8, -0.6, 0.0])  # shuffled, each off by 1 m
    embeddings = torch.ones(3, 16)
    top1 = {}
    for distance in (False, True):
        masm = MotionAwareSoftMatching(8, 16, current_position=True, distance_cost=distance)
        A = masm(embeddings, memory, torch.eye(4), 0.5, current)["A"]
        top1[distance] = A[:, :-1].argmax(dim=1).tolist()
    assert top1[True] == [2, 0, 1]
    assert top1[False] != [2, 0, 1]  # an untrained position embedding cannot tell them apart
