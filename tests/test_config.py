import dataclasses
import typing

import pytest

from smv2d.config import (
    PRESETS,
    SECTIONS,
    ExperimentConfig,
    apply_overrides,
    dump,
    field_docs,
    from_toml,
    load,
    resolve,
    set_fields,
    to_dict,
    to_toml,
)
from smv2d.errors import ConfigError


@pytest.mark.parametrize("name", list(PRESETS))
@pytest.mark.parametrize("comments", [True, False])
def test_dump_load_dump_is_byte_identical(name, comments):
    text = to_toml(PRESETS[name], comments=comments)
    loaded = from_toml(text)
    assert loaded == PRESETS[name]
    assert to_toml(loaded, comments=comments) == text


def test_dump_writes_file_that_loads_back(tmp_path):
    cfg = apply_overrides(PRESETS["synth-cpu"], ["model.fusion=attn"])
    path = dump(cfg, tmp_path / "sub" / "cfg.toml")
    assert load(path) == cfg
    assert resolve(str(path)) == cfg
    assert not [p for p in path.parent.iterdir() if p.name.endswith(".tmp")]


def test_every_field_has_a_docstring():
    for cls in [ExperimentConfig, *SECTIONS.values()]:
        names = {f.name for f in dataclasses.fields(cls)} - set(SECTIONS)
        assert names <= set(field_docs(cls)), f"{cls.__name__}: undocumented {names - set(field_docs(cls))}"


def test_unknown_key_lists_valid_keys_of_its_section():
    with pytest.raises(ConfigError) as e:
        from_toml("[model]\nnope = 1\n", "x.toml")
    msg = str(e.value)
    assert msg.startswith("x.toml: unknown key model.nope")
    for key in ("fusion", "matching", "stereo_region", "query", "backbone"):
        assert key in msg


def test_unknown_top_level_key_and_section_not_a_table():
    with pytest.raises(ConfigError, match="valid keys: name, data, model, train, eval"):
        from_toml("modle = 1\n")
    with pytest.raises(ConfigError, match=r"\[model\] must be a table"):
        from_toml("model = 1\n")


@pytest.mark.parametrize(
    "text, expected",
    [
        ('[model]\nstereo_depths = "eight"\n', r"model.stereo_depths: expected int, got 'eight' \(str\)"),
        ("[model]\nstereo_depths = 8.0\n", r"model.stereo_depths: expected int"),
        ('[model]\nfusion = "max"\n', r'model.fusion: expected one of "statistic", "avg", "attn"'),
        ("[model]\ndetach_matching = 1\n", r"model.detach_matching: expected bool"),
        ("[data]\nimage_size = [704]\n", r"data.image_size: expected list of 2 int"),
        ('[data]\nimage_size = [704, "256"]\n', r"data.image_size\[1\]: expected int"),
        ('[train]\nlr = "fast"\n', r"train.lr: expected float"),
        ("name = 3\n", r"name: expected str"),
    ],
)
def test_wrong_type_names_field_and_expected_type(text, expected):
    with pytest.raises(ConfigError, match=expected):
        from_toml(text)


def test_int_widens_to_float_and_missing_keys_take_defaults():
    cfg = from_toml('name = "mine"\n[train]\nlr = 1\n')
    assert cfg.train.lr == 1.0 and isinstance(cfg.train.lr, float)
    assert cfg.model == ExperimentConfig().model and cfg.name == "mine"


def test_invalid_toml_names_source():
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        from_toml("[model\n", "bad.toml")


def test_missing_file():
    with pytest.raises(ConfigError, match="config file not found"):
        load("/nonexistent/cfg.toml")


