"""The object dictionary both sides of the CiA 402 link use (driver's
``RemoteNode``, emulator's ``LocalNode``): the CiA 301 communication objects a
master reads at start-up (device type, error register and history, identity,
heartbeat, four RPDOs and four TPDOs) and the CiA 402 objects this project
configures, maps or checks, so no vendor EDS file is needed to run.

Elmo values are marked ``[verify]`` where they are not from an Elmo document.
"""

from __future__ import annotations

from typing import Any, cast

from canopen import objectdictionary as od
from canopen.objectdictionary import ODArray, ODRecord, ODVariable

DEVICE_TYPE_SERVO = 0x00020192  # CiA 402 (0x0192), servo drive (type 0x02)
PROFILE_402 = 0x0192
#: Identity 0x1018. Elmo Motion Control's CANopen vendor id [verify on the fitted drive];
#: product code and revision are placeholders [verify].
ELMO_VENDOR_ID = 0x0000009A
ELMO_PRODUCT_CODE = 0x00010000
ELMO_REVISION = 0x00010001
#: 0x6502 supported drive modes (CiA 402 bit per mode): pp, pv, tq, hm, ip, csp, csv, cst
#: as Elmo Gold drives list them [verify]; vl (bit 1) is not supported.
SUPPORTED_MODES_ELMO = 0x0001 | 0x0004 | 0x0008 | 0x0020 | 0x0040 | 0x0080 | 0x0100 | 0x0200
#: mode of operation (0x6060 value) -> its 0x6502 bit
MODE_BITS = {1: 0x0001, 2: 0x0002, 3: 0x0004, 4: 0x0008, 6: 0x0020, 7: 0x0040, 8: 0x0080,
             9: 0x0100, 10: 0x0200}
N_PDOS = 4


def _var(name: str, index: int, data_type: int, default: int = 0, subindex: int = 0,
         access: str = "rw", mappable: bool = False) -> ODVariable:
    var = ODVariable(name, index, subindex)
    var.data_type = data_type
    var.default = default
    var.access_type = access
    var.pdo_mappable = mappable
    return var


def _pdo_records(target: od.ObjectDictionary, com_base: int, map_base: int, cob_base: int,
                 count: int, node_id: int) -> None:
    for n in range(count):
        com = ODRecord(f"PDO {n + 1} communication", com_base + n)
        # PDOs 1 and 2 are valid by default, 3 and 4 exist but are not (bit 31), as on
        # drives whose default mapping uses the first two
        cob = cob_base + 0x100 * n + node_id | (0 if n < 2 else 0x80000000)
        for sub, name, dtype, default in (
            (0, "Highest sub-index", od.UNSIGNED8, 6),
            (1, "COB-ID", od.UNSIGNED32, cob),
            (2, "Transmission type", od.UNSIGNED8, 1),
            (3, "Inhibit time", od.UNSIGNED16, 0),
            (5, "Event timer", od.UNSIGNED16, 0),
            (6, "SYNC start value", od.UNSIGNED8, 0),
        ):
            com.add_member(_var(name, com_base + n, dtype, default, sub))
        target.add_object(com)
        mapping = ODRecord(f"PDO {n + 1} mapping", map_base + n)
        mapping.add_member(_var("Number of entries", map_base + n, od.UNSIGNED8, 0, 0))
        for sub in range(1, 9):
            mapping.add_member(_var(f"Entry {sub}", map_base + n, od.UNSIGNED32, 0, sub))
        target.add_object(mapping)


