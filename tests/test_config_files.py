"""Every configuration file shipped in the repository loads and validates, and the
effective configuration round-trips through --print-config's YAML."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from monoslam.filters.configuration import ConfigError
from monoslam.tools.config import config_from_mapping, config_to_yaml, load_config

SHIPPED = sorted((Path(__file__).resolve().parents[1] / "tools" / "configs").glob("*.yaml"))


def test_there_are_shipped_configs() -> None:
    assert SHIPPED


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_config_loads(path: Path) -> None:
    config = load_config(path)
    assert config_from_mapping(yaml.safe_load(config_to_yaml(config))) == config


@pytest.mark.parametrize("bad, key", [
    ({"frontend": {"map": {"max_features": 4}}}, "frontend.map.max_features"),
    ({"frontend": {"outlier_rejection": "magic"}}, "frontend.outlier_rejection"),
    ({"frontend": {"sigma_pixel": "one"}}, "frontend.sigma_pixel"),
    ({"frontend": {"nonsense": 1}}, "frontend.nonsense"),
    ({"backend": {"kind": "g2o"}}, "backend.kind"),
])
def test_bad_values_name_their_key(bad: dict, key: str) -> None:
    with pytest.raises(ConfigError, match=key.replace(".", r"\.")):
        config_from_mapping(bad)
