"""The object dictionary both sides of the CiA 402 link use (driver's
``RemoteNode``, emulator's ``LocalNode``): only the objects this project
configures or maps, so no vendor EDS file is needed to run.
"""

from __future__ import annotations

from canopen import objectdictionary as od
from canopen.objectdictionary import ODArray, ODRecord, ODVariable

DEVICE_TYPE_SERVO = 0x00020192  # CiA 402 servo drive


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
        for sub, name, dtype, default in (
            (0, "Highest sub-index", od.UNSIGNED8, 6),
            (1, "COB-ID", od.UNSIGNED32, cob_base + 0x100 * n + node_id),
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


def build_object_dictionary(node_id: int, rated_torque_mnm: int = 1000) -> od.ObjectDictionary:
    """The dictionary of one drive; ``rated_torque_mnm`` is the drive's 0x6076."""
    d = od.ObjectDictionary()
    d.node_id = node_id
    d.add_object(_var("Device type", 0x1000, od.UNSIGNED32, DEVICE_TYPE_SERVO, access="ro"))
    d.add_object(_var("Error register", 0x1001, od.UNSIGNED8, 0, access="ro"))
    consumer = ODArray("Consumer heartbeat time", 0x1016)
    consumer.add_member(_var("Number of entries", 0x1016, od.UNSIGNED8, 1, 0, access="ro"))
    consumer.add_member(_var("Consumer 1", 0x1016, od.UNSIGNED32, 0, 1))
    d.add_object(consumer)
    d.add_object(_var("Producer heartbeat time", 0x1017, od.UNSIGNED16, 0))
    _pdo_records(d, 0x1400, 0x1600, 0x200, 2, node_id)
    _pdo_records(d, 0x1800, 0x1A00, 0x180, 2, node_id)
    for name, index, dtype, default, access in (
        ("Abort connection option code", 0x6007, od.INTEGER16, 1, "rw"),
        ("Error code", 0x603F, od.UNSIGNED16, 0, "ro"),
        ("Controlword", 0x6040, od.UNSIGNED16, 0, "rw"),
        ("Statusword", 0x6041, od.UNSIGNED16, 0, "ro"),
        ("Quick stop option code", 0x605A, od.INTEGER16, 2, "rw"),
        ("Modes of operation", 0x6060, od.INTEGER8, 0, "rw"),
        ("Modes of operation display", 0x6061, od.INTEGER8, 0, "ro"),
        ("Position actual value", 0x6064, od.INTEGER32, 0, "ro"),
        ("Velocity actual value", 0x606C, od.INTEGER32, 0, "ro"),
        ("Target torque", 0x6071, od.INTEGER16, 0, "rw"),
        ("Rated torque", 0x6076, od.UNSIGNED32, rated_torque_mnm, "rw"),
        ("Torque actual value", 0x6077, od.INTEGER16, 0, "ro"),
    ):
        d.add_object(_var(name, index, dtype, default, access=access, mappable=True))
    return d


def mapping_entry(index: int, subindex: int, bits: int) -> int:
    """The u32 a PDO mapping parameter holds for one mapped object."""
    return index << 16 | subindex << 8 | bits


RPDO1_MAP = (mapping_entry(0x6040, 0, 16), mapping_entry(0x6071, 0, 16), mapping_entry(0x6060, 0, 8))
TPDO1_MAP = (mapping_entry(0x6041, 0, 16), mapping_entry(0x6064, 0, 32))
TPDO2_MAP = (mapping_entry(0x606C, 0, 32), mapping_entry(0x6077, 0, 16))
