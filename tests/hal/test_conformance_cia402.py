"""CiA 301 / CiA 402 conformance of the drive emulator, judged by a client nobody here
wrote: the ``canopen`` library's own master (``canopen.profiles.p402.BaseNode402``,
its NMT master, SDO client, PDO maps, SYNC producer and EMCY consumer) on a
python-can virtual bus.

The mapping used here is not the project driver's (mode display and torque in
TPDO1, position and velocity in TPDO2, target torque alone in RPDO2), so the
test fails if the emulator only knows our driver's layout.

Against a real drive on a bench: see docs/hardware.md ("Conformance tests against
a real device"); ``PROSTHESIS_CIA402_CAN`` names the python-can interface:channel.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from typing import Any

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from hal.codecs import cia402
from hal.codecs.cia402 import DriveState, TorqueScale
from hal.codecs.cia402_od import ELMO_VENDOR_ID, PROFILE_402, build_object_dictionary
from hal.emulators.cia402_drive import Cia402DriveEmulator
from hal.emulators.world import LockedWorld
from hal.faults import FaultKind, FaultPlan, FaultPlanConfig, FaultSpec
from hal.transports.can_bus import CanBusConfig
from tests.hal.conftest import ManualClock, wait_until

NODE = 5
SCALE = TorqueScale(330.0, 120.0, 0.8, 8000)
_channels = itertools.count()


class Rig:
    def __init__(self, world: LockedWorld) -> None:
        channel = f"cia402-conformance-{next(_channels)}"
        self.clock = ManualClock()
        self.plan = FaultPlan(FaultPlanConfig(faults=[
            FaultSpec(device="knee", kind=FaultKind.DEVICE_FAULT, start_s=10.0, duration_s=1.0)]),
            clock=self.clock)
        self.emulator = Cia402DriveEmulator(world, "knee", NODE, CanBusConfig(
            interface="virtual", channel=channel), SCALE, self.plan.channel("knee"))
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel, receive_own_messages=False)
        self.node = BaseNode402(NODE, build_object_dictionary(NODE))
        # The library's timeouts (0.2-0.8 s) assume an idle machine; CI shares two cores.
        for name in ("TIMEOUT_RESET_FAULT", "TIMEOUT_SWITCH_OP_MODE", "TIMEOUT_SWITCH_STATE_FINAL",
                     "TIMEOUT_SWITCH_STATE_SINGLE", "TIMEOUT_CHECK_TPDO"):
            setattr(self.node, name, 5 * getattr(BaseNode402, name))
        self.node.sdo.RESPONSE_TIMEOUT = 1.0
        self.network.add_node(self.node)
        self.world = world

    def close(self) -> None:
        self.network.sync.stop()
        for pdo in (*self.node.rpdo.values(), *self.node.tpdo.values()):
            pdo.stop()
        self.network.disconnect()
        self.emulator.stop()


@pytest.fixture
def rig(world: LockedWorld) -> Iterator[Rig]:
    r = Rig(world)
    r.node.nmt.state = "RESET COMMUNICATION"  # sent before the emulator runs: nobody answers
    r.emulator.start()
    yield r
    r.close()


def _abort_code(call: Any) -> int:
    with pytest.raises(SdoAbortedError) as info:
        call()
    return int(info.value.code)


def _map(node: BaseNode402) -> None:
    """A master's own mapping (BaseNode402 finds the objects in whichever PDO holds them)."""
    node.tpdo.read()
    node.rpdo.read()
    layout = [(node.tpdo, 1, ("Statusword", "Modes of operation display", "Torque actual value")),
              (node.tpdo, 2, ("Position actual value", "Velocity actual value")),
              (node.rpdo, 1, ("Controlword", "Modes of operation")),
              (node.rpdo, 2, ("Target torque",))]
    for maps, number, names in layout:
        pdo = maps[number]
        pdo.clear()
        for name in names:
            pdo.add_variable(name)
        pdo.trans_type = 1
        pdo.enabled = True
    node.tpdo.save()
    node.rpdo.save()


