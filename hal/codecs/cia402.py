"""CANopen CiA 301 / CiA 402 payloads for an Elmo Gold drive in torque mode.

PDO layouts (REFERENCE_DATA.md section 5), transmission type 1 (on SYNC):
RPDO1 0x200+id = controlword 0x6040 u16, target torque 0x6071 i16, mode 0x6060 i8;
TPDO1 0x180+id = statusword 0x6041 u16, position 0x6064 i32;
TPDO2 0x280+id = velocity 0x606C i32, actual torque 0x6077 i16.
Torques are per-mille of the rated torque 0x6076 (mN m, motor side).
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

from hal.codecs import CodecError

NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
SDO_TX_BASE = 0x580
SDO_RX_BASE = 0x600
HEARTBEAT_BASE = 0x700

NMT_START = 0x01
NMT_STOP = 0x02
NMT_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81
NMT_RESET_COMMUNICATION = 0x82
HB_BOOTUP = 0x00
HB_STOPPED = 0x04
HB_OPERATIONAL = 0x05
HB_PRE_OPERATIONAL = 0x7F

CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80

MODE_PROFILE_TORQUE = 4
MODE_CYCLIC_SYNC_TORQUE = 10

EMCY_HEARTBEAT_LOST = 0x8130
EMCY_GENERIC = 0x1000
EMCY_BUS_OFF = 0x8140
EMCY_PDO_LENGTH = 0x8210

_RPDO1 = struct.Struct("<Hhb")
_TPDO1 = struct.Struct("<Hi")
_TPDO2 = struct.Struct("<ih")
_EMCY = struct.Struct("<HB5s")
I16_MIN, I16_MAX = -32768, 32767


class DriveState(enum.Enum):
    """CiA 402 power state machine, as read from the statusword."""

    NOT_READY = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


#: (mask, value, state), checked in order.
_STATUS_PATTERNS: tuple[tuple[int, int, DriveState], ...] = (
    (0x4F, 0x00, DriveState.NOT_READY), (0x4F, 0x40, DriveState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, DriveState.READY_TO_SWITCH_ON), (0x6F, 0x23, DriveState.SWITCHED_ON),
    (0x6F, 0x27, DriveState.OPERATION_ENABLED), (0x6F, 0x07, DriveState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE), (0x4F, 0x08, DriveState.FAULT),
)
#: Statusword the drive reports in each state (voltage-enabled bit 4 set when powered).
STATUSWORD: dict[DriveState, int] = {
    DriveState.NOT_READY: 0x0000, DriveState.SWITCH_ON_DISABLED: 0x0040,
    DriveState.READY_TO_SWITCH_ON: 0x0021, DriveState.SWITCHED_ON: 0x0023,
    DriveState.OPERATION_ENABLED: 0x0027, DriveState.QUICK_STOP_ACTIVE: 0x0007,
    DriveState.FAULT_REACTION_ACTIVE: 0x000F, DriveState.FAULT: 0x0008,
}


def state_from_statusword(statusword: int) -> DriveState:
    for mask, value, state in _STATUS_PATTERNS:
        if statusword & mask == value:
            return state
    return DriveState.NOT_READY


def next_state(state: DriveState, controlword: int, previous_controlword: int) -> DriveState:
    """Drive side: the CiA 402 transition a controlword causes (a subset: no halt)."""
    if state is DriveState.FAULT:
        rising_reset = controlword & CW_FAULT_RESET and not previous_controlword & CW_FAULT_RESET
        return DriveState.SWITCH_ON_DISABLED if rising_reset else state
    if state is DriveState.FAULT_REACTION_ACTIVE:
        return DriveState.FAULT
    cw = controlword & 0x0F
    if not cw & 0x02:  # disable voltage
        return DriveState.SWITCH_ON_DISABLED
    if not cw & 0x04:  # quick stop (bit 2 low)
        if state is DriveState.OPERATION_ENABLED:
            return DriveState.QUICK_STOP_ACTIVE
        return DriveState.SWITCH_ON_DISABLED
    if state is DriveState.QUICK_STOP_ACTIVE:
        return state  # leaves only through disable voltage
    if cw == CW_SHUTDOWN:
        return DriveState.READY_TO_SWITCH_ON if state is not DriveState.NOT_READY else state
    if cw == CW_SWITCH_ON:
        if state in (DriveState.READY_TO_SWITCH_ON, DriveState.OPERATION_ENABLED):
            return DriveState.SWITCHED_ON
        return state
    if cw == CW_ENABLE_OPERATION:
        if state in (DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED):
            return DriveState.OPERATION_ENABLED
        if state is DriveState.READY_TO_SWITCH_ON:
            return DriveState.SWITCHED_ON
        return state
    return state


def encode_rpdo1(controlword: int, target_torque_permille: int, mode: int) -> bytes:
    return _RPDO1.pack(controlword, target_torque_permille, mode)


def decode_rpdo1(data: bytes) -> tuple[int, int, int]:
    if len(data) != _RPDO1.size:
        raise CodecError(f"cia402 RPDO1: {len(data)} B, expected {_RPDO1.size}")
    cw, torque, mode = _RPDO1.unpack(data)
    return int(cw), int(torque), int(mode)


def encode_tpdo1(statusword: int, position_counts: int) -> bytes:
    return _TPDO1.pack(statusword, position_counts)


def decode_tpdo1(data: bytes) -> tuple[int, int]:
    if len(data) != _TPDO1.size:
        raise CodecError(f"cia402 TPDO1: {len(data)} B, expected {_TPDO1.size}")
    sw, pos = _TPDO1.unpack(data)
    return int(sw), int(pos)


def encode_tpdo2(velocity_counts_s: int, torque_permille: int) -> bytes:
    return _TPDO2.pack(velocity_counts_s, torque_permille)


def decode_tpdo2(data: bytes) -> tuple[int, int]:
    if len(data) != _TPDO2.size:
        raise CodecError(f"cia402 TPDO2: {len(data)} B, expected {_TPDO2.size}")
    vel, torque = _TPDO2.unpack(data)
    return int(vel), int(torque)


@dataclass(frozen=True, slots=True)
class Emcy:
    code: int
    register: int
    vendor: bytes


def encode_emcy(code: int, register: int = 0x01, vendor: bytes = b"") -> bytes:
    return _EMCY.pack(code, register, vendor.ljust(5, b"\0")[:5])


def decode_emcy(data: bytes) -> Emcy:
    if len(data) != _EMCY.size:
        raise CodecError(f"cia402 EMCY: {len(data)} B, expected 8")
    code, register, vendor = _EMCY.unpack(data)
    return Emcy(int(code), int(register), bytes(vendor))


@dataclass(frozen=True, slots=True)
class TorqueScale:
    """Units of one joint: per-mille of rated motor torque <-> output N m, counts <-> rad.

    ``output_nm = permille / 1000 * rated_torque_mnm / 1000 * gear_ratio * efficiency``.
    """

    rated_torque_mnm: float
    gear_ratio: float
    efficiency: float
    counts_per_rev: int

    @property
    def nm_per_permille(self) -> float:
        return self.rated_torque_mnm * 1e-6 * self.gear_ratio * self.efficiency

    @property
    def rad_per_count(self) -> float:
        """Output radians per motor encoder count."""
        return 2.0 * math.pi / (self.counts_per_rev * self.gear_ratio)

    def permille_to_nm(self, permille: int) -> float:
        return permille * self.nm_per_permille

    def nm_to_permille(self, torque_nm: float) -> int:
        """Rounded and clamped to the i16 range (non-finite input gives 0)."""
        if not math.isfinite(torque_nm):
            return 0
        value = round(torque_nm / self.nm_per_permille)
        return max(I16_MIN, min(I16_MAX, value))

    def counts_to_rad(self, counts: int) -> float:
        return counts * self.rad_per_count

    def rad_to_counts(self, angle_rad: float) -> int:
        return round(angle_rad / self.rad_per_count)
