"""A set-point beyond the joint's range, sent from outside (red team, session 22).

``set_params`` through the mailbox could set ``joint_pd``'s ``setpoint_rad`` to any value; on
the bench stand (no hard stops) a 3 rad set-point at kp 500 swung the knee to 6.1 rad, the
safety layer's soft-limit guard slewing its cut over up to 50 ms. The set-point is now refused
outside the joint's soft range. A cut at once beyond the limit was tried and withdrawn (review
of session 22: with sensor noise at a soft limit it made the torque jump by up to 30 N m a tick
against an 11.6 N m slew step; docs/decisions/testing.md): braking before the limit is what is
left. Real loop on the stand-in HAL (a pendulum per joint), lockstep; the command from a client.
"""

from __future__ import annotations

from framework.config import load_config
from framework.loop import ControlLoop
from framework.telemetry import MailboxClient
from tests.conftest import CONFIGS


def test_a_setpoint_outside_the_soft_range_is_refused_by_name(telemetry_name: str) -> None:
    config = load_config(CONFIGS / "bench_stand.yaml", ["scheduler.realtime=false", f"telemetry.name={telemetry_name}"])
    loop = ControlLoop.from_config(config, telemetry=True)
    client = MailboxClient(telemetry_name)
    loop.hal.start()
    try:
        before = loop.manager.slots["knee"].active
        client.send("set_params", who="outside", slot="knee", type="joint_pd",
                    params={"setpoint_rad": 3.0, "amplitude_rad": 0.0, "kp_nm_rad": 500.0})
        tick = 0
        while not any(e["kind"] == "params_rejected" for e in loop.events):
            assert loop.tick(tick, tick * loop.dt, 0.0)
            tick += 1
            assert tick < 100_000
        rejected = [e for e in loop.events if e["kind"] == "params_rejected"]
        assert len(rejected) == 1 and rejected[0]["source"] == "operator:outside"
        assert "setpoint_rad 3" in rejected[0]["detail"] and "soft range [-0.020, 1.870]" in rejected[0]["detail"]
        for i in range(tick, tick + 20):
            assert loop.tick(i, i * loop.dt, 0.0)
        assert loop.manager.slots["knee"].active is before  # the running controller kept its gains
        assert loop.manager.slots["knee"].active.config.setpoint_rad == 0.5  # type: ignore[attr-defined]
    finally:
        client.close()
        loop.hal.stop()
        loop.close()


def test_joint_pd_holding_where_activated_never_holds_beyond_the_soft_range() -> None:
    import numpy as np

    from framework.config.device import DeviceSpec
    from framework.config.loader import load_data_file
    from framework.config.models import SafetyConfig
    from framework.config.subject import SubjectSpec
    from framework.controller import ControllerContext
    from framework.limits import joint_limits
    from framework.signals import Domain, EstimatedState
    from plugins.basic import JointPD, JointPDConfig

    device = load_data_file("devices", "ampro3", DeviceSpec, CONFIGS)
    limits = joint_limits(SafetyConfig(), device, ("knee", "ankle"), 1000.0)
    ctrl = JointPD(JointPDConfig(kp_nm_rad=40.0), "knee")
    ctrl.configure(ControllerContext("knee", 1000.0, device, SubjectSpec(name="s", height_m=1.7, mass_kg=70.0),
                                     limits=limits))
    high = limits["knee"].position_max_rad
    for q_knee, expected in ((2.4, high), (0.7, 0.7), (-0.3, limits["knee"].position_min_rad)):
        q = np.zeros(5)
        q[3] = q_knee  # the knee coordinate
        ctrl.activate(EstimatedState(0.0, q, np.zeros(5), Domain.STANCE, 0.0, np.zeros(3), np.zeros(3), False))
        assert ctrl.target == expected, (q_knee, ctrl.target)