def test_boot_up_nmt_identity_and_sdo_aborts(rig: Rig) -> None:
    node, emulator = rig.node, rig.emulator
    # reset communication: boot-up (0x700+id, 0x00), then pre-operational
    node.nmt.state = "RESET COMMUNICATION"
    node.nmt.wait_for_bootup(2.0)
    node.nmt.state = "RESET"  # reset node: boot-up again
    node.nmt.wait_for_bootup(2.0)
    assert emulator.bootups == 3 and emulator.nmt_state == 127
    node.sdo[0x1017].raw = 20
    assert node.nmt.wait_for_heartbeat(2.0) == "PRE-OPERATIONAL"
    # identity and device type (CiA 301 mandatory objects)
    assert node.sdo[0x1000].raw & 0xFFFF == PROFILE_402
    assert node.sdo[0x1018][0].raw == 4
    assert node.sdo[0x1018][1].raw == ELMO_VENDOR_ID
    assert node.sdo[0x1018][4].raw == 0x00100000 + NODE
    assert "Gold" in node.sdo[0x1008].raw
    assert node.sdo[0x6502].raw & 0x0208 == 0x0208  # profile torque and cyclic sync torque
    assert not node.sdo[0x6502].raw & 0x0002  # no velocity mode: it is refused below
    # SDO aborts with the CiA 301 codes
    assert _abort_code(lambda: node.sdo.upload(0x2345, 0)) == 0x06020000  # no such object
    assert _abort_code(lambda: node.sdo.upload(0x1018, 9)) == 0x06090011  # no such sub-index
    assert _abort_code(lambda: node.sdo.download(0x6041, 0, b"\0\0")) == 0x06010002  # read only
    assert _abort_code(lambda: node.sdo.download(0x6040, 0, b"\0")) == 0x06070010  # length
    assert _abort_code(lambda: setattr(node.sdo[0x6060], "raw", 2)) == 0x06090030  # unsupported
    assert _abort_code(lambda: setattr(node.sdo[0x1003][0], "raw", 3)) == 0x06090030
    # a valid PDO's mapping cannot be changed (CiA 301: make it invalid first)
    assert _abort_code(lambda: setattr(node.sdo[0x1A00][0], "raw", 0)) == 0x06090030
    # modes display follows a supported mode
    node.sdo[0x6060].raw = cia402.MODE_CYCLIC_SYNC_TORQUE
    assert node.sdo[0x6061].raw == cia402.MODE_CYCLIC_SYNC_TORQUE
    # stopped: heartbeat says so, SDO is not answered; back in pre-operational it is
    node.nmt.state = "STOPPED"
    assert wait_until(lambda: node.nmt.wait_for_heartbeat(1.0) == "STOPPED", 5.0)
    with pytest.raises(SdoCommunicationError):
        node.sdo.upload(0x1000, 0)
    node.nmt.state = "PRE-OPERATIONAL"
    assert node.sdo[0x1000].raw & 0xFFFF == PROFILE_402
    # reset communication restores the communication objects (heartbeat time back to 0)
    node.nmt.state = "RESET COMMUNICATION"
    node.nmt.wait_for_bootup(2.0)
    assert node.sdo[0x1017].raw == 0
    assert node.sdo[0x6061].raw == cia402.MODE_CYCLIC_SYNC_TORQUE  # application object kept


def _operational(rig: Rig) -> BaseNode402:
    node = rig.node
    node.sdo[0x1017].raw = 20
    _map(node)
    node.setup_402_state_machine(read_pdos=True)
    node.nmt.state = "OPERATIONAL"
    # synchronous RPDOs: the application sends them every cycle, SYNC makes them apply
    for number in (1, 2):
        node.rpdo[number].start(0.005)
    rig.network.sync.start(0.005)
    assert wait_until(lambda: node.tpdo[1].wait_for_reception(0.5) is not None, 5.0)
    return node


