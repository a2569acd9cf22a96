"""The model's named stages: the query generator chosen once by build_model, the oracle modules swapped in for the
link they replace, retired switches, checkpoints of the earlier layout and the paper's hyperparameters reaching
the modules they set."""

import pytest
import torch
from test_model import tiny_config as tiny

from smv2d.config import PRESETS, apply_overrides, from_dict, to_dict
from smv2d.config.schema import RETIRED_FIELDS
from smv2d.engine.checkpoint import upgrade_checkpoint
from smv2d.errors import ConfigError
from smv2d.model.build import build_model
from smv2d.model.detector2d import OracleDetector
from smv2d.model.masm import MotionAwareSoftMatching
from smv2d.model.memory import FrameMemory
from smv2d.model.moving_head import MovingHead
from smv2d.model.oracles import OracleMatching, OracleMovingHead, OraclePriorStereo
from smv2d.model.queries import QUERY_STRATEGIES, FixedQueries, RoIQueries, query_strategy
from smv2d.model.rtsm import RoITemporalStereo
from smv2d.model.supervision import RoITruth


@pytest.mark.parametrize("query", list(QUERY_STRATEGIES))
def test_the_query_strategy_is_chosen_once_as_a_module(query):
    model = build_model(tiny(**{"model.query": query}))
    strategy = query_strategy(query)
    assert isinstance(model.queries, FixedQueries if query == "fixed" else RoIQueries)
    assert model.queries.strategy == strategy
    assert model.uses_history == strategy.reads_history  # the S-config: only the stereo strategies read the memory
    with pytest.raises(ConfigError, match="model.query 'dense' is unknown; valid: fixed, mono, stereo, mixed"):
        query_strategy("dense")


def test_roi_queries_place_each_reference_where_their_strategy_says():
    p_mono, p_stereo = (
        torch.tensor([[10.0, 0.0, 0.0], [20.0, 5.0, 0.0]]),
        torch.tensor([[12.0, 0.0, 0.0], [20.0, 5.0, 0.0]]),
    )
    confidence = torch.tensor([0.25, 0.0])
    ref = {
        s: RoIQueries(s, 8, (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)).reference_point(p_mono, p_stereo, confidence)
        for s in ("mono", "stereo", "mixed")
    }
    assert torch.equal(ref["mono"], p_mono) and torch.equal(ref["stereo"], p_stereo)
    torch.testing.assert_close(ref["mixed"], torch.tensor([[10.5, 0.0, 0.0], [20.0, 5.0, 0.0]]))  # eq. 16


def test_an_isolated_mixed_reference_passes_the_detection_gradient_to_the_mono_prior_only():
    p_mono = torch.tensor([[10.0, 0.0, 0.0]], requires_grad=True)
    p_stereo = torch.tensor([[12.0, 0.0, 0.0]], requires_grad=True)
    confidence = torch.tensor([0.5], requires_grad=True)
    queries = RoIQueries("mixed", 8, (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), isolated=True)
    p_ref = queries.reference_point(p_mono, p_stereo, confidence)
    torch.testing.assert_close(p_ref.detach(), torch.tensor([[11.0, 0.0, 0.0]]))  # the forward is eq. 16's
    p_ref.sum().backward()
    assert p_mono.grad.abs().sum() > 0 and p_stereo.grad is None and confidence.grad is None


@pytest.mark.parametrize(
    "switch, expected, replaced",
    [
        ("model.oracle_matching", OracleMatching, MotionAwareSoftMatching),
        ("model.oracle_prior_noise", OraclePriorStereo, RoITemporalStereo),
        ("model.oracle_moving", OracleMovingHead, MovingHead),
    ],
)
def test_oracles_are_modules_swapped_in_with_the_parameters_of_the_module_they_replace(switch, expected, replaced):
    extra = {"model.moving_head_loss_weight": 1.0} if switch == "model.oracle_moving" else {}
    value = 0.1 if switch == "model.oracle_prior_noise" else True
    torch.manual_seed(0)
    plain = build_model(tiny(**extra))
    torch.manual_seed(0)
    oracle = build_model(tiny(**extra, **{switch: value}))
    module = {"model.oracle_matching": "masm", "model.oracle_prior_noise": "rtsm", "model.oracle_moving": "moving_head"}
    name = module[switch]
    assert isinstance(getattr(oracle, name), expected) and type(getattr(plain, name)) is replaced
    assert list(plain.state_dict()) == list(oracle.state_dict())  # checkpoints of both load into either
    assert all(torch.equal(a, b) for a, b in zip(plain.state_dict().values(), oracle.state_dict().values()))


def test_the_oracle_detector_says_it_reads_the_ground_truth_and_the_learned_ones_do_not():
    assert OracleDetector(10).reads_ground_truth
    assert not build_model(tiny(**{"model.detector": "yolox"})).detector2d.reads_ground_truth


