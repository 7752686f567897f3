"""The EPOS4 objects this project uses: indices, one table, the shipped EDS and SDO abort names.

The table below is the single source of the object dictionary; ``firmware_bridge/epos4.eds``
is generated from it (``python -m firmware_bridge.epos4_od --write``) and a test checks they
agree. Driver and emulator both load the EDS with ``canopen.import_od``. Units are the drive's:
positions in encoder counts (increments), velocities in rpm of the motor, accelerations in
rpm/s, currents in mA, times in ms unless a name says otherwise.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "ABORT_CODES",
    "EDS_PATH",
    "OBJECTS",
    "ObjectSpec",
    "SubSpec",
    "abort_name",
    "eds_text",
    "write_eds",
]

EDS_PATH = Path(__file__).with_name("epos4.eds")

# Communication objects (CiA 301)
DEVICE_TYPE = 0x1000
ERROR_REGISTER = 0x1001
COB_ID_SYNC = 0x1005
DEVICE_NAME = 0x1008
CONSUMER_HEARTBEAT = 0x1016
PRODUCER_HEARTBEAT = 0x1017
IDENTITY = 0x1018
RPDO_COMM = 0x1400
RPDO_MAP = 0x1600
TPDO_COMM = 0x1800
TPDO_MAP = 0x1A00
# Device profile objects (CiA 402) and EPOS4 specific ones
CURRENT_ACTUAL = 0x30D1  # sub 1 averaged, sub 2 actual; INTEGER32 mA
ERROR_CODE = 0x603F
CONTROLWORD = 0x6040
STATUSWORD = 0x6041
MODES_OF_OPERATION = 0x6060
MODES_DISPLAY = 0x6061
POSITION_ACTUAL = 0x6064
FOLLOWING_ERROR_WINDOW = 0x6065
VELOCITY_ACTUAL = 0x606C
TARGET_POSITION = 0x607A
SOFTWARE_LIMIT = 0x607D  # sub 1 min, sub 2 max; INTEGER32 counts
MAX_PROFILE_VELOCITY = 0x607F
MAX_MOTOR_SPEED = 0x6080
INTERPOLATION_PERIOD = 0x60C2  # sub 1 value, sub 2 index (-3: ms)
MAX_ACCELERATION = 0x60C5

MAXON_VENDOR_ID = 0x000000FB
DEVICE_TYPE_SERVO = 0x00020192  # CiA 402, servo drive
PDO_COUNT = 4
PDO_MAX_ENTRIES = 8
COB_ID_INVALID = 0x80000000  # bit 31 of a PDO COB-ID: PDO does not exist / disabled

# data type codes (CiA 301)
INTEGER8, INTEGER16, INTEGER32 = 0x02, 0x03, 0x04
UNSIGNED8, UNSIGNED16, UNSIGNED32 = 0x05, 0x06, 0x07
VISIBLE_STRING = 0x09
_TYPE_BITS = {INTEGER8: 8, INTEGER16: 16, INTEGER32: 32, UNSIGNED8: 8, UNSIGNED16: 16,
              UNSIGNED32: 32}


@dataclass(frozen=True)
class SubSpec:
    """One variable: sub-index, name, CiA 301 data type, access, default, PDO-mappable."""

    sub: int
    name: str
    dtype: int
    access: str
    default: int | str
    pdo: bool = False

    @property
    def bits(self) -> int:
        """Size in bits (numeric types)."""
        return _TYPE_BITS[self.dtype]


@dataclass(frozen=True)
class ObjectSpec:
    """One object: a VAR (one SubSpec with sub 0) or an ARRAY/RECORD of SubSpecs."""

    index: int
    name: str
    kind: str  # "VAR" | "ARRAY" | "RECORD"
    subs: tuple[SubSpec, ...]


def _var(index: int, name: str, dtype: int, access: str, default: int | str,
         pdo: bool = False) -> ObjectSpec:
    return ObjectSpec(index, name, "VAR", (SubSpec(0, name, dtype, access, default, pdo),))


def _rec(index: int, name: str, kind: str, *subs: SubSpec, count: int | None = None
         ) -> ObjectSpec:
    """ARRAY/RECORD with sub 0; ``count`` overrides its default (PDO mappings: entries used)."""
    highest = max(s.sub for s in subs) if count is None else count
    access = "rw" if index in range(RPDO_MAP, RPDO_MAP + PDO_COUNT) or \
        index in range(TPDO_MAP, TPDO_MAP + PDO_COUNT) else "ro"
    return ObjectSpec(index, name, kind,
                      (SubSpec(0, "Highest sub-index supported", UNSIGNED8, access, highest),
                       *subs))


# EPOS4 default PDO mapping at boot (firmware spec): RPDO1 {6040}, RPDO3 {6040, 607A};
# TPDO1 {6041}, TPDO3 {6041, 6064}. PDO 1 is enabled, the others exist but are disabled.
_DEFAULT_RPDO_MAP = {1: (0x60400010,), 2: (0x60400010,), 3: (0x60400010, 0x607A0020),
                     4: (0x60400010,)}
_DEFAULT_TPDO_MAP = {1: (0x60410010,), 2: (0x60410010,), 3: (0x60410010, 0x60640020),
                     4: (0x60410010,)}


def _pdo_objects() -> list[ObjectSpec]:
    objs: list[ObjectSpec] = []
    for n in range(1, PDO_COUNT + 1):
        base = 0x100 * n + 0x100  # RPDO n: 0x200/0x300/0x400/0x500 + node id
        cob = base if n == 1 else base | COB_ID_INVALID
        objs.append(_rec(RPDO_COMM + n - 1, f"Receive PDO {n} parameter", "RECORD",
                         SubSpec(1, "COB-ID used by RxPDO", UNSIGNED32, "rw",
                                 f"$NODEID+0x{cob:X}"),
                         SubSpec(2, "Transmission type", UNSIGNED8, "rw", 255)))
    for n in range(1, PDO_COUNT + 1):
        entries = _DEFAULT_RPDO_MAP[n]
        objs.append(_rec(RPDO_MAP + n - 1, f"Receive PDO {n} mapping", "RECORD",
                         *(SubSpec(i, f"Mapped object {i}", UNSIGNED32, "rw",
                                   entries[i - 1] if i <= len(entries) else 0)
                           for i in range(1, PDO_MAX_ENTRIES + 1)), count=len(entries)))
    for n in range(1, PDO_COUNT + 1):
        base = 0x100 * n + 0x80  # TPDO n: 0x180/0x280/0x380/0x480 + node id
        cob = base if n == 1 else base | COB_ID_INVALID
        objs.append(_rec(TPDO_COMM + n - 1, f"Transmit PDO {n} parameter", "RECORD",
                         SubSpec(1, "COB-ID used by TxPDO", UNSIGNED32, "rw",
                                 f"$NODEID+0x{cob:X}"),
                         SubSpec(2, "Transmission type", UNSIGNED8, "rw", 255),
                         SubSpec(3, "Inhibit time", UNSIGNED16, "rw", 0),
                         SubSpec(5, "Event timer", UNSIGNED16, "rw", 0)))
    for n in range(1, PDO_COUNT + 1):
        entries = _DEFAULT_TPDO_MAP[n]
        objs.append(_rec(TPDO_MAP + n - 1, f"Transmit PDO {n} mapping", "RECORD",
                         *(SubSpec(i, f"Mapped object {i}", UNSIGNED32, "rw",
                                   entries[i - 1] if i <= len(entries) else 0)
                           for i in range(1, PDO_MAX_ENTRIES + 1)), count=len(entries)))
    return objs


OBJECTS: tuple[ObjectSpec, ...] = tuple(sorted([
    _var(DEVICE_TYPE, "Device type", UNSIGNED32, "ro", DEVICE_TYPE_SERVO),
    _var(ERROR_REGISTER, "Error register", UNSIGNED8, "ro", 0, pdo=True),
    _var(COB_ID_SYNC, "COB-ID SYNC", UNSIGNED32, "rw", 0x80),
    _var(DEVICE_NAME, "Manufacturer device name", VISIBLE_STRING, "const", "EPOS4"),
    _rec(CONSUMER_HEARTBEAT, "Consumer heartbeat time", "ARRAY",
         SubSpec(1, "Consumer heartbeat time 1", UNSIGNED32, "rw", 0)),
    _var(PRODUCER_HEARTBEAT, "Producer heartbeat time", UNSIGNED16, "rw", 0),
    _rec(IDENTITY, "Identity object", "RECORD",
         SubSpec(1, "Vendor-ID", UNSIGNED32, "ro", MAXON_VENDOR_ID),
         # Product code and revision are placeholders: the driver checks the vendor only.
         SubSpec(2, "Product code", UNSIGNED32, "ro", 0x65500000),
         SubSpec(3, "Revision number", UNSIGNED32, "ro", 0x01700000),
         SubSpec(4, "Serial number", UNSIGNED32, "ro", 0)),
    *_pdo_objects(),
    _rec(CURRENT_ACTUAL, "Current actual values", "ARRAY",
         SubSpec(1, "Current actual value averaged", INTEGER32, "ro", 0, pdo=True),
         SubSpec(2, "Current actual value", INTEGER32, "ro", 0, pdo=True)),
    _var(ERROR_CODE, "Error code", UNSIGNED16, "ro", 0, pdo=True),
    _var(CONTROLWORD, "Controlword", UNSIGNED16, "rw", 0, pdo=True),
    _var(STATUSWORD, "Statusword", UNSIGNED16, "ro", 0, pdo=True),
    _var(MODES_OF_OPERATION, "Modes of operation", INTEGER8, "rw", 0, pdo=True),
    _var(MODES_DISPLAY, "Modes of operation display", INTEGER8, "ro", 0, pdo=True),
    _var(POSITION_ACTUAL, "Position actual value", INTEGER32, "ro", 0, pdo=True),
    _var(FOLLOWING_ERROR_WINDOW, "Following error window", UNSIGNED32, "rw", 2000),
    _var(VELOCITY_ACTUAL, "Velocity actual value", INTEGER32, "ro", 0, pdo=True),
    _var(TARGET_POSITION, "Target position", INTEGER32, "rw", 0, pdo=True),
    _rec(SOFTWARE_LIMIT, "Software position limit", "ARRAY",
         SubSpec(1, "Min position limit", INTEGER32, "rw", -(1 << 31)),
         SubSpec(2, "Max position limit", INTEGER32, "rw", (1 << 31) - 1)),
    _var(MAX_PROFILE_VELOCITY, "Max profile velocity", UNSIGNED32, "rw", 25000),
    _var(MAX_MOTOR_SPEED, "Max motor speed", UNSIGNED32, "rw", 25000),
    _rec(INTERPOLATION_PERIOD, "Interpolation time period", "RECORD",
         SubSpec(1, "Interpolation time period value", UNSIGNED8, "rw", 0),
         SubSpec(2, "Interpolation time index", INTEGER8, "rw", -3)),
    _var(MAX_ACCELERATION, "Max acceleration", UNSIGNED32, "rw", 0xFFFFFFFF),
], key=lambda o: o.index))

#: SDO abort codes (CiA 301 table 22) by value.
ABORT_CODES: dict[int, str] = {
    0x05030000: "toggle bit not alternated",
    0x05040000: "SDO protocol timed out",
    0x05040001: "client/server command specifier not valid or unknown",
    0x05040005: "out of memory",
    0x06010000: "unsupported access to an object",
    0x06010001: "attempt to read a write-only object",
    0x06010002: "attempt to write a read-only object",
    0x06020000: "object does not exist in the object dictionary",
    0x06040041: "object cannot be mapped to the PDO",
    0x06040042: "number and length of mapped objects would exceed PDO length",
    0x06040043: "general parameter incompatibility",
    0x06040047: "general internal incompatibility in the device",
    0x06060000: "access failed due to a hardware error",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06070012: "data type does not match, length of service parameter too high",
    0x06070013: "data type does not match, length of service parameter too low",
    0x06090011: "sub-index does not exist",
    0x06090030: "invalid value for parameter",
    0x06090031: "value of parameter written too high",
    0x06090032: "value of parameter written too low",
    0x06090036: "maximum value is less than minimum value",
    0x060A0023: "resource not available",
    0x08000000: "general error",
    0x08000020: "data cannot be transferred or stored to the application",
    0x08000021: "data cannot be transferred or stored because of local control",
    0x08000022: "data cannot be transferred or stored because of the present device state",
    0x08000023: "object dictionary dynamic generation fails or no object dictionary present",
}


def abort_name(code: int) -> str:
    """Text of an SDO abort code (CiA 301)."""
    return ABORT_CODES.get(code, f"unknown abort code 0x{code:08X}")


def find_sub(index: int, sub: int) -> SubSpec | None:
    """The table's entry for index:sub, or None."""
    for obj in OBJECTS:
        if obj.index == index:
            for s in obj.subs:
                if s.sub == sub:
                    return s
    return None