def test_base_node_402_enables_in_torque_mode_on_its_own_mapping(rig: Rig) -> None:
    node = _operational(rig)
    emulator, world = rig.emulator, rig.world
    assert not emulator.mapping_ok  # not our driver's layout
    assert [v.index for v in node.tpdo[1].map] == [0x6041, 0x6061, 0x6077]
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"  # 0x6061 in the TPDO follows 0x6060
    with pytest.raises(TypeError, match="not suppported"):  # (sic) not in 0x6502
        node.op_mode = "VELOCITY"
    assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
    node.state = "OPERATION ENABLED"
    assert emulator.state is DriveState.OPERATION_ENABLED
    assert node.statusword & 0x0010  # voltage enabled
    node.rpdo[2]["Target torque"].raw = 100  # per-mille
    assert wait_until(lambda: world.inner.torque["knee"] == pytest.approx(SCALE.permille_to_nm(100)), 5.0)
    # the object dictionary is live: SDO reads what the TPDOs carry
    assert node.sdo[0x6041].raw == node.statusword
    node.rpdo[2]["Target torque"].raw = 0  # hold the double's joint still, then move it
    assert wait_until(lambda: world.inner.torque["knee"] == 0.0, 5.0)
    with world.lock:
        world.inner.q["knee"], world.inner.qd["knee"] = 0.4, 0.0
    expected = SCALE.rad_to_counts(0.4)
    assert wait_until(lambda: node.tpdo_values.get(0x6064) == expected, 5.0)
    assert node.sdo[0x6064].raw == expected
    assert node.sdo[0x6077].raw == node.tpdo_values[0x6077] == 0
    node.rpdo[2]["Target torque"].raw = 100
    # switch on (disable operation) and back: transitions 5 and 4
    node.state = "SWITCHED ON"
    assert wait_until(lambda: world.inner.torque["knee"] == 0.0, 5.0)
    node.state = "OPERATION ENABLED"
    assert wait_until(lambda: world.inner.torque["knee"] > 0.0, 5.0)


def test_quick_stop_option_codes(rig: Rig) -> None:
    node = _operational(rig)
    emulator, world = rig.emulator, rig.world
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    node.rpdo[2]["Target torque"].raw = 100
    # 6: quick-stop ramp, then stay in quick stop active; enable operation resumes (16)
    node.sdo[0x605A].raw = 6
    node.state = "OPERATION ENABLED"
    node.state = "QUICK STOP ACTIVE"
    assert wait_until(lambda: world.inner.torque["knee"] == 0.0, 5.0)
    time.sleep(0.05)  # longer than the stop: option 6 must not leave quick stop active
    node.check_statusword()
    assert node.state == "QUICK STOP ACTIVE" and not node.statusword & 0x0020  # bit 5 active low
    node.state = "OPERATION ENABLED"
    assert emulator.state is DriveState.OPERATION_ENABLED
    # 2: quick-stop ramp, then switch on disabled by itself
    node.sdo[0x605A].raw = 2
    node.controlword = cia402.CW_QUICK_STOP
    assert wait_until(lambda: emulator.state is DriveState.SWITCH_ON_DISABLED, 5.0)
    assert wait_until(lambda: node.state == "SWITCH ON DISABLED", 5.0)
    # 0: disable drive function at once
    node.sdo[0x605A].raw = 0
    node.state = "OPERATION ENABLED"
    node.controlword = cia402.CW_QUICK_STOP
    assert wait_until(lambda: emulator.state is DriveState.SWITCH_ON_DISABLED, 5.0)


def test_fault_emcy_error_objects_and_reset(rig: Rig) -> None:
    node = _operational(rig)
    emulator = rig.emulator
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    node.state = "OPERATION ENABLED"
    rig.clock.t_s = 10.5  # the drive faults (over-current)
    assert wait_until(lambda: node.state == "FAULT", 5.0)
    assert any(e.code == 0x2310 and e.register == 0x03 for e in node.emcy.active)  # generic+current
    assert node.sdo[0x1001].raw == 0x03
    assert node.sdo[0x603F].raw == 0x2310
    assert node.sdo[0x1003][0].raw >= 1 and node.sdo[0x1003][1].raw == 0x2310
    with pytest.raises(RuntimeError, match="Timeout"):
        node.reset_from_fault()  # the cause persists: the drive stays in fault
    assert node.is_faulted()
    rig.clock.t_s = 11.5  # the cause is gone
    node.reset_from_fault()
    assert node.state == "OPERATION ENABLED" and emulator.state is DriveState.OPERATION_ENABLED
    assert node.emcy.log[-1].code == 0x0000 and node.emcy.active == []  # error reset
    assert node.sdo[0x1001].raw == 0 and node.sdo[0x603F].raw == 0
    assert node.sdo[0x1003][1].raw == 0x2310  # the history keeps it ...
    node.sdo[0x1003][0].raw = 0  # ... until the master clears it
    assert node.sdo[0x1003][0].raw == 0
    # an RPDO whose length does not match its mapping is not processed: EMCY 0x8210
    before = len(node.emcy.log)
    rig.network.send_message(cia402.RPDO1_BASE + NODE, b"\x0f\x00\x0a\x00")
    assert wait_until(lambda: any(e.code == 0x8210 for e in node.emcy.log[before:]), 5.0)
    assert emulator.state is DriveState.OPERATION_ENABLED