def test_oracle_matching_assigns_by_identity_and_is_not_trained():
    masm = OracleMatching(8, 8)
    n = 3
    memory = FrameMemory(
        torch.zeros(n, 3),
        torch.zeros(n, 2),
        torch.zeros(n, 8),
        torch.zeros(n, 8, 7, 7),
        torch.eye(4).repeat(n, 1, 1),
        torch.eye(4).repeat(n, 1, 1),
        torch.zeros(n, 4),
        torch.zeros(n, dtype=torch.long),
        (64, 32),
        torch.eye(4),
        0.0,
        "s",
        identities=torch.tensor([7, 8, 9]),
    )
    truth = RoITruth(torch.tensor([0, 1]), torch.tensor([9, 5]))
    A = masm(torch.zeros(2, 8), memory, torch.eye(4), 0.5, truth=truth)["A"]
    assert torch.equal(A, torch.tensor([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]))  # 9 matched, 5 is new
    assert not masm.trainable and MotionAwareSoftMatching(8, 8).trainable


@pytest.mark.parametrize(
    "key, value",
    [
        ("model.gate_context", True),
        ("model.reference_dropout", 0.3),
        ("model.query_reference_source", True),
        ("model.isolated_mono_gradient", "mono_rois"),
    ],
)
def test_a_retired_switch_is_one_line_naming_it_and_its_negative_result(key, value):
    name = key.split(".")[1]
    with pytest.raises(ConfigError, match=f"{key} was retired .*negative-results.md#{name}$"):
        apply_overrides(PRESETS["synth-cpu"], [f"{key}={value}"])
    data = to_dict(PRESETS["synth-cpu"])
    data["model"][name] = value
    with pytest.raises(ConfigError, match=f"{key} was retired"):
        from_dict(data)
    data["model"][name] = RETIRED_FIELDS[key][0]  # an old config at today's behaviour still loads
    assert from_dict(data) == PRESETS["synth-cpu"]


def test_the_retired_peak_readout_is_one_line_naming_its_negative_result():
    with pytest.raises(ConfigError, match="stereo_depth_readout = 'peak' was retired .*#stereo_depth_readout-peak$"):
        apply_overrides(PRESETS["synth-cpu"], ["model.stereo_depth_readout=peak"])


def test_a_checkpoint_of_the_earlier_layout_loads_through_the_key_map():
    torch.manual_seed(0)
    for query in ("mixed", "fixed"):
        model = build_model(tiny(**{"model.query": query}))
        state = model.state_dict()
        legacy = {}
        for key, value in state.items():  # the layout up to 44de846
            key = key.replace("queries.content.", "query_content.")
            key = {"queries.reference": "fixed_reference", "queries.content": "fixed_content"}.get(key, key)
            legacy[key] = value
        if query == "fixed":  # fixed models carried an unused query-content layer too
            legacy["query_content.weight"], legacy["query_content.bias"] = torch.zeros(32, 32), torch.zeros(32)
        config = to_dict(model_cfg := tiny(**{"model.query": query}))
        config["model"].update(
            gate_context=False, reference_dropout=0.0, query_reference_source=False, isolated_mono_gradient="all"
        )
        upgraded = upgrade_checkpoint({"model": legacy, "config": config})
        assert from_dict(upgraded["config"]) == model_cfg
        fresh = build_model(model_cfg)
        assert fresh.load_state_dict(upgraded["model"], strict=True)
        assert all(torch.equal(a, b) for a, b in zip(fresh.state_dict().values(), state.values()))


def test_the_paper_hyperparameters_reach_the_modules_they_set():
    """The fields no preset or ablation sets: each reaches its module."""
    cfg = tiny(
        **{
            "model.query": "mixed",
            "model.fusion": "attn",
            "model.attn_top_k": 2,
            "model.gate_hidden_dims": 16,
            "model.decoder_frames": "T",
            "model.decoder_prev_rois": 2,
            "model.code_weights": tuple([0.5] * 10),
            "model.loss_cls3d_weight": 3.0,
            "model.loss_reg3d_weight": 0.5,
            "model.max_boxes_per_sample": 50,
            "model.pe_depth_range": (2.0, 40.0),
            "model.eps": 1e-5,
        }
    )
    model = build_model(cfg)
    assert model.gate.top_k == 2 and model.gate.mlp[0].out_features == 16
    assert model.options.decoder_prev_rois == 2 and model.options.max_boxes == 50
    assert torch.equal(model.loss.code_weights, torch.full((10,), 0.5))
    assert (model.loss.cls_weight, model.loss.reg_weight) == (3.0, 0.5)
    depths = model.roi_features.position_embedding.depths
    assert depths[0] >= 2.0 and depths[-1] <= 40.0 + 1e-4 and model.rtsm.eps == 1e-5
