"""A set-point beyond the joint's range, sent from outside (red team, session 22).

``set_params`` through the mailbox may set ``joint_pd``'s ``setpoint_rad`` to any value (it
has no bounds, so the dashboard does not offer it; the loop's own check is the plugin's
Config). The safety layer's promise beyond a soft limit is "no torque into the limit, and a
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
        cid = client.send("set_params", who="outside", slot="knee", type="joint_pd",
                          params={"setpoint_rad": 3.0, "amplitude_rad": 0.0, "kp_nm_rad": 500.0})
        while loop.manager.slots["knee"].active.config.setpoint_rad != 3.0:  # type: ignore[attr-defined]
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
        assert beyond > 100  # the case was exercised: the set-point lies beyond the range
    finally:
        client.close()
        loop.hal.stop()
        loop.close()