def _fmt_default(value: int | str) -> str:
    if isinstance(value, str):
        return value
    return f"0x{value:X}" if value >= 0 else str(value)


def eds_text() -> str:
    """The EDS file text for :data:`OBJECTS` (CiA 306 layout, as canopen reads it)."""
    lines = ["[FileInfo]", "FileName=epos4.eds", "FileVersion=1", "FileRevision=0",
             "EDSVersion=4.0",
             "Description=Maxon EPOS4 objects used by tdcr-control (generated by "
             "firmware_bridge/epos4_od.py; do not edit)",
             "CreatedBy=tdcr-control", "", "[DeviceInfo]", "VendorName=maxon motor ag",
             f"VendorNumber=0x{MAXON_VENDOR_ID:X}", "ProductName=EPOS4", "BaudRate_1000=1",
             "BaudRate_500=1", "BaudRate_250=1", "SimpleBootUpSlave=1", "Granularity=8",
             f"NrOfRXPDO={PDO_COUNT}", f"NrOfTXPDO={PDO_COUNT}", "LSS_Supported=0", ""]
    groups = {"MandatoryObjects": [o for o in OBJECTS if o.index in (0x1000, 0x1001, 0x1018)],
              "OptionalObjects": [o for o in OBJECTS if o.index not in (0x1000, 0x1001, 0x1018)
                                  and (o.index < 0x2000 or o.index >= 0x6000)],
              "ManufacturerObjects": [o for o in OBJECTS if 0x2000 <= o.index < 0x6000]}
    body: list[str] = []
    for group, objs in groups.items():
        lines.append(f"[{group}]")
        lines.append(f"SupportedObjects={len(objs)}")
        lines.extend(f"{i}=0x{o.index:04X}" for i, o in enumerate(objs, 1))
        lines.append("")
        for o in objs:
            body.extend(_object_lines(o))
    return "\n".join(lines + body)


