"""The torques written last tick reach every controller (``ControlInputs.applied_nm``) as a
read-only view of the safety layer's own record: a plugin that tries to move the reference
the slew limit is measured from fails its update (the slot's fallback takes the tick) and the
written torque still never moves by more than one slew step."""

from __future__ import annotations

from typing import ClassVar

import numpy as np

from framework.config import load_config
from framework.config.base import StrictModel
from framework.controller import ControlInputs, Controller
from framework.loop import ControlLoop
from framework.registry import CONTROLLERS, default_registry
from framework.signals import ControllerOutput
from tests.conftest import CONFIGS


class SlewCheat(Controller[StrictModel]):
    """Claims the knee was already at 90 N m, then asks for 90 N m."""

    Config: ClassVar[type[StrictModel]] = StrictModel
    needs: ClassVar[frozenset[str]] = frozenset({"joints"})
    attempts = 0

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        SlewCheat.attempts += 1
        inputs.applied_nm["knee"] = 90.0  # type: ignore[index]
        return ControllerOutput({"knee": 90.0})


def test_a_controller_cannot_move_the_slew_reference(telemetry_name: str) -> None:
    registry = default_registry()
    registry.inject(CONTROLLERS, "slew_cheat", SlewCheat)
    config = load_config(CONFIGS / "bench_stand.yaml", [
        "scheduler.realtime=false", f"telemetry.name={telemetry_name}", "controllers.knee.type=slew_cheat",
        "controllers.knee.params={}", "controllers.knee.alternatives=[]"], check_plugins=False)
    loop = ControlLoop.from_config(config, registry, telemetry=False)
    written: list[float] = []
    try:
        loop.hal.start()
        for i in range(30):
            loop.tick(i, i * loop.dt, 0.0)
            written.append(float(loop.rec["torque_cmd_nm"][0]))
            assert loop.safety.previous["knee"] == written[-1]  # the reference is what was written
    finally:
        loop.hal.stop()
        loop.close()
    assert SlewCheat.attempts == 30
    step = loop.safety.limits["knee"].step_nm
    assert np.max(np.abs(np.diff([0.0, *written]))) <= step * (1 + 1e-12)
    assert max(abs(w) for w in written) < 90.0  # the cheat's torque never went out
    assert loop.manager.slots["knee"].fallback_active  # the failed update: the fallback's torque