def build_object_dictionary(node_id: int, rated_torque_mnm: int = 1000,
                            serial_number: int | None = None) -> od.ObjectDictionary:
    """The dictionary of one drive; ``rated_torque_mnm`` is the drive's 0x6076."""
    d = od.ObjectDictionary()
    d.node_id = node_id
    d.add_object(_var("Device type", 0x1000, od.UNSIGNED32, DEVICE_TYPE_SERVO, access="ro"))
    d.add_object(_var("Error register", 0x1001, od.UNSIGNED8, 0, access="ro", mappable=True))
    history = ODArray("Pre-defined error field", 0x1003)
    history.add_member(_var("Number of errors", 0x1003, od.UNSIGNED8, 0, 0, access="rw"))
    for sub in range(1, 9):
        history.add_member(_var(f"Standard error field {sub}", 0x1003, od.UNSIGNED32, 0, sub,
                                access="ro"))
    d.add_object(history)
    name = ODVariable("Manufacturer device name", 0x1008)
    name.data_type = od.VISIBLE_STRING
    name.default = cast(Any, "Gold Servo Drive (emulated)")  # canopen types defaults as numbers
    name.access_type = "const"
    d.add_object(name)
    consumer = ODArray("Consumer heartbeat time", 0x1016)
    consumer.add_member(_var("Number of entries", 0x1016, od.UNSIGNED8, 1, 0, access="ro"))
    consumer.add_member(_var("Consumer 1", 0x1016, od.UNSIGNED32, 0, 1))
    d.add_object(consumer)
    d.add_object(_var("Producer heartbeat time", 0x1017, od.UNSIGNED16, 0))
    identity = ODRecord("Identity object", 0x1018)
    for sub, label, value in ((0, "Highest sub-index", 4), (1, "Vendor-ID", ELMO_VENDOR_ID),
                              (2, "Product code", ELMO_PRODUCT_CODE),
                              (3, "Revision number", ELMO_REVISION),
                              (4, "Serial number", serial_number if serial_number is not None
                               else 0x00100000 + node_id)):
        identity.add_member(_var(label, 0x1018, od.UNSIGNED8 if sub == 0 else od.UNSIGNED32,
                                 value, sub, access="ro"))
    d.add_object(identity)
    _pdo_records(d, 0x1400, 0x1600, 0x200, N_PDOS, node_id)
    _pdo_records(d, 0x1800, 0x1A00, 0x180, N_PDOS, node_id)
    for label, index, dtype, default, access, mappable in (
        ("Abort connection option code", 0x6007, od.INTEGER16, 1, "rw", False),
        ("Error code", 0x603F, od.UNSIGNED16, 0, "ro", True),
        ("Controlword", 0x6040, od.UNSIGNED16, 0, "rw", True),
        ("Statusword", 0x6041, od.UNSIGNED16, 0, "ro", True),
        ("Quick stop option code", 0x605A, od.INTEGER16, 2, "rw", False),
        ("Shutdown option code", 0x605B, od.INTEGER16, 0, "rw", False),
        ("Disable operation option code", 0x605C, od.INTEGER16, 1, "rw", False),
        ("Fault reaction option code", 0x605E, od.INTEGER16, 2, "rw", False),
        ("Modes of operation", 0x6060, od.INTEGER8, 0, "rw", True),
        ("Modes of operation display", 0x6061, od.INTEGER8, 0, "ro", True),
        ("Position actual value", 0x6064, od.INTEGER32, 0, "ro", True),
        ("Velocity actual value", 0x606C, od.INTEGER32, 0, "ro", True),
        ("Target torque", 0x6071, od.INTEGER16, 0, "rw", True),
        ("Rated torque", 0x6076, od.UNSIGNED32, rated_torque_mnm, "rw", False),
        ("Torque actual value", 0x6077, od.INTEGER16, 0, "ro", True),
        ("Supported drive modes", 0x6502, od.UNSIGNED32, SUPPORTED_MODES_ELMO, "ro", False),
    ):
        d.add_object(_var(label, index, dtype, default, access=access, mappable=mappable))
    return d


def mapping_entry(index: int, subindex: int, bits: int) -> int:
    """The u32 a PDO mapping parameter holds for one mapped object."""
    return index << 16 | subindex << 8 | bits


RPDO1_MAP = (mapping_entry(0x6040, 0, 16), mapping_entry(0x6071, 0, 16), mapping_entry(0x6060, 0, 8))
TPDO1_MAP = (mapping_entry(0x6041, 0, 16), mapping_entry(0x6064, 0, 32))
TPDO2_MAP = (mapping_entry(0x606C, 0, 32), mapping_entry(0x6077, 0, 16))
