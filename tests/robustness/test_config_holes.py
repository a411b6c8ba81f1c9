"""Config values that passed validation with a meaning nobody wanted (red team, session 22).

Found: ``controllers.order`` with a typo (``[knee, ankel]``) dropped the name and appended the
ankle last, so the knee's QP ran without the ankle's torque, and a name given twice ran that
controller twice a tick; a gait whose curve leaves the device's joint range loaded and left
the joint-limit guard to fight the controller every step. Now each is a ConfigError naming the
field and the value. Held (kept as cases): a subject of zero mass, a torque scale above the
device's peak, NaN and inf anywhere, a stale-after of zero.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from framework.config import load_config
from framework.config.errors import ConfigError
from tests.conftest import CONFIGS


@pytest.mark.parametrize(("order", "words"), [
    ("[knee, ankel]", "order: 'ankel' not a configured slot (slots: knee, ankle)"),
    ("[knee, knee, ankle]", "order: 'knee' given more than once"),
])
def test_an_order_that_names_no_slot_or_one_twice_is_refused(order: str, words: str) -> None:
    with pytest.raises(ConfigError) as err:
        load_config(CONFIGS / "bench_stand.yaml", [f"controllers.order={order}"], check_plugins=False)
    assert words in str(err.value)


def test_an_order_may_leave_slots_out_and_the_default_may_name_absent_ones() -> None:
    config = load_config(CONFIGS / "bench_stand.yaml", ["controllers.order=[knee]"], check_plugins=False)
    assert config.controllers.order == ["knee", "ankle"]  # the rest after it, as documented
    one_slot = load_config(CONFIGS / "bench_stand.yaml", ["controllers={knee: {type: zero_torque}}"],
                           check_plugins=False)
    assert one_slot.controllers.order == ["knee"]  # the default [ankle, knee] names an absent ankle


def _gait(tmp_path: Path, scale: float) -> Path:
    data = yaml.safe_load((CONFIGS / "gaits/normative.yaml").read_text())
    data["non_stance"]["knee"] = [scale * c for c in data["non_stance"]["knee"]]
    path = tmp_path / "gait.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_a_gait_beyond_the_device_range_is_refused_naming_the_curve(tmp_path: Path) -> None:
    gait = _gait(tmp_path, 1.8)  # swing knee flexion peaks at 1.147 rad -> 2.06; the device stops at 1.9
    with pytest.raises(ConfigError) as err:  # before: loaded; the guard pushed back every swing
        load_config(CONFIGS / "sim_rubber_floor.yaml", [f"gait={gait}"], check_plugins=False)
    text = str(err.value)
    assert "gait" in text and "the non_stance knee curve reaches" in text
    assert "outside the device's knee range -0.05 .. 1.9 rad (ampro3)" in text


def test_a_gait_within_the_range_loads(tmp_path: Path) -> None:
    config = load_config(CONFIGS / "sim_rubber_floor.yaml", [f"gait={_gait(tmp_path, 1.0)}"], check_plugins=False)
    assert config.gait is not None and config.gait.endswith("gait.yaml")


@pytest.mark.parametrize(("edit", "words"), [
    (("subject", {"name": "s", "height_m": 1.7, "mass_kg": 0.0}), "mass_kg"),
    (("safety", {"torque_limit_scale": 1.5}), "torque_limit_scale"),
    (("safety", {"joint_limit_margin_rad": float("nan")}), "joint_limit_margin_rad"),
    (("scheduler", {"rate_hz": float("inf")}), "rate_hz"),
    (("hal", {"mode": "standin", "stale_after_s": {"joints": 0.0}}), "joints"),
])
def test_held_values_are_refused_naming_the_field(tmp_path: Path, edit: tuple[str, object], words: str) -> None:
    data = yaml.safe_load((CONFIGS / "bench_stand.yaml").read_text())
    data["device"] = str(CONFIGS / "devices/ampro3.yaml")
    data["subject"] = str(CONFIGS / "subjects/subject1.yaml")
    key, value = edit
    data[key] = value
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as err:
        load_config(path, check_plugins=False)
    assert words in str(err.value)
