from pathlib import Path

import pytest
import yaml

from ds_registration.config import Config, ConfigError, config_to_dict, load_config

REPO = Path(__file__).resolve().parents[1]


def test_default_yaml_equals_code_defaults():
    with open(REPO / "configs" / "default.yaml") as fh:
        assert yaml.safe_load(fh) == config_to_dict(Config())
    assert load_config(REPO / "configs" / "default.yaml") == Config()


def test_unknown_key_named():
    with pytest.raises(ConfigError, match="matching.sigmaa"):
        load_config({"matching": {"sigmaa": 0.2}})
    with pytest.raises(ConfigError, match="unknown configuration key 'matchng'"):
        load_config({"matchng": {}})


def test_wrong_type_named():
    with pytest.raises(ConfigError, match="matching.sigma must be a number"):
        load_config({"matching": {"sigma": "big"}})
    with pytest.raises(ConfigError, match="preprocess.num_eigenpairs must be an integer"):
        load_config({"preprocess": {"num_eigenpairs": 2.5}})
    with pytest.raises(ConfigError, match=r"matching.schedule\[1\] must be an integer"):
        load_config({"matching": {"schedule": [6, "x"]}})


def test_values_checked():
    with pytest.raises(ConfigError, match="preprocess.eigensolver must be one of"):
        load_config({"preprocess": {"eigensolver": "magic"}})
    with pytest.raises(ConfigError, match="exceeds preprocess.num_eigenpairs"):
        load_config({"refinement": {"k_max": 600}})


def test_yaml_file_and_replace(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("matching:\n  sigma: 0.2\n")
    cfg = load_config(path)
    assert cfg.matching.sigma == 0.2 and cfg.matching.schedule == Config().matching.schedule
    assert cfg.replace(matching={"sigma": 0.3}).matching.sigma == 0.3
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "bad.yaml").write_text("- a\n- b\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(tmp_path / "bad.yaml")


def test_config_is_immutable():
    cfg = Config()
    with pytest.raises(Exception):
        cfg.seed = 3
