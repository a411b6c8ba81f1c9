"""Elmo Gold drive over CANopen CiA 402, cyclic torque mode.

``start()`` meets the drive as a CiA 301 master does: NMT reset communication
and wait for the boot-up message; check the device type 0x1000 (CiA 402) and
the identity 0x1018 (vendor, and product code when configured); SDO
configuration (producer heartbeat 0x1017, the controller as heartbeat consumer
0x1016 with abort option 0x6007 = quick stop, quick-stop option 0x605A, rated
torque 0x6076 read back); the operating mode only if 0x6502 lists it, written
to 0x6060 and confirmed on 0x6061; PDO mapping through ``canopen`` (RPDO1 /
TPDO1 / TPDO2 of REFERENCE_DATA.md, transmission type 1), read back through
SDO and compared; NMT start. A drive that answers otherwise is refused with a
:class:`DriveError` naming what it answered. ``enable()`` runs 0x06 -> 0x07 -> 0x0F until the statusword reads
operation enabled. Every tick ``command_torque`` sends RPDO1 (the master sends
SYNC when all drives on the bus have written). TPDO payloads are decoded by
:mod:`hal.codecs.cia402` into a single-slot mailbox: on the bus's notifier thread
during start-up, in the loop's ``poll`` once :meth:`ElmoDrive.enter_loop` has
stopped that thread.
EMCY and the drive's heartbeat are watched; with ``auto_recover`` a fault is
reset (rising edge of bit 7) and the drive re-enabled, otherwise it stays
disabled until :meth:`reset_fault`.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time

import canopen
from pydantic import Field

from framework.signals import Health, JointState, SampleMeta
from hal.codecs import cia402
from hal.codecs.cia402 import DriveState, TorqueScale
from hal.codecs.cia402_od import (
    ELMO_VENDOR_ID,
    MODE_BITS,
    PROFILE_402,
    RPDO1_MAP,
    TPDO1_MAP,
    TPDO2_MAP,
    build_object_dictionary,
)
from hal.drivers.base import DeviceContext, DriverConfig, StreamingDevice
from hal.drivers.canopen_master import CanopenMaster, master_for, release_master
from hal.errors import DeviceOpenError
from hal.interfaces import JointActuator
from hal.transports.can_bus import (
    CanBusConfig,
    FrameCallback,
    SharedCanBus,
    acquire_bus,
    release_bus,
)

log = logging.getLogger(__name__)
_STOPPED = frozenset({DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE, DriveState.QUICK_STOP_ACTIVE})
#: States an enable request passes through on its way to operation enabled.
#: The controlword that takes each state one step towards operation enabled.
_ENABLE_STEP = {
    DriveState.SWITCH_ON_DISABLED: cia402.CW_SHUTDOWN,
    DriveState.READY_TO_SWITCH_ON: cia402.CW_SWITCH_ON,
    DriveState.SWITCHED_ON: cia402.CW_ENABLE_OPERATION,
    DriveState.OPERATION_ENABLED: cia402.CW_ENABLE_OPERATION,
}
#: The TPDO layouts of hal.codecs.cia402 (statusword u16, position i32; velocity i32, torque i16).
_TPDO1_S, _TPDO2_S = struct.Struct("<Hi"), struct.Struct("<ih")
_TPDO1_SIZE, _TPDO1_UNPACK = _TPDO1_S.size, _TPDO1_S.unpack
_TPDO2_SIZE, _TPDO2_UNPACK = _TPDO2_S.size, _TPDO2_S.unpack
#: DriveState per statusword seen (cia402.state_from_statusword tries its patterns in order).
_STATES: dict[int, DriveState] = {}
_ENABLING = frozenset({DriveState.SWITCH_ON_DISABLED, DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON})


class DriveError(DeviceOpenError):
    """A drive cannot be configured or enabled (names the joint and node)."""


class ElmoConfig(DriverConfig):
    can: CanBusConfig = Field(default_factory=CanBusConfig)
    node_id: int = Field(ge=1, le=127)
    joint: str = Field(min_length=1, description="joint of the device file (gear, rated torque)")
    controller_node_id: int = Field(100, ge=1, le=127, description="heartbeat id of this computer")
    controller_heartbeat_ms: int = Field(20, ge=1, le=1000)
    consumer_timeout_ms: int = Field(100, ge=1, le=10000, description="drive quick-stops after this")
    drive_heartbeat_ms: int = Field(50, ge=1, le=1000)
    mode: int = Field(cia402.MODE_CYCLIC_SYNC_TORQUE, description="0x6060: 4 profile, 10 cyclic sync torque")
    enable_timeout_s: float = Field(1.0, gt=0.0)
    boot_timeout_s: float = Field(2.0, gt=0.0, description="boot-up after NMT reset communication")
    expected_vendor_id: int | None = Field(ELMO_VENDOR_ID, ge=0,
                                           description="0x1018:1 must read this (None: any)")
    expected_product_code: int | None = Field(None, ge=0, description="0x1018:2 (None: any)")
    quick_stop_option: int = Field(6, ge=0, le=8, description=(
        "0x605A: 6 = quick-stop ramp, then stay in quick stop active (recovery is the "
        "master's decision)"))
    auto_recover: bool = Field(False, description="reset faults and re-enable without an operator")
    recover_interval_s: float = Field(0.2, gt=0.0)
    rated_torque_mnm: float | None = Field(None, gt=0.0, description="override; default: read 0x6076")
    gear_ratio: float | None = Field(None, gt=0.0)
    efficiency: float | None = Field(None, gt=0.0, le=1.0)
    counts_per_rev: int | None = Field(None, gt=0)


class ElmoDrive(StreamingDevice[JointState], JointActuator):
    Config = ElmoConfig
    RECEIVER_THREAD = False  # TPDOs arrive from the shared bus (notifier, then the loop's poll)
    config: ElmoConfig

    def __init__(self, name: str, config: ElmoConfig, context: DeviceContext) -> None:
        super().__init__(name, config, context)
        self.scale = self._scale(config, context)
        self._units = (self.scale, self.scale.rad_per_count, self.scale.nm_per_permille)
        # Bounds past which a TPDO is a corrupt frame, not a joint state: half a turn beyond
        # the mechanical range, 4x the rated speed, 2x the peak torque (None: no device file).
        spec = getattr(context.device.joints, config.joint, None) if context.device else None
        self._plausible: tuple[float, float, float, float] | None = None
        if spec is not None:
            self._plausible = (spec.position_min_rad - math.pi, spec.position_max_rad + math.pi,
                               4.0 * spec.velocity_max_rad_s, 2.0 * spec.torque_limit_nm)
        #: TPDO samples refused as implausible (also in stats.errors).
        self.implausible = 0
        self.node_id = config.node_id
        self._bus: SharedCanBus | None = None
        self.master: CanopenMaster | None = None
        self.node: canopen.RemoteNode | None = None
        self.drive_state = DriveState.NOT_READY
        self._want_enabled = False
        self._last_cw = 0
        self._tpdo1: tuple[int, int] | None = None  # (statusword, position) awaiting TPDO2
        self._sync_base = 0
        self._last_heartbeat_s = -math.inf
        self._booted = threading.Event()
        #: what the drive reported at start: device type, identity, supported modes
        self.identity: dict[str, int] = {}
        self.emcy: cia402.Emcy | None = None
        self.emcy_count = 0
        #: Set when the drive faults or quick-stops without auto_recover: stays
        #: disabled until enable() or reset_fault().
        self._latched = False
        self._last_recover_s = -math.inf
        self._enable_requested_s = -math.inf
        self.recoveries = 0
        self._lock = threading.Lock()

    @staticmethod
    def _scale(config: ElmoConfig, context: DeviceContext) -> TorqueScale:
        spec = getattr(context.device.joints, config.joint, None) if context.device else None
        values = {
            "rated_torque_mnm": config.rated_torque_mnm or (spec.rated_torque_mnm if spec else None),
            "gear_ratio": config.gear_ratio or (spec.gear_ratio if spec else None),
            "efficiency": config.efficiency or (spec.efficiency if spec else None),
            "counts_per_rev": config.counts_per_rev or (spec.encoder_counts_per_rev if spec else None),
        }
        missing = [k for k, v in values.items() if v is None]
        if missing:
            raise DriveError(f"drive '{config.joint}': {missing} unknown (no device file joint "
                             f"'{config.joint}' and no override in params)")
        return TorqueScale(float(values["rated_torque_mnm"]), float(values["gear_ratio"]),  # type: ignore[arg-type]
                           float(values["efficiency"]), int(values["counts_per_rev"]))  # type: ignore[arg-type]

    # lifecycle --------------------------------------------------------------------
    def _open(self) -> None:
        cfg = self.config
        self._bus = acquire_bus(cfg.can)
        self.master = master_for(self._bus, cfg.controller_node_id, cfg.controller_heartbeat_ms,
                                 self._clock)
        self.node = canopen.RemoteNode(self.node_id, build_object_dictionary(self.node_id))
        self.master.network.add_node(self.node)
        for can_id, handler in self._subscriptions():
            self._bus.subscribe(can_id, handler)
        try:
            self._configure()
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
            raise DriveError(f"drive '{self.name}' (node {self.node_id} on {cfg.can.channel}): "
                             f"configuration failed: {exc}") from exc
        self.master.register(self.node_id)
        self._sync_base = self.master.sync_count

    def _subscriptions(self) -> list[tuple[int, FrameCallback]]:
        n = self.node_id
        return [(cia402.TPDO1_BASE + n, self._on_tpdo1), (cia402.TPDO2_BASE + n, self._on_tpdo2),
                (cia402.EMCY_BASE + n, self._on_emcy), (cia402.HEARTBEAT_BASE + n, self._on_heartbeat)]

    def _refuse(self, what: str) -> DriveError:
        return DriveError(f"drive '{self.name}' (node {self.node_id} on {self.config.can.channel}): "
                          f"{what}; not enabled")

    def _configure(self) -> None:
        node, cfg = self.node, self.config
        assert node is not None and self.master is not None
        # A known state whatever the drive did before: reset communication, wait for boot-up.
        self._booted.clear()
        node.nmt.send_command(cia402.NMT_RESET_COMMUNICATION)
        if not self._booted.wait(cfg.boot_timeout_s):
            raise self._refuse(f"no boot-up message within {cfg.boot_timeout_s} s of NMT reset "
                               "communication (not powered, wrong node id or bit rate?)")
        device_type = int(node.sdo[0x1000].raw)
        if device_type & 0xFFFF != PROFILE_402:
            raise self._refuse(f"device type 0x{device_type:08X} is not a CiA 402 drive")
        identity = node.sdo[0x1018]
        vendor, product = int(identity[1].raw), int(identity[2].raw)
        self.identity = {"device_type": device_type, "vendor_id": vendor, "product_code": product,
                         "revision": int(identity[3].raw), "serial": int(identity[4].raw)}
        if cfg.expected_vendor_id is not None and vendor != cfg.expected_vendor_id:
            raise self._refuse(f"vendor id 0x{vendor:08X}, expected 0x{cfg.expected_vendor_id:08X}")
        if cfg.expected_product_code is not None and product != cfg.expected_product_code:
            raise self._refuse(f"product code 0x{product:08X}, expected "
                               f"0x{cfg.expected_product_code:08X}")
        supported = int(node.sdo[0x6502].raw)
        self.identity["supported_modes"] = supported
        bit = MODE_BITS.get(cfg.mode, 0)
        if not bit or supported & bit != bit:
            raise self._refuse(f"mode {cfg.mode} is not among its supported modes 0x{supported:04X}")
        node.sdo[0x1017].raw = cfg.drive_heartbeat_ms
        node.sdo[0x1016][1].raw = cfg.controller_node_id << 16 | cfg.consumer_timeout_ms
        node.sdo[0x6007].raw = 3  # abort connection -> quick stop
        node.sdo[0x605A].raw = cfg.quick_stop_option
        node.sdo[0x6060].raw = cfg.mode
        deadline = time.monotonic() + 0.5
        while int(node.sdo[0x6061].raw) != cfg.mode:
            if time.monotonic() > deadline:
                raise self._refuse(f"0x6061 shows mode {int(node.sdo[0x6061].raw)} after 0x6060 "
                                   f"was set to {cfg.mode}")
            time.sleep(0.01)
        rated = int(node.sdo[0x6076].raw)
        if cfg.rated_torque_mnm is None and abs(rated - self.scale.rated_torque_mnm) > 0.5:
            log.warning("drive %s: 0x6076 reads %d mNm, device file says %.0f; using the drive's",
                        self.name, rated, self.scale.rated_torque_mnm)
            self.scale = TorqueScale(float(rated), self.scale.gear_ratio, self.scale.efficiency,
                                     self.scale.counts_per_rev)
        self._map_pdos(node)
        self._verify_pdos(node)
        node.nmt.send_command(cia402.NMT_START)

    def _map_pdos(self, node: canopen.RemoteNode) -> None:
        layout = {("rpdo", 1): (0x6040, 0x6071, 0x6060), ("tpdo", 1): (0x6041, 0x6064),
                  ("tpdo", 2): (0x606C, 0x6077)}
        for (kind, number), objects in layout.items():
            pdo_map = getattr(node, kind)[number]
            pdo_map.clear()
            for index in objects:
                pdo_map.add_variable(index)
            pdo_map.cob_id = pdo_map.predefined_cob_id
            pdo_map.trans_type = 1
            pdo_map.enabled = True
            pdo_map.save()
        # The hot path decodes TPDOs with the codec; drop canopen's own per-variable decoding.
        assert self.master is not None
        for number in (1, 2):
            self.master.network.unsubscribe(node.tpdo[number].cob_id)

    def _verify_pdos(self, node: canopen.RemoteNode) -> None:
        """Read the mapping back through SDO: the drive must hold what was written."""
        expected = {(0x1400, 0x1600): (cia402.RPDO1_BASE, RPDO1_MAP),
                    (0x1800, 0x1A00): (cia402.TPDO1_BASE, TPDO1_MAP),
                    (0x1801, 0x1A01): (cia402.TPDO2_BASE, TPDO2_MAP)}
        for (com, mapping), (cob_base, entries) in expected.items():
            read = tuple(int(node.sdo[mapping][sub].raw)
                         for sub in range(1, int(node.sdo[mapping][0].raw) + 1))
            cob, trans = int(node.sdo[com][1].raw), int(node.sdo[com][2].raw)
            if read != entries or cob & 0x800007FF != cob_base + self.node_id or trans != 1:
                raise self._refuse(
                    f"PDO 0x{mapping:04X} reads back as {[hex(e) for e in read]}, COB-ID 0x{cob:08X}, "
                    f"transmission type {trans}; written {[hex(e) for e in entries]}, "
                    f"0x{cob_base + self.node_id:03X}, 1")

    def _close(self) -> None:
        if self._bus is None:
            return
        for can_id, handler in self._subscriptions():
            self._bus.unsubscribe(can_id, handler)
        if self.master is not None:
            if self.node is not None:
                self._bus.send(cia402.NMT_ID, bytes([cia402.NMT_PRE_OPERATIONAL, self.node_id]))
                self.master.network.pop(self.node_id, None)
            self.master.unregister(self.node_id)
            release_master(self.master)
        release_bus(self._bus)
        self._bus = None
        self.master = None
        self.node = None

    def enable(self) -> None:
        """Before the loop runs (start-up): run the enable sequence and wait for
        operation enabled; raises :class:`DriveError` on timeout. Once the loop writes
        every tick (e.g. the layer re-enabling drives that were lost): only ask, and the
        next ticks' controlwords carry the sequence out, so a tick never waits here."""
        self._want_enabled = True
        self._latched = False
        if self.master is not None and self.master.loop_started:
            self._enable_requested_s = time.monotonic()  # carried out by the ticks: see _fault_reason
            return
        deadline = time.monotonic() + self.config.enable_timeout_s
        while time.monotonic() < deadline:
            self._send_rpdo(0.0)
            assert self.master is not None and self._bus is not None
            self.master.sync()
            time.sleep(0.004)
            self._bus.poll()  # the statusword, if the notifier no longer receives
            if self.drive_state is DriveState.OPERATION_ENABLED:
                return
        raise DriveError(f"drive '{self.name}' (node {self.node_id}) did not reach operation "
                         f"enabled within {self.config.enable_timeout_s} s "
                         f"(state: {self.drive_state.value})")

    def disable(self) -> None:
        """Zero torque and shut down the power stage (does not block)."""
        self._want_enabled = False
        if self._bus is not None and self.master is not None:
            self._send_rpdo(0.0)
            self.master.sync()

    def reset_fault(self) -> None:
        """Operator action: reset a fault and re-enable (non-blocking, over the next ticks)."""
        self._latched = False
        self._want_enabled = True
        self._enable_requested_s = time.monotonic()

    def enter_loop(self) -> None:
        """Stop the bus's notifier thread (start-up only: the SDO client is done);
        the loop's :meth:`poll` receives from now on."""
        if self._bus is not None:
            self._bus.stop_notifier()

    # per tick ---------------------------------------------------------------------
    def poll(self, now_s: float) -> None:
        if self.master is not None and self.master.first_drive() == self.node_id:
            self.master.poll(now_s)  # once per tick per bus: receive, then SYNC if needed

    def command_torque(self, torque_nm: float, now_s: float) -> None:
        if self.master is None:
            return
        self._send_rpdo(torque_nm)
        self.master.note_written(self.node_id)

    def _send_rpdo(self, torque_nm: float) -> None:
        cw = self._controlword()
        torque = self.scale.nm_to_permille(torque_nm) if self._powered() else 0
        self._last_cw = cw
        assert self._bus is not None
        # held until the SYNC that follows (one write per tick on an SLCAN adapter)
        self._bus.send(cia402.RPDO1_BASE + self.node_id, cia402.encode_rpdo1(cw, torque, self.config.mode),
                       flush=False)

    def _powered(self) -> bool:
        return self._want_enabled and self.drive_state is DriveState.OPERATION_ENABLED

    def _controlword(self) -> int:
        state = self.drive_state
        if not self._want_enabled or self._latched:
            return 0 if state is DriveState.FAULT else cia402.CW_SHUTDOWN
        if state is DriveState.FAULT:
            return self._fault_reset_edge()
        if state is DriveState.QUICK_STOP_ACTIVE:
            return cia402.CW_DISABLE_VOLTAGE  # quick stop -> switch on disabled, then re-enable
        return _ENABLE_STEP.get(state, cia402.CW_SHUTDOWN)

    def _fault_reset_edge(self) -> int:
        """0 then 0x80 on successive ticks (a rising edge of bit 7), rate limited."""
        now = time.monotonic()
        if self._last_cw & cia402.CW_FAULT_RESET or now - self._last_recover_s < self.config.recover_interval_s:
            return 0
        self._last_recover_s = now
        self.recoveries += 1
        return cia402.CW_FAULT_RESET

    # receive path (the bus's dispatch: notifier thread at start-up, then the loop) ----
    def _on_tpdo1(self, can_id: int, data: bytes, timestamp: float) -> None:
        # = cia402.decode_tpdo1 and state_from_statusword, inline (the loop's tick): the
        # length check, one unpack, the state from a per-statusword cache
        if len(data) != _TPDO1_SIZE:
            self.stats.errors += 1
            return
        statusword, position = _TPDO1_UNPACK(data)
        state = _STATES.get(statusword)
        if state is None:
            state = _STATES[statusword] = cia402.state_from_statusword(statusword)
        stopped = _STOPPED
        if state in stopped and self.drive_state not in stopped and not self.config.auto_recover:
            self._latched = True
        self.drive_state = state
        if self._tpdo1 is not None:
            self.stats.dropped += 1  # a TPDO1 without its TPDO2 (duplicate, or TPDO2 lost)
        self._tpdo1 = (statusword, position)

    def _on_tpdo2(self, can_id: int, data: bytes, timestamp: float) -> None:
        # TPDOs carry no SYNC counter, so a sample is a TPDO1 followed by a TPDO2.
        if len(data) != _TPDO2_SIZE:  # = cia402.decode_tpdo2, inline
            self.stats.errors += 1
            return
        velocity, torque = _TPDO2_UNPACK(data)
        first, self._tpdo1 = self._tpdo1, None
        master = self.master
        if first is None or master is None:
            self.stats.dropped += 1  # a TPDO2 without its TPDO1
            return
        bus = self._bus
        now = bus.rx_time_s if bus is not None and bus.rx_time_s is not None else self._clock()
        scale = self.scale
        if self._units[0] is not scale:  # the scale's factors, computed once per scale
            self._units = (scale, scale.rad_per_count, scale.nm_per_permille)
        _scale, rad_per_count, nm_per_permille = self._units
        seq = self.stats.received + 1
        position_rad = first[1] * rad_per_count  # = scale.counts_to_rad(first[1])
        velocity_rad_s = velocity * rad_per_count
        torque_nm = torque * nm_per_permille  # = scale.permille_to_nm(torque)
        bounds = self._plausible
        if not (math.isfinite(position_rad) and math.isfinite(velocity_rad_s)
                and math.isfinite(torque_nm)) or (bounds is not None and not (
                    bounds[0] <= position_rad <= bounds[1] and abs(velocity_rad_s) <= bounds[2]
                    and abs(torque_nm) <= bounds[3])):
            self.stats.errors += 1
            self.implausible += 1
            return
        state = JointState(self.config.joint, position_rad, velocity_rad_s, torque_nm,
                           SampleMeta(master.last_sync_s, now, seq, *self._sample_health()))
        self._publish(state, now, master.last_sync_s)

    def _sample_health(self) -> tuple[Health, str]:
        reason = self._fault_reason()
        return (Health.FAULT, reason) if reason else (Health.OK, "")

    def _on_emcy(self, can_id: int, data: bytes, timestamp: float) -> None:
        try:
            emcy = cia402.decode_emcy(data)
        except ValueError:
            self.stats.errors += 1
            return
        if emcy.code == 0:
            self.emcy = None  # error reset
            return
        self.emcy = emcy
        self.emcy_count += 1
        log.warning("drive %s: EMCY 0x%04X (register 0x%02X)", self.name, emcy.code, emcy.register)

    def _on_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        if data[:1] == bytes([cia402.HB_BOOTUP]):
            self._booted.set()  # a boot-up is not a heartbeat: the producer starts later
            return
        self._last_heartbeat_s = time.monotonic()

    # state ------------------------------------------------------------------------
    def _fault_reason(self) -> str:
        now = time.monotonic()
        hb_limit = 3.0 * self.config.drive_heartbeat_ms * 1e-3
        if self._bus is not None and now - self._last_heartbeat_s > hb_limit:
            return f"drive heartbeat lost ({(now - self._last_heartbeat_s) * 1e3:.0f} ms)"
        if self.drive_state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            code = f" (EMCY 0x{self.emcy.code:04X})" if self.emcy else ""
            return f"drive in {self.drive_state.value}{code}"
        if self._want_enabled and self.drive_state is not DriveState.OPERATION_ENABLED:
            # An enable the loop asked for takes a few ticks (one controlword per SYNC); a
            # fault during it would make the safety layer disable the drives again, every
            # other tick for good (seen under load in the emulated trial, base and new). The
            # drive applies no torque until operation enabled (_powered); beyond the enable
            # timeout, or on any other path (quick stop, auto recovery), it is a fault.
            enabling = now - self._enable_requested_s <= self.config.enable_timeout_s
            if not (enabling and self.drive_state in _ENABLING):
                return f"drive not enabled ({self.drive_state.value})"
        if self.emcy is not None:
            return f"EMCY 0x{self.emcy.code:04X}"
        return ""

    def _lost(self) -> int | None:
        if self.master is None:
            return None
        # every SYNC since start should have produced one sample (one may be in flight)
        expected = self.master.sync_count - self._sync_base
        return max(0, expected - self.stats.received - 1)