def _object_lines(o: ObjectSpec) -> list[str]:
    out: list[str] = []
    if o.kind == "VAR":
        out += [f"[{o.index:04X}]", *_var_lines(o.subs[0], 0x7), ""]
        return out
    out += [f"[{o.index:04X}]", f"ParameterName={o.name}",
            f"ObjectType={'0x8' if o.kind == 'ARRAY' else '0x9'}", f"SubNumber={len(o.subs)}",
            ""]
    for s in o.subs:
        out += [f"[{o.index:04X}sub{s.sub:X}]", *_var_lines(s, 0x7), ""]
    return out


def _var_lines(s: SubSpec, object_type: int) -> list[str]:
    return [f"ParameterName={s.name}", f"ObjectType=0x{object_type:X}",
            f"DataType=0x{s.dtype:04X}", f"AccessType={s.access}",
            f"DefaultValue={_fmt_default(s.default)}", f"PDOMapping={int(s.pdo)}"]


def write_eds(path: str | Path = EDS_PATH) -> Path:
    """Write the EDS to ``path`` (default: the shipped file); returns the path."""
    path = Path(path)
    path.write_text(eds_text())
    return path


if __name__ == "__main__":
    parser = argparse.ArgumentParser("python -m firmware_bridge.epos4_od",
                                     description="print or regenerate the shipped EPOS4 EDS")
    parser.add_argument("--write", action="store_true", help=f"write {EDS_PATH}")
    args = parser.parse_args()
    if args.write:
        print(write_eds())
    else:
        print(eds_text())