@pytest.mark.parametrize(
    "override, field, value",
    [
        ("model.fusion=avg", "model.fusion", "avg"),
        ("model.stereo_depths=16", "model.stereo_depths", 16),
        ("model.stereo_alpha=1.5", "model.stereo_alpha", 1.5),
        ("train.lr=1e-3", "train.lr", 1e-3),
        ("train.lr=1", "train.lr", 1.0),
        ("model.detach_matching=true", "model.detach_matching", True),
        ("model.frozen_bn=no", "model.frozen_bn", False),
        ("data.image_size=704x256", "data.image_size", (704, 256)),
        ("data.image_size=[1600, 640]", "data.image_size", (1600, 640)),
        ("model.pe_depth_range=1,60", "model.pe_depth_range", (1.0, 60.0)),
        ("data.version='v1.0-mini'", "data.version", "v1.0-mini"),
        ("data.version=1.0", "data.version", "1.0"),
        ("data.dataroot=/data/nuscenes", "data.dataroot", "/data/nuscenes"),
        ("name=my-run", "name", "my-run"),
    ],
)
def test_override_coercion(override, field, value):
    cfg = apply_overrides(PRESETS["stereomv2d-s-r50"], [override])
    obj = cfg
    for part in field.split("."):
        obj = getattr(obj, part)
    assert obj == value and type(obj) is type(value)


@pytest.mark.parametrize(
    "override, expected",
    [
        ("model.fusion", "must look like section.field=value"),
        ("modle.fusion=avg", "unknown section 'modle'.*valid sections: data, model, train, eval"),
        ("model.nope=1", "unknown key model.nope; valid keys of \\[model\\]: backbone"),
        ("fusion=avg", "must be section.field"),
        ("model.fusion=max", 'expected one of "statistic", "avg", "attn"'),
        ("model.stereo_depths=many", "cannot read 'many' as int"),
        ("model.detach_matching=maybe", "cannot read 'maybe' as bool"),
        ("data.image_size=700x256", "positive multiples of 32"),
        ("model.stereo_alpha=1.0", "must be > 1"),
        ("model.num_heads=3", "not divisible by num_heads"),
        ("train.epochs=0", "set epochs > 0 or train.max_iters > 0"),
        ("name=a b", "only letters, digits"),
        ("model.fpn_strides=8,32", "must contain model.feature_stride \\(16\\)"),
        ("model.fpn_strides=16,64", "must be distinct FPN strides"),
    ],
)
def test_override_errors(override, expected):
    with pytest.raises(ConfigError, match=expected):
        apply_overrides(PRESETS["stereomv2d-s-r50"], [override])


def test_overrides_apply_in_order():
    cfg = apply_overrides(PRESETS["synth-cpu"], ["model.fusion=avg", "model.fusion=attn"])
    assert cfg.model.fusion == "attn"


# The ablation axes and further axes (docs/design.md#ablation-axes-are-config-fields): each is a field that takes
# each listed value.
AXES = {
    "model.query": ["fixed", "mono", "stereo", "mixed"],
    "model.num_fixed_queries": [300, 900, 1500],
    "model.fusion": ["avg", "attn", "statistic"],
    "model.matching": ["appearance", "motion2d", "motion3d"],
    "model.stereo_region": ["center", "roi"],
    "model.detector": ["faster_rcnn", "yolox", "oracle"],
    "data.image_size": [(704, 256), (1600, 640), (1408, 512)],
    "model.decoder_frames": ["S", "T"],
    "model.backbone": ["resnet18", "resnet34", "resnet50", "resnet101"],
    "model.stereo_depths": [4, 8, 16],
    "model.stereo_alpha": [1.1, 1.2, 1.5],
    "model.sinkhorn_iters": [5, 20, 100],
    "model.stereo_regularizer": ["cnn3d", "mlp"],
    "model.detach_matching": [False, True],
    "model.sinkhorn_mode": ["entropic", "released"],
    "model.stereo_depth_readout": ["argmax", "expectation"],
    "model.stereo_prior": ["weighted", "topk", "argmax"],
    "model.gate_clamp": [False, True],
}


