"""Plugin registry: entry points of real (on-disk) distributions, lazy import,
duplicates naming both distributions, import failures naming plugin and cause."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest

from framework.config import load_config
from framework.config.loader import validate_plugins
from framework.manager import ControllerManager
from framework.registry import (
    CONTROLLERS,
    DuplicatePluginError,
    PluginImportError,
    Registry,
    UnknownPluginError,
)
from tests.conftest import CONFIGS

PLUGIN_SOURCE = '''
from typing import ClassVar
from framework.config.base import StrictModel
from framework.controller import Controller
from framework.signals import ControllerOutput

IMPORTED = True

class SpringConfig(StrictModel):
    stiffness: float = 10.0

class Spring(Controller):
    Config: ClassVar[type[StrictModel]] = SpringConfig
    def update(self, inputs):
        return ControllerOutput({self.slot: -self.config.stiffness * float(inputs.state.q[3])})
'''


def make_distribution(site: Path, dist: str, module: str, source: str, entry: str) -> None:
    (site / f"{module}.py").write_text(source)
    info = site / f"{dist}-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(f"[{CONTROLLERS}]\n{entry}\n")


@pytest.fixture
def site(tmp_path: Path) -> Path:
    site = tmp_path / "site"
    site.mkdir()
    sys.path.insert(0, str(site))
    yield site
    sys.path.remove(str(site))
    for name in [m for m in sys.modules if m.startswith("acme_")]:
        del sys.modules[name]


def test_builtins_are_registered_through_our_pyproject() -> None:
    registry = Registry()
    names = registry.names(CONTROLLERS)
    assert {"zero_torque", "joint_pd"} <= set(names)
    info = {i.name: i for i in registry.infos(CONTROLLERS)}
    assert info["joint_pd"].distribution == "prosthesis-control"


def test_third_party_plugin_loads_lazily_by_name_from_yaml(site: Path, tmp_path: Path) -> None:
    make_distribution(site, "acme_knee", "acme_spring", PLUGIN_SOURCE, "acme_spring = acme_spring:Spring")
    registry = Registry()
    assert "acme_spring" in registry.names(CONTROLLERS)
    assert "acme_spring" not in sys.modules  # scanning imports nothing
    config_path = tmp_path / "run.yaml"
    config_path.write_text(textwrap.dedent(f"""\
        device: {CONFIGS}/devices/ampro3.yaml
        subject: {CONFIGS}/subjects/subject1.yaml
        hal: {{mode: standin}}
        controllers:
          knee: {{type: acme_spring, params: {{stiffness: 25.0}}}}
          ankle: {{type: zero_torque}}
        """))
    config = load_config(config_path, check_plugins=False)
    validate_plugins(config, registry)
    manager = ControllerManager(config, registry)
    assert "acme_spring" in sys.modules
    assert type(manager.slots["knee"].active).__name__ == "Spring"
    assert manager.slots["knee"].active.config.stiffness == 25.0


def test_duplicate_names_error_names_both_distributions(site: Path) -> None:
    make_distribution(site, "acme_one", "acme_a", PLUGIN_SOURCE, "springy = acme_a:Spring")
    make_distribution(site, "acme_two", "acme_b", PLUGIN_SOURCE, "springy = acme_b:Spring")
    registry = Registry()
    with pytest.raises(DuplicatePluginError) as err:
        registry.load(CONTROLLERS, "springy")
    assert "acme_one" in str(err.value) and "acme_two" in str(err.value)


def test_import_failure_names_plugin_and_cause(site: Path) -> None:
    make_distribution(site, "acme_broken", "acme_broken", "import numpy_does_not_exist\n",
                      "broken = acme_broken:Thing")
    registry = Registry()
    with pytest.raises(PluginImportError) as err:
        registry.load(CONTROLLERS, "broken")
    text = str(err.value)
    assert "'broken'" in text and "acme_broken" in text and "numpy_does_not_exist" in text


def test_unknown_name_lists_known_plugins() -> None:
    with pytest.raises(UnknownPluginError) as err:
        Registry().load(CONTROLLERS, "nope")
    assert "zero_torque" in str(err.value)


def test_injected_plugin_loads_without_entry_point() -> None:
    registry = Registry()
    sentinel = type("Injected", (), {})
    registry.inject(CONTROLLERS, "injected", sentinel)
    assert registry.load(CONTROLLERS, "injected") is sentinel
