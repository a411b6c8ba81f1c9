"""A joint driven past its soft limit by a command from outside (red team, session 22).

``set_params`` through the mailbox could set ``joint_pd``'s ``setpoint_rad`` to any value; it
is now refused outside the joint's soft range (second test), so the first test drives the
knee past it by overshoot: a set-point just inside the range at a stiff, lightly damped gain.
The safety layer's promise beyond a soft limit is "no torque into the limit, and a
restoring spring". Found: the slew limit applied to that cut too, so after the knee crossed
its soft limit the drive kept pushing it on for up to 50 ms (peak to zero at the default
slew); on the bench stand (no hard stops) the knee, driven at a 3 rad set-point, swung to
6.1 rad on its first pass. Now torque into the limit is cut in the first tick beyond it (the
e-stop cuts the same way) and only what the guard adds is slewed: first pass 3.96 rad.

Left (docs/decisions/testing.md, for the lead): nothing brakes *before* the soft limit, so a
controller that drives the joint at it fast still overshoots the range (see the report).
Real loop on the stand-in HAL (a pendulum per joint), lockstep; the command from a client.
"""

from __future__ import annotations

from framework.config import load_config
from framework.loop import ControlLoop
from framework.telemetry import MailboxClient
from tests.conftest import CONFIGS


def test_beyond_a_soft_limit_no_tick_pushes_the_joint_further(telemetry_name: str) -> None:
    config = load_config(CONFIGS / "bench_stand.yaml", ["scheduler.realtime=false", f"telemetry.name={telemetry_name}"])
    loop = ControlLoop.from_config(config, telemetry=True)
    client = MailboxClient(telemetry_name)
    loop.hal.start()
    q_min, q_max = loop.safety.position_min["knee"], loop.safety.position_max["knee"]
    try:
        tick = 0
        target = q_max - 0.01
        cid = client.send("set_params", who="outside", slot="knee", type="joint_pd",
                          params={"setpoint_rad": target, "amplitude_rad": 0.0, "kp_nm_rad": 500.0})
        while loop.manager.slots["knee"].active.config.setpoint_rad != target:  # type: ignore[attr-defined]
            assert loop.tick(tick, tick * loop.dt, 0.0)
            tick += 1
            assert tick < 100_000
        assert any(e.get("ref") == cid and e["kind"] == "command_applied" for e in loop.events)
        beyond = 0
        for i in range(tick, tick + 3000):
            assert loop.tick(i, i * loop.dt, 0.0)
            # the record holds this tick's read position and the torque decided on it
            q, written = float(loop.rec["joint_pos_rad"][0]), float(loop.rec["torque_cmd_nm"][0])
            if q > q_max:
                beyond += 1
                assert written <= 0.0, (i, q, written)  # before: up to +96 N m for ~50 ticks
            elif q < q_min:
                beyond += 1
                assert written >= 0.0, (i, q, written)
        assert beyond > 20  # the case was exercised: the overshoot carried the knee past its limit
    finally:
        client.close()
        loop.hal.stop()
        loop.close()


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
