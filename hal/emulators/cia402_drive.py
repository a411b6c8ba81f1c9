"""CiA 301 / CiA 402 drive emulator (an Elmo Gold as seen from the bus).

CiA 301 (communication):

- NMT lifecycle: boot-up message (0x700+id, 0x00) at power-on and after reset
  node / reset communication, then pre-operational; start, stop, enter
  pre-operational. SDO is answered in pre-operational and operational only,
  PDOs are processed in operational only; the heartbeat (0x1017) carries the
  state in every state. Reset node restores every object to its default,
  reset communication the communication objects (0x1000-0x1FFF).
- A live object dictionary (a canopen ``LocalNode``'s store with read
  callbacks): the statusword, modes display, position, velocity and torque
  read by SDO are the values the TPDOs carry; the error register 0x1001, the
  pre-defined error field 0x1003 (newest first, cleared by writing 0 to
  sub-index 0) and the error code 0x603F follow every EMCY.
- Identity 0x1018 and device type 0x1000 (CiA 402 servo drive).
- PDOs as the master maps them (4 RPDOs, 4 TPDOs): COB-ID valid bit, the
  transmission type (0 acyclic synchronous, 1-240 every n-th SYNC; 254/255 are
  sent on SYNC too: no event timer here), the mapping from 0x16xx / 0x1Axx at
  the time of the frame. Mapping is changed as CiA 301 prescribes (PDO made
  invalid, sub-index 0 set to 0, entries written, sub-index 0 set to the count);
  anything else is answered with an SDO abort. An RPDO whose length does not
  match its mapping is not processed and raises EMCY 0x8210.
- SDO aborts: object / sub-index does not exist (0x06020000 / 0x06090011),
  read-only (0x06010002), length (0x06070010) from canopen's SDO server;
  value range (0x06090030: unsupported mode, bad transmission type, mapping a
  valid PDO, a COB-ID change on a valid PDO); not mappable (0x06040041);
  mapping longer than 8 bytes (0x06040042).
- Heartbeat consumer of the controller (0x1016) with the abort connection
  option 0x6007 (1 fault, 2 disable voltage, 3 quick stop), EMCY 0x8130 on loss.
- EMCY with the error register (CiA 301 bit per error class), error reset
  (code 0x0000) when the cause is gone.

CiA 402 (drive): the full power state machine with its controlword commands
(shutdown, switch on, enable / disable operation, disable voltage, quick stop,
fault reset on the rising edge of bit 7), the quick-stop option code 0x605A
(0 disable drive function; 1-4 stop, then switch on disabled; 5-8 stop and stay
in quick stop active, from where enable operation resumes), fault reaction
active (torque off) for ``STOP_TIME_S`` and then fault (0x605E is stored, every
reaction is the same),
supported modes 0x6502 and the modes display 0x6061 following 0x6060 (torque
is applied in profile torque 4 and cyclic synchronous torque 10). Statusword
bits: the state bits, voltage enabled (4) while the power stage may be on,
quick stop (5, active low), remote (9).

Stopping takes ``STOP_TIME_S`` in the quick stop and fault reactions (the
emulator has no motion profile) [verify against an Elmo's ramps].

Faults: frame kinds on the TPDOs (corruption = a wrong-length frame, since a
real CAN controller drops bit errors), ``device_fault`` = a drive fault with
EMCY 0x2310 (reset only after the window), ``disconnect`` = bus-off (silent,
deaf, no heartbeat), ``stale`` = no TPDOs while the heartbeat continues.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from typing import Any

import canopen
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from hal.codecs import cia402
from hal.codecs.cia402 import DriveState, TorqueScale
from hal.codecs.cia402_od import (
    MODE_BITS,
    N_PDOS,
    RPDO1_MAP,
    SUPPORTED_MODES_ELMO,
    TPDO1_MAP,
    TPDO2_MAP,
    build_object_dictionary,
)
from hal.faults import FaultChannel, FaultKind, FaultPlan, FaultyLink
from hal.interfaces import WorldSensors
from hal.transports.can_bus import CanBusConfig, SharedCanBus, open_bus
from hal.transports.receiver import ReceiverThread

log = logging.getLogger(__name__)
EMCY_OVER_CURRENT = 0x2310
STOP_TIME_S = 0.02

NMT_INITIALISING, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0, 4, 5, 127
PDO_NOT_VALID = 1 << 31
ABORT_VALUE_RANGE = 0x06090030
ABORT_NOT_MAPPABLE = 0x06040041
ABORT_MAPPING_LENGTH = 0x06040042
_POWERED = (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED,
            DriveState.QUICK_STOP_ACTIVE)


def error_register_bits(code: int) -> int:
    """CiA 301 error register 0x1001 bits for an EMCY error code (bit 0: generic, always)."""
    bits = 0x01
    group = code >> 12
    if group == 0x2:
        bits |= 0x02  # current
    elif group == 0x3:
        bits |= 0x04  # voltage
    elif group == 0x4:
        bits |= 0x08  # temperature
    elif code >> 8 in (0x81, 0x82):
        bits |= 0x10  # communication
    elif group == 0xF:
        bits |= 0x80  # manufacturer specific
    return bits


def controlword_command(cw: int) -> str:
    """The CiA 402 device control command a controlword encodes (bit 7 handled apart)."""
    if cw & 0x02 == 0:
        return "disable_voltage"  # x x x x x x 0 x
    if cw & 0x06 == 0x02:
        return "quick_stop"  # x x x x x 0 1 x
    if cw & 0x07 == 0x06:
        return "shutdown"  # x x x x x 1 1 0
    if cw & 0x0F == 0x07:
        return "switch_on"  # also: disable operation
    return "enable_operation"  # x x x x 1 1 1 1


class Cia402DriveEmulator:
    def __init__(self, world: WorldSensors, joint: str, node_id: int, can: CanBusConfig,
                 scale: TorqueScale, faults: FaultChannel | None = None,
                 bus: SharedCanBus | None = None, serial_number: int | None = None,
                 supported_modes: int = SUPPORTED_MODES_ELMO) -> None:
        """``bus``: an existing bus to sit on (an SLCAN gateway's); by default the
        emulator opens its own instance of ``can``."""
        self.world = world
        self.joint = joint
        self.node_id = node_id
        self.can = can
        self.scale = scale
        self.serial_number = serial_number
        self.supported_modes = supported_modes
        self.faults = faults or FaultPlan().channel(joint)
        self.state = DriveState.NOT_READY
        self._cw = 0
        self._lock = threading.RLock()
        self._bus: SharedCanBus | None = None
        self._given_bus = bus
        self._subscriptions: list[tuple[int, Any]] = []
        self._rpdo_ids: dict[int, int] = {}  # cob id -> RPDO number (0-based)
        self.local: canopen.LocalNode | None = None
        self._watchdog = ReceiverThread(f"cia402-{joint}", self._watch)
        self.nmt_state = NMT_INITIALISING
        self._last_ctrl_hb = -1.0
        self._hb_lost = False
        self._faults_on: frozenset[FaultKind] = frozenset()
        self._state_since = time.monotonic()
        self._actual = (0, 0, 0)  # position counts, velocity counts/s, torque per-mille
        self._mode_display = 0
        self._error_code = 0
        self._error_register = 0
        self._history: list[int] = []
        self._active_errors: set[int] = set()
        self._sync_count = 0
        self.syncs = 0
        self.applied_torque_nm = 0.0
        self.emcy_sent: list[int] = []
        self.bootups = 0
        self.rpdo_length_errors = 0
        self.max_heartbeat_gap_s = 0.0
        self.links: dict[int, FaultyLink] = {}

    # lifecycle --------------------------------------------------------------------
    def start(self) -> None:
        if self._bus is not None:
            return
        # A private bus instance (python-can's virtual bus never echoes to the sender),
        # or the gateway's bus when one is given. canopen's Network only sends here: every
        # frame reaches this emulator through its own subscriptions (SDO only while the
        # NMT state allows it).
        self._bus = self._given_bus or SharedCanBus(self.can, open_bus(self.can))
        network = canopen.Network(self._bus.bus)
        self.local = canopen.LocalNode(self.node_id, build_object_dictionary(
            self.node_id, round(self.scale.rated_torque_mnm), self.serial_number))
        network.add_node(self.local)
        self.local.add_read_callback(self._on_read)
        self.local.add_write_callback(self._on_write)
        self.links = {
            cob: FaultyLink(self.faults, self._sender(cob), corrupt=lambda d: d[:-1])
            for cob in (cia402.TPDO1_BASE + self.node_id, cia402.TPDO2_BASE + self.node_id)
        }
        self._subscriptions = [(cia402.SYNC_ID, self._on_sync), (cia402.NMT_ID, self._on_nmt),
                               (cia402.SDO_RX_BASE + self.node_id, self._on_sdo)]
        self._subscriptions += [(cia402.HEARTBEAT_BASE + ctrl_id, self._on_controller_heartbeat)
                                for ctrl_id in range(1, 128) if ctrl_id != self.node_id]
        for can_id, handler in self._subscriptions:
            self._bus.subscribe(can_id, handler)
        self._boot(reset_application=True)
        self._watchdog.start()

    def stop(self) -> None:
        self._watchdog.stop()
        if self.local is not None:
            self.local.nmt.stop_heartbeat()
        if self._bus is not None:
            self._set_rpdo_subscriptions({})
            if self._given_bus is None:
                self._bus.close()
            else:  # the bus stays with its owner: just step off it
                for can_id, handler in self._subscriptions:
                    self._bus.unsubscribe(can_id, handler)
            self._bus = None

    def _sender(self, cob_id: int):  # type: ignore[no-untyped-def]
        def transmit(data: bytes) -> None:
            if self._bus is not None:
                self._bus.send(cob_id, data)
        return transmit

    # NMT --------------------------------------------------------------------------
    def _boot(self, reset_application: bool) -> None:
        """Power-on, reset node (application + communication) or reset communication."""
        assert self.local is not None
        with self._lock:
            self.local.nmt.stop_heartbeat()
            store = self.local.data_store
            for index in list(store):
                if reset_application or 0x1000 <= index <= 0x1FFF:
                    del store[index]
            if reset_application:
                self._set_state(DriveState.NOT_READY)
                self._mode_display = 0
                self._cw = 0
                self._set_state(DriveState.SWITCH_ON_DISABLED)  # transition 1: initialised
            self._set_nmt(NMT_INITIALISING)
            if self._bus is not None and FaultKind.DISCONNECT not in self._faults_on:
                self._bus.send(cia402.HEARTBEAT_BASE + self.node_id, bytes([cia402.HB_BOOTUP]))
            self.bootups += 1
            self._set_nmt(NMT_PRE_OPERATIONAL)
            self._refresh_rpdos()
            heartbeat_ms = self._od_u32(0x1017, 0)
            if heartbeat_ms:
                self.local.nmt.start_heartbeat(heartbeat_ms)

    def _set_nmt(self, state: int) -> None:
        assert self.local is not None
        self.nmt_state = state
        self.local.nmt._state = state  # the heartbeat producer sends this byte
        self.local.nmt.update_heartbeat()

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        if len(data) != 2 or data[1] not in (0, self.node_id):
            return
        if FaultKind.DISCONNECT in self._faults_on:
            return
        command = data[0]
        if command == cia402.NMT_START:
            self._set_nmt(NMT_OPERATIONAL)
        elif command == cia402.NMT_STOP:
            self._set_nmt(NMT_STOPPED)
        elif command == cia402.NMT_PRE_OPERATIONAL:
            self._set_nmt(NMT_PRE_OPERATIONAL)
        elif command == cia402.NMT_RESET_NODE:
            self._boot(reset_application=True)
        elif command == cia402.NMT_RESET_COMMUNICATION:
            self._boot(reset_application=False)

    def _on_sdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        if FaultKind.DISCONNECT in self._faults_on or self.local is None:
            return
        if self.nmt_state in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL):
            self.local.sdo.on_request(can_id, data, timestamp)

    # object dictionary ------------------------------------------------------------
    def _od_u32(self, index: int, subindex: int, default: int | None = None) -> int:
        """The stored (or default) value of an unsigned object."""
        assert self.local is not None
        raw = self.local.data_store.get(index, {}).get(subindex)
        if raw is None:
            if default is not None:
                return default
            obj = self._od_var(index, subindex)
            return int(obj.default or 0) if obj is not None else 0
        return int.from_bytes(raw, "little", signed=False)

    def _od_i16(self, index: int, default: int | None = None) -> int:
        assert self.local is not None
        raw = self.local.data_store.get(index, {}).get(0)
        if raw is None:
            if default is not None:
                return default
            obj = self._od_var(index, 0)
            return int(obj.default or 0) if obj is not None else 0
        return int(struct.unpack("<h", raw)[0])

    def _od_var(self, index: int, subindex: int) -> ODVariable | None:
        assert self.local is not None
        od = self.local.object_dictionary
        if index not in od:
            return None
        obj = od[index]
        if isinstance(obj, ODVariable):
            return obj if subindex == 0 else None
        return obj.get(subindex)

    def _store(self, index: int, subindex: int, value: int) -> None:
        """Write a value the drive itself changes (no SDO checks)."""
        assert self.local is not None
        var = self._od_var(index, subindex)
        if var is not None:
            self.local.data_store.setdefault(index, {})[subindex] = var.encode_raw(value)

    def statusword(self) -> int:
        word = cia402.STATUSWORD[self.state] | 0x0200  # bit 9: remote
        if self.state in _POWERED:
            word |= 0x0010  # voltage enabled
        return word

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        """Live values: what SDO reads and the TPDOs carry come from the same state."""
        if index == 0x6041:
            return self.statusword()
        if index == 0x6061:
            return self._mode_display
        if index == 0x6502:
            return self.supported_modes
        if index in (0x6064, 0x606C, 0x6077):
            return self._actual[(0x6064, 0x606C, 0x6077).index(index)]
        if index == 0x1001:
            return self._error_register
        if index == 0x603F:
            return self._error_code
        if index == 0x1003:
            if subindex == 0:
                return len(self._history)
            return self._history[subindex - 1] if subindex <= len(self._history) else 0
        return None

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        """SDO writes: refuse what the drive would refuse (the abort code reaches the master)."""
        value = int.from_bytes(data, "little", signed=False) if len(data) <= 4 else 0
        if index == 0x6060:
            mode = int.from_bytes(data, "little", signed=True)
            if not self._mode_supported(mode):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self._mode_display = mode
        elif index == 0x6040:
            with self._lock:
                self._apply_controlword(value)
        elif index == 0x1003 and subindex == 0:
            if value != 0:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self._history.clear()
        elif 0x1400 <= index < 0x1400 + N_PDOS or 0x1800 <= index < 0x1800 + N_PDOS:
            self._check_communication(index, subindex, value)
        elif 0x1600 <= index < 0x1600 + N_PDOS or 0x1A00 <= index < 0x1A00 + N_PDOS:
            self._check_mapping_write(index, subindex, value)

    def _check_communication(self, index: int, subindex: int, value: int) -> None:
        if subindex == 1:
            old = self._od_u32(index, 1)
            if not old & PDO_NOT_VALID and not value & PDO_NOT_VALID and (old ^ value) & 0x7FF:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # CiA 301: change the id while invalid
            if index < 0x1800:
                ids = {c: n for c, n in self._rpdo_ids.items() if n != index - 0x1400}
                if not value & PDO_NOT_VALID:
                    ids[value & 0x7FF] = index - 0x1400
                self._set_rpdo_subscriptions(ids)
        elif subindex == 2 and not (value <= 240 or value in (254, 255)):
            raise SdoAbortedError(ABORT_VALUE_RANGE)

    def _check_mapping_write(self, index: int, subindex: int, value: int) -> None:
        com = index - 0x1600 + 0x1400 if index < 0x1A00 else index - 0x1A00 + 0x1800
        if not self._od_u32(com, 1) & PDO_NOT_VALID:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # mapping a valid PDO [verify code on Elmo]
        if subindex == 0:
            if value > 8:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            bits = 0
            for sub in range(1, value + 1):
                entry = self._od_u32(index, sub)
                self._mappable(entry)
                bits += entry & 0xFF
            if bits > 64:
                raise SdoAbortedError(ABORT_MAPPING_LENGTH)
        else:
            if self._od_u32(index, 0):
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # sub-index 0 must be 0 first
            self._mappable(value)

    def _mappable(self, entry: int) -> None:
        var = self._od_var(entry >> 16, entry >> 8 & 0xFF)
        if var is None or not var.pdo_mappable or len(var) != (entry & 0xFF):
            raise SdoAbortedError(ABORT_NOT_MAPPABLE)

    def _mode_supported(self, mode: int) -> bool:
        bit = MODE_BITS.get(mode)
        return bit is not None and self.supported_modes & bit == bit

    # PDOs -------------------------------------------------------------------------
    def _mapping(self, map_index: int) -> list[tuple[int, int, int]]:
        out = []
        for sub in range(1, self._od_u32(map_index, 0) + 1):
            entry = self._od_u32(map_index, sub)
            out.append((entry >> 16, entry >> 8 & 0xFF, entry & 0xFF))
        return out

    def _refresh_rpdos(self) -> None:
        ids = {}
        for n in range(N_PDOS):
            cob = self._od_u32(0x1400 + n, 1)
            if not cob & PDO_NOT_VALID:
                ids[cob & 0x7FF] = n
        self._set_rpdo_subscriptions(ids)

    def _set_rpdo_subscriptions(self, ids: dict[int, int]) -> None:
        if self._bus is None:
            return
        for cob in self._rpdo_ids:
            self._bus.unsubscribe(cob, self._on_rpdo)
        self._rpdo_ids = dict(ids)
        for cob in self._rpdo_ids:
            self._bus.subscribe(cob, self._on_rpdo)

    def _on_rpdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        if FaultKind.DISCONNECT in self._faults_on or self.nmt_state != NMT_OPERATIONAL:
            return
        n = self._rpdo_ids.get(can_id)
        if n is None:
            return
        mapping = self._mapping(0x1600 + n)
        if len(data) != sum(bits for _i, _s, bits in mapping) // 8:
            self.rpdo_length_errors += 1
            self._emcy(cia402.EMCY_PDO_LENGTH, persistent=False)  # not processed (CiA 301)
            return
        # Stored now, applied on the next SYNC (transmission type 1: synchronous).
        offset = 0
        with self._lock:
            for index, sub, bits in mapping:
                n_bytes = bits // 8
                raw = data[offset:offset + n_bytes]
                offset += n_bytes
                var = self._od_var(index, sub)
                if var is None:
                    continue
                if index == 0x6060:
                    mode = int.from_bytes(raw, "little", signed=True)
                    if self._mode_supported(mode):
                        self._mode_display = mode
                    else:
                        continue
                assert self.local is not None
                self.local.data_store.setdefault(index, {})[sub] = bytes(raw)

    def _send_tpdos(self) -> None:
        assert self.local is not None
        for n in range(N_PDOS):
            cob = self._od_u32(0x1800 + n, 1)
            if cob & PDO_NOT_VALID:
                continue
            trans = self._od_u32(0x1800 + n, 2)
            if 1 <= trans <= 240 and self._sync_count % trans:
                continue
            mapping = self._mapping(0x1A00 + n)
            if not mapping:
                continue
            payload = b"".join(self.local.get_data(i, s)[:bits // 8] for i, s, bits in mapping)
            cob_id = cob & 0x7FF
            link = self.links.get(cob_id)
            if link is not None:
                link.send(payload)
            elif self._bus is not None:
                self._bus.send(cob_id, payload)

    # bus handlers (notifier thread) -----------------------------------------------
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
        if FaultKind.DISCONNECT in self._faults_on or self.nmt_state != NMT_OPERATIONAL:
            return
        with self._lock:
            self.syncs += 1
            self._sync_count += 1
            self._apply_controlword(self._od_u32(0x6040, 0))
            self._apply_torque()
        for link in self.links.values():
            link.flush()
        if FaultKind.STALE in self._faults_on:
            return
        _t, q, qd, tau = self.world.joint_reading(self.joint)
        scale = self.scale
        velocity = max(-(2**31), min(2**31 - 1, round(qd / scale.rad_per_count)))
        self._actual = (scale.rad_to_counts(q), velocity, scale.nm_to_permille(tau))
        self._send_tpdos()

    @property
    def mapping_ok(self) -> bool:
        """The PDOs are mapped as this project's driver maps them (RPDO1, TPDO1, TPDO2)."""
        if self.local is None:
            return False
        maps = ((0x1600, RPDO1_MAP), (0x1A00, TPDO1_MAP), (0x1A01, TPDO2_MAP))
        return all(tuple(self._od_u32(index, sub + 1) for sub in range(self._od_u32(index, 0)))
                   == expected for index, expected in maps)

    # CiA 402 power state machine (under the lock) ------------------------------------
    def _set_state(self, state: DriveState) -> None:
        if state is not self.state:
            self.state = state
            self._state_since = time.monotonic()

    def _apply_controlword(self, cw: int) -> None:
        previous, self._cw = self._cw, cw
        state = self.state
        if state is DriveState.FAULT:
            if cw & cia402.CW_FAULT_RESET and not previous & cia402.CW_FAULT_RESET:
                if FaultKind.DEVICE_FAULT in self._faults_on:
                    return  # the cause persists: a reset does not clear it
                self._set_state(DriveState.SWITCH_ON_DISABLED)  # transition 15
                self._clear_error(EMCY_OVER_CURRENT)
                self._error_code = 0
            return
        if state in (DriveState.FAULT_REACTION_ACTIVE, DriveState.NOT_READY):
            return
        command = controlword_command(cw)
        if command == "disable_voltage":
            self._set_state(DriveState.SWITCH_ON_DISABLED)  # 7, 9, 10, 12
        elif command == "quick_stop":
            if state is DriveState.OPERATION_ENABLED:
                self._quick_stop()  # 11
            elif state in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON):
                self._set_state(DriveState.SWITCH_ON_DISABLED)  # 7, 10
        elif state is DriveState.QUICK_STOP_ACTIVE:
            if command == "enable_operation" and self._od_i16(0x605A) >= 5:
                self._set_state(DriveState.OPERATION_ENABLED)  # 16
        elif command == "shutdown":
            if state in (DriveState.SWITCH_ON_DISABLED, DriveState.SWITCHED_ON,
                         DriveState.OPERATION_ENABLED):
                self._set_state(DriveState.READY_TO_SWITCH_ON)  # 2, 6, 8
        elif command == "switch_on":
            if state in (DriveState.READY_TO_SWITCH_ON, DriveState.OPERATION_ENABLED):
                self._set_state(DriveState.SWITCHED_ON)  # 3, 5
        elif command == "enable_operation":
            if state is DriveState.SWITCHED_ON:
                self._set_state(DriveState.OPERATION_ENABLED)  # 4
            elif state is DriveState.READY_TO_SWITCH_ON:
                self._set_state(DriveState.SWITCHED_ON)  # 3 (4 follows on the next command)

    def _quick_stop(self) -> None:
        if self._od_i16(0x605A) == 0:
            self._set_state(DriveState.SWITCH_ON_DISABLED)  # disable drive function at once
        else:
            self._set_state(DriveState.QUICK_STOP_ACTIVE)

    def _apply_torque(self) -> None:
        enabled = (self.state is DriveState.OPERATION_ENABLED
                   and self._mode_display in (cia402.MODE_PROFILE_TORQUE, cia402.MODE_CYCLIC_SYNC_TORQUE))
        torque = struct.unpack("<h", self.local.data_store.get(0x6071, {}).get(0, b"\0\0"))[0] \
            if self.local is not None else 0
        self.applied_torque_nm = self.scale.permille_to_nm(torque) if enabled else 0.0
        self.world.set_joint_torque(self.joint, self.applied_torque_nm)

    # errors -----------------------------------------------------------------------
    def _emcy(self, code: int, persistent: bool = True) -> None:
        """Raise an error: 0x1001 / 0x1003 / 0x603F follow, EMCY with the error register.
        A transient error (a bad PDO) is reported once and leaves no active error."""
        if persistent:
            self._active_errors.add(code)
        self._error_register = 0
        for active in self._active_errors:
            self._error_register |= error_register_bits(active)
        self._error_code = code
        self._history.insert(0, code)
        del self._history[8:]
        if persistent:
            self._send_emcy(code)
        else:
            self._send_emcy(code, self._error_register | error_register_bits(code))

    def _clear_error(self, code: int) -> None:
        if code not in self._active_errors:
            return
        self._active_errors.discard(code)
        self._error_register = 0
        for active in self._active_errors:
            self._error_register |= error_register_bits(active)
        self._send_emcy(0x0000)  # error reset, with what remains in the register

    def _send_emcy(self, code: int, register: int | None = None) -> None:
        self.emcy_sent.append(code)
        if self._bus is not None and FaultKind.DISCONNECT not in self._faults_on:
            self._bus.send(cia402.EMCY_BASE + self.node_id, cia402.encode_emcy(
                code, self._error_register if register is None else register))

    # faults, reactions and the heartbeat consumer ------------------------------------
    def _fault(self, code: int) -> None:
        """Transition 13: fault reaction active, then fault (the watchdog completes it)."""
        self._set_state(DriveState.FAULT_REACTION_ACTIVE)
        self.world.set_joint_torque(self.joint, 0.0)
        self.applied_torque_nm = 0.0
        self._emcy(code)

    def _update_faults(self) -> None:
        states = self.faults.states()
        started, ended = states - self._faults_on, self._faults_on - states
        self._faults_on = states
        assert self.local is not None
        with self._lock:
            if FaultKind.DEVICE_FAULT in started:
                self._fault(EMCY_OVER_CURRENT)
            if FaultKind.DISCONNECT in started:
                self.local.nmt.stop_heartbeat()
                self.world.set_joint_torque(self.joint, 0.0)  # bus-off: the drive stops
            if FaultKind.DISCONNECT in ended:
                self.local.nmt.start_heartbeat(self._od_u32(0x1017, 0))

    def _watch(self) -> None:
        """Watchdog step (every 5 ms): fault windows, stop reactions, the heartbeat consumer."""
        if self._watchdog.wait(0.005):
            return
        self._update_faults()
        with self._lock:
            self._complete_reactions()
        consumer = self._od_u32(0x1016, 1) if self.local is not None else 0
        timeout_s = (consumer & 0xFFFF) * 1e-3
        if timeout_s <= 0.0 or self._last_ctrl_hb < 0.0:
            return  # monitoring starts with the first heartbeat received
        lost = time.monotonic() - self._last_ctrl_hb > timeout_s
        if lost and not self._hb_lost:
            self._on_heartbeat_lost()
        elif self._hb_lost and not lost:
            with self._lock:
                self._clear_error(cia402.EMCY_HEARTBEAT_LOST)  # the heartbeat is back
        self._hb_lost = lost

    def _complete_reactions(self) -> None:
        held = time.monotonic() - self._state_since
        if self.state is DriveState.FAULT_REACTION_ACTIVE and held >= STOP_TIME_S:
            self._set_state(DriveState.FAULT)  # transition 14
        elif (self.state is DriveState.QUICK_STOP_ACTIVE and held >= STOP_TIME_S
              and 1 <= self._od_i16(0x605A) <= 4):
            self._set_state(DriveState.SWITCH_ON_DISABLED)  # stopped: transition 12
        if self.state in (DriveState.QUICK_STOP_ACTIVE, DriveState.FAULT_REACTION_ACTIVE,
                          DriveState.FAULT):
            self.world.set_joint_torque(self.joint, 0.0)
            self.applied_torque_nm = 0.0

    def _on_heartbeat_lost(self) -> None:
        option = self._od_i16(0x6007)
        with self._lock:
            if self.state is DriveState.OPERATION_ENABLED:
                if option == 3:
                    self._quick_stop()
                elif option == 2:
                    self._set_state(DriveState.SWITCH_ON_DISABLED)
                elif option == 1:
                    self._set_state(DriveState.FAULT_REACTION_ACTIVE)
            self.world.set_joint_torque(self.joint, 0.0)
            self.applied_torque_nm = 0.0
            if FaultKind.DISCONNECT not in self._faults_on:
                self._emcy(cia402.EMCY_HEARTBEAT_LOST)
