"""Controller outputs of the wrong shape or type (red team, session 22).

Found: an output whose torque was fine but whose own fields the tick record cannot hold (a
string CLF value, ``qp_iterations=2**70``, a ``contact_domain`` or ``qp_status`` out of its
byte) passed the manager's checks and failed the publish stage every tick: the run stopped
after 25 ticks. Now it is a failed update like a raise: the fallback takes over within the
tick, one event names the field, and every tick is published.

Held (already, kept as cases): a torque that is an array or a string, ``None`` for an output,
NaN set-points, an infinite solve time. Real loop and telemetry ring, lockstep.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import numpy as np
import pytest

from framework.config import load_config
from framework.config.base import StrictModel
from framework.controller import ControlInputs, Controller
from framework.loop import ControlLoop
from framework.registry import CONTROLLERS, Registry
from framework.signals import ControllerOutput, QpStatus
from framework.telemetry import TelemetryReader
from tests.conftest import CONFIGS

TICKS = 60


def _outputs(slot: str) -> dict[str, Any]:
    return {
        # found: the record cannot hold these
        "clf_string": ControllerOutput({slot: 1.0}, clf_v="x"),  # type: ignore[arg-type]
        "iterations_2e70": ControllerOutput({slot: 1.0}, qp_iterations=2**70),
        "domain_2e40": ControllerOutput({slot: 1.0}, contact_domain=2**40),
        "qp_status_99": ControllerOutput({slot: 1.0}, qp_status=99),  # type: ignore[arg-type]
        "set_point_string": ControllerOutput({slot: 1.0}, desired_rad={"knee": "up"}),  # type: ignore[dict-item]
        # held before
        "torque_array": ControllerOutput({slot: np.array([5.0, 1.0])}),  # type: ignore[dict-item]
        "torque_string": ControllerOutput({slot: "3"}),  # type: ignore[dict-item]
        "none": None,
        "nan_set_point": ControllerOutput({slot: 1.0}, desired_rad={"knee": math.nan, "hip": 9.0}),
        "inf_solve_time": ControllerOutput({slot: 1.0}, solve_time_s=math.inf, qp_status=QpStatus.SOLVED),
    }


FOUND = {"clf_string": "output field clf_v='x' is not a number",
         "iterations_2e70": "output field qp_iterations=1.18e+21 is outside 0..4294967295",
         "domain_2e40": "output field contact_domain=1.1e+12 is outside -1..255",
         "qp_status_99": "output field qp_status=99 is not a QpStatus",
         "set_point_string": "output knee set-point 'up' is not a number"}
REFUSED_BEFORE = {"torque_array", "torque_string", "none"}  # the fallback took these already


class OddConfig(StrictModel):
    case: str = ""


class Odd(Controller[OddConfig]):
    Config: ClassVar[type[StrictModel]] = OddConfig

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        return _outputs(self.slot)[self.config.case]  # type: ignore[no-any-return]


@pytest.mark.parametrize("case", sorted(_outputs("knee")))
def test_an_odd_output_never_stops_the_loop_or_the_record(case: str, telemetry_name: str) -> None:
    registry = Registry()
    registry.inject(CONTROLLERS, "odd", Odd)
    config = load_config(CONFIGS / "bench_stand.yaml",
                         ["scheduler.realtime=false", f"telemetry.name={telemetry_name}", "controllers.knee.type=odd",
                          f"controllers.knee.params={{case: {case}}}", "controllers.knee.alternatives=[]"],
                         check_plugins=False)
    loop = ControlLoop.from_config(config, registry, telemetry=True)
    reader = TelemetryReader(telemetry_name)
    loop.hal.start()
    try:
        for i in range(TICKS):  # before, for the FOUND cases: publish failed, controlled stop at tick 24
            assert loop.tick(i, i * loop.dt, 0.0), loop.stop_reason
        assert not [e for e in loop.events if e["kind"] == "stage_failed"]
        result = reader.ticks.read(0, max_records=2 * TICKS)
        assert result.lost == [] and result.records["seq"].tolist() == list(range(TICKS))
        fallbacks = [e["detail"] for e in loop.events if e["kind"] == "fallback"]
        if case in FOUND or case in REFUSED_BEFORE:
            assert len(fallbacks) == 1 and bool(loop.rec["fallback_active"][0])
            if case in FOUND:
                assert FOUND[case] in fallbacks[0]
            # the fallback (joint_pd, kd 3) decides the knee: -3 * qd, within the safety layer's slew
            assert math.isfinite(float(loop.rec["torque_cmd_nm"][0]))
        else:
            assert fallbacks == [] and float(loop.rec["torque_ctrl_nm"][0]) == 1.0
    finally:
        reader.close()
        loop.hal.stop()
        loop.close()
