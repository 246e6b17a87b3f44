from pathlib import Path

import pytest
import yaml

from ml.config import Params, ParamsError, load_params, parse_params, with_overrides

REPO_PARAMS = Path(__file__).resolve().parents[2] / "params.yaml"


def test_repository_params_file_holds_exactly_the_defaults():
    assert load_params(REPO_PARAMS) == Params()


def test_unknown_key_is_named():
    with pytest.raises(ParamsError, match=r"train\.learning_rate: unknown key"):
        parse_params({"train": {"learning_rate": 0.1}})


def test_a_retired_key_left_off_is_dropped_and_one_set_is_refused_with_its_replacement():
    assert parse_params({"learn": {"scene_paste_p": 0.0, "lr": 0.02}}).learn.lr == 0.02
    with pytest.raises(ParamsError, match=r"learn\.scene_paste_p: removed \(learn\.scene_p"):
        parse_params({"learn": {"scene_paste_p": 0.5}})
    # a workspace written before learning without forgetting was deleted still loads
    old = {"learn": {"distill_weight": 0.0, "distill_temperature": 2.0}}
    assert parse_params(old).learn == parse_params({}).learn
    with pytest.raises(ParamsError, match=r"learn\.distill_weight: removed"):
        parse_params({"learn": {"distill_weight": 1.0}})


def test_wrong_type_is_named():
    with pytest.raises(ParamsError, match=r"train\.batch_size: Input should be a valid integer"):
        parse_params({"train": {"batch_size": "four"}})


def test_out_of_range_value_is_named():
    with pytest.raises(ParamsError, match=r"train\.time_budget_s: Input should be greater than 0"):
        parse_params({"train": {"time_budget_s": -5}})


def test_cell_settings_are_checked_and_name_the_model():
    with pytest.raises(ParamsError, match=r"^params.yaml: registry.model_per_cell needs workspace.cell"):
        parse_params({"registry": {"model_per_cell": True}})
    with pytest.raises(ParamsError, match=r"workspace\.cell: String should match pattern"):
        parse_params({"workspace": {"cell": "cell/a"}})
    assert parse_params({"workspace": {"cell": "a"}}).detector_model == "objreg-detector"
    own = parse_params({"workspace": {"cell": "a"}, "registry": {"model_per_cell": True}})
    assert own.detector_model == "objreg-detector-a"


def test_integers_are_accepted_for_floats():
    assert parse_params({"train": {"lr": 1}}).train.lr == 1.0


def test_invalid_yaml_names_the_line(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("train:\n  lr: [1\n")
    with pytest.raises(ParamsError, match="not valid YAML at line"):
        load_params(path)


def test_missing_file_says_what_to_do(tmp_path):
    with pytest.raises(ParamsError, match="objreg init"):
        load_params(tmp_path / "params.yaml")


def test_top_level_must_be_a_mapping(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text("- a\n- b\n")
    with pytest.raises(ParamsError, match="mapping of sections"):
        load_params(path)


def test_defaults_round_trip_through_yaml(tmp_path):
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(Params().model_dump()))
    assert load_params(path) == Params()


def test_overrides_are_validated():
    params = with_overrides(Params(), {"train": {"time_budget_s": 60.0}})
    assert params.train.time_budget_s == 60.0
    with pytest.raises(ParamsError, match="unknown section"):
        with_overrides(Params(), {"nope": {}})
    with pytest.raises(ParamsError, match=r"train\.time_budget_s"):
        with_overrides(Params(), {"train": {"time_budget_s": 0}})


def test_packaged_weights_for_a_backbone_without_a_package_are_named():
    with pytest.raises(ParamsError, match=r"model: .*no package ships ImageNet weights for mobilenet"):
        parse_params({"model": {"backbone": "mobilenet_v3_large_fpn"}})  # backbone_weights: imagenet
    scratch = parse_params({"model": {"backbone": "mobilenet_v3_large_fpn", "backbone_weights": None}})
    assert scratch.model.backbone_weights is None
