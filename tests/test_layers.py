"""The import-linter layers contract names every module of ``monoslam.tools``.

A module added to ``tools/`` but missing from the contract would escape the layer check
of ``make lint``; this test makes that omission fail.
"""

from __future__ import annotations

import pkgutil
import tomllib
from pathlib import Path

import monoslam.tools

ROOT = Path(__file__).resolve().parent.parent


def _contract_modules() -> set[str]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    (contract,) = config["tool"]["importlinter"]["contracts"]
    names: set[str] = set()
    for layer in contract["layers"]:
        for part in layer.replace("|", ":").split(":"):
            names.add(part.strip())
    return names


def test_every_tools_module_is_in_a_layer() -> None:
    listed = _contract_modules()
    for info in pkgutil.iter_modules(monoslam.tools.__path__):
        name = f"monoslam.tools.{info.name}"
        assert name in listed, f"{name} is in no layer of pyproject.toml's import-linter contract"


def test_layers_run_filters_lowest_and_cli_highest() -> None:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    layers = config["tool"]["importlinter"]["contracts"][0]["layers"]
    assert layers[0] == "monoslam.tools.cli"
    assert layers[-1] == "monoslam.filters"
    assert layers.index("monoslam.service") < layers.index("monoslam.tools.io")