@pytest.mark.parametrize("key", list(AXES))
def test_every_ablation_axis_is_a_field(key):
    section, name = key.split(".")
    tp = typing.get_type_hints(SECTIONS[section])[name]
    if typing.get_origin(tp) is typing.Literal:
        assert set(typing.get_args(tp)) == {v for v in AXES[key]}, "the field admits exactly the listed values"
    for value in AXES[key]:
        cfg = set_fields(PRESETS["stereomv2d-s-r50"], {key: value})
        assert getattr(getattr(cfg, section), name) == value


def test_paper_defaults():
    cfg = PRESETS["stereomv2d-s-r50"]
    assert cfg == ExperimentConfig(name="stereomv2d-s-r50")  # the schema's defaults (tests/test_paper_presets.py)
    m = cfg.model
    assert (m.backbone, m.roi_size, m.decoder_layers, m.eps) == ("resnet50", 7, 6, 1e-6)
    assert (m.loss_cls3d_weight, m.loss_reg3d_weight) == (0.2, 0.025)
    assert (m.query, m.fusion, m.matching, m.stereo_region, m.decoder_frames) == (
        "mixed",
        "statistic",
        "motion3d",
        "roi",
        "S",
    )
    assert (
        m.proposal_score_thr,
        m.max_proposals_per_view,
        m.proposal_nms_iou,
        m.min_proposal_size,
        m.gt_complement_iou,
    ) == (0.05, 75, 0.6, 8.0, 0.4)
    assert (cfg.train.lr, cfg.train.weight_decay) == (2e-4, 0.01)
    assert cfg.data.image_size == (1408, 512)
    assert not any([m.detach_matching, m.gate_clamp]) and m.sinkhorn_mode == "entropic"


def _diff(a, b):
    da, db = to_dict(a), to_dict(b)
    return {f"{s}.{k}" for s in SECTIONS for k in da[s] if da[s][k] != db[s][k]}


def test_presets_are_small_diffs_of_the_base():
    base = PRESETS["stereomv2d-s-r50"]
    assert _diff(base, PRESETS["stereomv2d-t-r50"]) == {"model.decoder_frames", "data.image_size"}
    assert PRESETS["stereomv2d-t-r50"].data.image_size == (1600, 640)
    av2 = PRESETS["stereomv2d-t-r50-av2"]
    assert (av2.data.dataset, av2.data.image_size, av2.train.epochs) == ("av2", (960, 640), 6)
    released = PRESETS["stereomv2d-s-r50-released"]
    assert released.model.detach_matching and released.model.stereo_regularizer == "mlp"
    cpu = PRESETS["synth-cpu"]
    assert cpu.data.dataset == "synth" and cpu.model.backbone == "resnet18" and not cpu.train.amp


def test_resolve_unknown():
    with pytest.raises(ConfigError, match="neither a preset.*synth-cpu"):
        resolve("nope")


def test_the_stereo_preset_is_its_image_stage_plus_the_3d_stage_on_those_weights_frozen():
    from smv2d.ablation.runner import config_diff

    image, stereo = PRESETS["synth-cpu-image"], PRESETS["synth-cpu-stereo"]
    assert sorted(config_diff(image, stereo)) == sorted(
        [
            "name=synth-cpu-stereo",
            "model.query=mixed",
            "model.pretrained=work_dirs/synth-cpu-image/latest.pth",
            "model.freeze_image_stage=true",
            "model.freeze_detector2d=true",  # its Faster R-CNN proposes, frozen with it
            "model.feature_cache_mb=1024",
            "train.detector_pretrain_iters=0",  # the detector was trained in stage 1
        ]
    )
    assert image.model.stereo_isolated and image.model.stereo_static_only and image.model.moving_head_loss_weight > 0
    # apart from the branch's switches, stage 1 is synth-cpu with mono queries
    assert all(
        o.startswith(("name=", "model.query=", "model.moving_head", "model.stereo_", "train.detector_pretrain_iters="))
        for o in config_diff(PRESETS["synth-cpu"], image)
    )
