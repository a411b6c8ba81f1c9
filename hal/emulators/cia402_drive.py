"""CiA 402 drive emulator (an Elmo Gold as seen from the bus).

A canopen ``LocalNode`` answers NMT and SDO (so the driver's configuration
and PDO mapping land in its object dictionary) and produces the heartbeat
set in 0x1017. On every SYNC it applies the last RPDO1 (controlword through
the CiA 402 state machine, target torque to the world while operation is
enabled) and answers with TPDO1 / TPDO2 from the world's joint reading. It is
a heartbeat consumer of the controller (0x1016) and quick-stops on loss
(0x6007 = 3), sending EMCY 0x8130.

Faults: frame kinds on the TPDOs (corruption = a wrong-length frame, since a
real CAN controller drops bit errors), ``device_fault`` = a drive fault with
EMCY (reset only after the window), ``disconnect`` = bus-off (silent, deaf,
no heartbeat), ``stale`` = no TPDOs while the heartbeat continues.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from typing import Any

import canopen

from hal.codecs import cia402
from hal.codecs.cia402 import DriveState, TorqueScale
from hal.codecs.cia402_od import RPDO1_MAP, TPDO1_MAP, TPDO2_MAP, build_object_dictionary
from hal.faults import FaultChannel, FaultKind, FaultPlan, FaultyLink
from hal.interfaces import WorldSensors
from hal.transports.can_bus import CanBusConfig, SharedCanBus, open_bus
from hal.transports.receiver import ReceiverThread

log = logging.getLogger(__name__)
EMCY_OVER_CURRENT = 0x2310


class Cia402DriveEmulator:
    def __init__(self, world: WorldSensors, joint: str, node_id: int, can: CanBusConfig,
                 scale: TorqueScale, faults: FaultChannel | None = None,
                 bus: SharedCanBus | None = None) -> None:
        """``bus``: an existing bus to sit on (an SLCAN gateway's); by default the
        emulator opens its own instance of ``can``."""
        self.world = world
        self.joint = joint
        self.node_id = node_id
        self.can = can
        self.scale = scale
        self.faults = faults or FaultPlan().channel(joint)
        self.state = DriveState.NOT_READY
        self._cw = 0
        self._rpdo: tuple[int, int, int] = (0, 0, 0)
        self._lock = threading.RLock()
        self._bus: SharedCanBus | None = None
        self._given_bus = bus
        self._subscriptions: list[tuple[int, Any]] = []
        self._listener: Any = None
        self.local: canopen.LocalNode | None = None
        self._watchdog = ReceiverThread(f"cia402-{joint}", self._watch)
        self._last_ctrl_hb = -1.0
        self._hb_lost = False
        self._faults_on: frozenset[FaultKind] = frozenset()
        self.syncs = 0
        self.applied_torque_nm = 0.0
        self.emcy_sent: list[int] = []
        self.mapping_ok = False
        self.max_heartbeat_gap_s = 0.0

    # lifecycle --------------------------------------------------------------------
    def start(self) -> None:
        if self._bus is not None:
            return
        # A private bus instance (python-can's virtual bus never echoes to the sender),
        # or the gateway's bus when one is given.
        self._bus = self._given_bus or SharedCanBus(self.can, open_bus(self.can))
        network = canopen.Network(self._bus.bus)
        self._listener = network.listeners[0]
        self._bus.add_listener(self._listener)
        self.local = canopen.LocalNode(self.node_id, build_object_dictionary(
            self.node_id, round(self.scale.rated_torque_mnm)))
        network.add_node(self.local)
        self.local.nmt.state = "PRE-OPERATIONAL"
        self.state = DriveState.SWITCH_ON_DISABLED
        self.links = self._links = {
            cob: FaultyLink(self.faults, self._sender(cob), corrupt=lambda d: d[:-1])
            for cob in (cia402.TPDO1_BASE + self.node_id, cia402.TPDO2_BASE + self.node_id)
        }
        self._subscriptions = [(cia402.SYNC_ID, self._on_sync),
                               (cia402.RPDO1_BASE + self.node_id, self._on_rpdo)]
        self._subscriptions += [(cia402.HEARTBEAT_BASE + ctrl_id, self._on_controller_heartbeat)
                                for ctrl_id in range(1, 128)]
        for can_id, handler in self._subscriptions:
            self._bus.subscribe(can_id, handler)
        self._watchdog.start()

    def stop(self) -> None:
        self._watchdog.stop()
        if self.local is not None:
            self.local.nmt.stop_heartbeat()
        if self._bus is not None:
            if self._given_bus is None:
                self._bus.close()
            else:  # the bus stays with its owner: just step off it
                for can_id, handler in self._subscriptions:
                    self._bus.unsubscribe(can_id, handler)
                self._bus.remove_listener(self._listener)
            self._bus = None

    def _sender(self, cob_id: int):  # type: ignore[no-untyped-def]
        def transmit(data: bytes) -> None:
            if self._bus is not None:
                self._bus.send(cob_id, data)
        return transmit

    # object dictionary ------------------------------------------------------------
    def _od_u32(self, index: int, subindex: int, default: int = 0) -> int:
        assert self.local is not None
        raw = self.local.data_store.get(index, {}).get(subindex)
        if raw is None:
            return default
        return int.from_bytes(raw, "little", signed=False)

    def _od_i16(self, index: int, default: int) -> int:
        assert self.local is not None
        raw = self.local.data_store.get(index, {}).get(0)
        return default if raw is None else int(struct.unpack("<h", raw)[0])

    def _check_mapping(self) -> bool:
        maps = ((0x1600, RPDO1_MAP), (0x1A00, TPDO1_MAP), (0x1A01, TPDO2_MAP))
        ok = all(tuple(self._od_u32(index, sub + 1) for sub in range(self._od_u32(index, 0))) == expected
                 for index, expected in maps)
        if not ok:
            log.error("drive %s: PDO mapping differs from the RPDO1/TPDO1/TPDO2 layout", self.joint)
        return ok

    # bus handlers (notifier thread) -----------------------------------------------
    def _on_rpdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        if FaultKind.DISCONNECT in self._faults_on:
            return
        try:
            self._rpdo = cia402.decode_rpdo1(data)
        except ValueError:
            log.debug("drive %s: bad RPDO1 length %d", self.joint, len(data))

    def _on_controller_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        if FaultKind.DISCONNECT in self._faults_on:
            return
        consumer = self._od_u32(0x1016, 1)
        if consumer >> 16 & 0x7F == can_id - cia402.HEARTBEAT_BASE:
            now = time.monotonic()
            if self._last_ctrl_hb > 0.0:
                self.max_heartbeat_gap_s = max(self.max_heartbeat_gap_s, now - self._last_ctrl_hb)
            self._last_ctrl_hb = now

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        assert self.local is not None
        self._update_faults()
        if FaultKind.DISCONNECT in self._faults_on or self.local.nmt.state != "OPERATIONAL":
            return
        with self._lock:
            if not self.mapping_ok:
                self.mapping_ok = self._check_mapping()
            self.syncs += 1
            self._step_state_machine()
            self._apply_torque()
        for link in self._links.values():
            link.flush()
        if FaultKind.STALE in self._faults_on:
            return
        _t, q, qd, tau = self.world.joint_reading(self.joint)
        status = cia402.STATUSWORD[self.state] | 0x0200  # bit 9: remote
        scale = self.scale
        velocity = round(qd / scale.rad_per_count)
        tpdo1 = cia402.encode_tpdo1(status, scale.rad_to_counts(q))
        tpdo2 = cia402.encode_tpdo2(max(-(2**31), min(2**31 - 1, velocity)), scale.nm_to_permille(tau))
        self._links[cia402.TPDO1_BASE + self.node_id].send(tpdo1)
        self._links[cia402.TPDO2_BASE + self.node_id].send(tpdo2)

    def _step_state_machine(self) -> None:
        cw, _torque, _mode = self._rpdo
        if self.state is DriveState.QUICK_STOP_ACTIVE and not cw & 0x02:
            self.state = DriveState.SWITCH_ON_DISABLED
        elif self.state is DriveState.FAULT and FaultKind.DEVICE_FAULT in self._faults_on:
            pass  # the cause persists: a reset does not clear it
        else:
            before = self.state
            self.state = cia402.next_state(self.state, cw, self._cw)
            if before is DriveState.FAULT and self.state is not DriveState.FAULT:
                self._emcy(0x0000, register=0)  # error reset
        self._cw = cw

    def _apply_torque(self) -> None:
        _cw, torque, mode = self._rpdo
        enabled = self.state is DriveState.OPERATION_ENABLED and mode in (
            cia402.MODE_PROFILE_TORQUE, cia402.MODE_CYCLIC_SYNC_TORQUE)
        self.applied_torque_nm = self.scale.permille_to_nm(torque) if enabled else 0.0
        self.world.set_joint_torque(self.joint, self.applied_torque_nm)

    def _emcy(self, code: int, register: int = 0x01) -> None:
        self.emcy_sent.append(code)
        if self._bus is not None:
            self._bus.send(cia402.EMCY_BASE + self.node_id, cia402.encode_emcy(code, register))

    # faults and the heartbeat consumer ---------------------------------------------
    def _update_faults(self) -> None:
        states = self.faults.states()
        started, ended = states - self._faults_on, self._faults_on - states
        self._faults_on = states
        assert self.local is not None
        with self._lock:
            if FaultKind.DEVICE_FAULT in started:
                self.state = DriveState.FAULT
                self.world.set_joint_torque(self.joint, 0.0)
                self._emcy(EMCY_OVER_CURRENT)
            if FaultKind.DISCONNECT in started:
                self.local.nmt.stop_heartbeat()
                self.world.set_joint_torque(self.joint, 0.0)  # bus-off: the drive stops
            if FaultKind.DISCONNECT in ended:
                self.local.nmt.start_heartbeat(self._od_u32(0x1017, 0))

    def _watch(self) -> None:
        """Watchdog step (every 5 ms): fault windows and the heartbeat consumer."""
        if self._watchdog.wait(0.005):
            return
        self._update_faults()
        consumer = self._od_u32(0x1016, 1) if self.local is not None else 0
        timeout_s = (consumer & 0xFFFF) * 1e-3
        if timeout_s <= 0.0 or self._last_ctrl_hb < 0.0:
            return  # monitoring starts with the first heartbeat received
        lost = time.monotonic() - self._last_ctrl_hb > timeout_s
        if lost and not self._hb_lost:
            self._on_heartbeat_lost()
        elif self._hb_lost and not lost:
            self._emcy(0x0000, register=0)  # error reset: the heartbeat is back
        self._hb_lost = lost

    def _on_heartbeat_lost(self) -> None:
        option = self._od_i16(0x6007, 1)
        with self._lock:
            if self.state is DriveState.OPERATION_ENABLED:
                if option == 3:
                    self.state = DriveState.QUICK_STOP_ACTIVE
                elif option == 2:
                    self.state = DriveState.SWITCH_ON_DISABLED
                elif option == 1:
                    self.state = DriveState.FAULT
            self.world.set_joint_torque(self.joint, 0.0)
            self.applied_torque_nm = 0.0
        if FaultKind.DISCONNECT not in self._faults_on:
            self._emcy(cia402.EMCY_HEARTBEAT_LOST, register=0x11)
