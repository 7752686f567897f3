"""Emulated Maxon EPOS4 drives: one CANopen node per drive on the shipped EPOS4 EDS.

Each node answers NMT, runs an SDO server (canopen's ``LocalNode``, with CiA 301 abort codes
for unknown objects, read-only writes and invalid PDO configuration), boots with the EPOS4
default PDO mapping and honours remapping over SDO, applies synchronous RPDOs and sends its
TPDOs on SYNC, produces heartbeats (0x1017), consumes the master's (0x1016) and runs the CiA 402
state machine with faults (following error, software position limit, heartbeat-consumer
timeout) that raise EMCY and enter FAULT.

The emulator does not know the plant. A node exposes ``target_counts`` (what the master
commands), writable ``actual_counts``, ``actual_current_ma`` and ``actual_velocity`` and
``enabled`` (operation enabled); the group calls ``on_sync()`` on every SYNC after the RPDO data
is applied and BEFORE the TPDOs go out, so the simulator steps its plant there.

Emulator-only objects (not on a real EPOS4, so not in the EDS): 0x5FFE (u16, write an EMCY
code to inject that fault) and 0x5FFF (u8, non-zero mutes the heartbeat producer). Tests in
another process reach them over SDO on the same bus.

``python -m simulator.epos4_emulator --bus URL --rig PATH`` runs the rig's four nodes in their
own process with a stand-in follower (actual moves towards target at the plant's module speed
limit) and prints ``READY <url> nodes=1,2,3,4`` once it listens.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import struct
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import can
import canopen
from canopen.objectdictionary import ODVariable
from canopen.sdo import SdoAbortedError

from firmware_bridge import cia402
from firmware_bridge import epos4_od as eod
from firmware_bridge.cia402 import State
from firmware_bridge.emcy import pack_emcy

__all__ = ["EmulatedEpos4", "Epos4EmulatorGroup", "follower", "main"]

log = logging.getLogger(__name__)

INJECT_FAULT = 0x5FFE
MUTE_HEARTBEAT = 0x5FFF

NMT_INITIALISING, NMT_STOPPED, NMT_OPERATIONAL, NMT_PRE_OPERATIONAL = 0x00, 0x04, 0x05, 0x7F
_NMT_START, _NMT_STOP, _NMT_PRE_OP, _NMT_RESET_NODE, _NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82

EMCY_FOLLOWING_ERROR = 0x8611
EMCY_SOFTWARE_LIMIT = 0x8A82
EMCY_HEARTBEAT = 0x8130
EMCY_PDO_LENGTH = 0x8210

SUPPORTED_MODES = (1, 3, 6, 8, 9, 10)  # PPM, PVM, HMM, CSP, CSV, CST
_FMT = {eod.INTEGER8: "<b", eod.INTEGER16: "<h", eod.INTEGER32: "<i", eod.UNSIGNED8: "<B",
        eod.UNSIGNED16: "<H", eod.UNSIGNED32: "<I"}
_LIVE = {eod.STATUSWORD, eod.POSITION_ACTUAL, eod.VELOCITY_ACTUAL, eod.CURRENT_ACTUAL,
         eod.MODES_DISPLAY, eod.ERROR_REGISTER, eod.ERROR_CODE, eod.CONTROLWORD,
         eod.TARGET_POSITION}


def _abort(code: int) -> SdoAbortedError:
    return SdoAbortedError(code)


def _error_register(code: int) -> int:
    """0x1001 bits for a fault code: generic plus the CiA 301 class bit."""
    cls = code >> 12
    bit = {2: 0x02, 3: 0x04, 4: 0x08, 8: 0x10}.get(cls, 0x80)
    if code == EMCY_FOLLOWING_ERROR or code == EMCY_SOFTWARE_LIMIT:
        bit = 0x20  # device profile specific
    return 0x01 | bit


class _StrictLocalNode(canopen.LocalNode):
    """canopen's LocalNode, but a sub-index other than 0 of a VAR does not exist (0x06090011)."""

    on_stored: Callable[[], None] | None = None

    def _find_object(self, index: int, subindex: int) -> Any:
        obj = super()._find_object(index, subindex)
        if isinstance(obj, ODVariable) and obj.subindex != subindex:
            raise SdoAbortedError(0x06090011)
        return obj

    def set_data(self, index: int, subindex: int, data: bytes,
                 check_writable: bool = False) -> None:
        super().set_data(index, subindex, data, check_writable)
        if self.on_stored is not None:
            self.on_stored()


class _Pdo:
    """One configured PDO: COB-ID, transmission type and the (index, sub, struct) entries."""

    __slots__ = ("cob_id", "entries", "number", "pending", "size", "sync_count", "trans_type")

    def __init__(self, number: int, cob_id: int, trans_type: int,
                 entries: list[tuple[int, int, struct.Struct]]) -> None:
        self.number = number
        self.cob_id = cob_id
        self.trans_type = trans_type
        self.entries = entries
        self.size = sum(s.size for _, _, s in entries)
        self.sync_count = 0
        # RPDO: data waiting for the next SYNC; event-driven TPDO: the data last sent
        self.pending: bytes | None = None


class EmulatedEpos4:
    """One emulated EPOS4 node. Attributes for the plant side are documented in the module."""

    def __init__(self, node_id: int, group: Epos4EmulatorGroup) -> None:
        if not 1 <= node_id <= 127:
            raise ValueError(f"node id {node_id} out of range 1..127")
        self.id = node_id
        self._group = group
        dictionary = canopen.import_od(str(eod.EDS_PATH), node_id)
        for index, name, dtype in ((INJECT_FAULT, "Emulator inject fault", eod.UNSIGNED16),
                                   (MUTE_HEARTBEAT, "Emulator mute heartbeat", eod.UNSIGNED8)):
            var = ODVariable(name, index, 0)
            var.data_type = dtype
            var.access_type = "rw"
            var.default = 0
            dictionary.add_object(var)
        self.node = _StrictLocalNode(node_id, dictionary)
        self._cache: dict[tuple[int, int], int] = {}
        self.node.on_stored = self._cache.clear
        # canopen's SdoServer aborts with its last index, None before the first request: a
        # stray segment frame would crash it (found by the fuzz test).
        self.node.sdo._index, self.node.sdo._subindex = 0, 0
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        # NMT and heartbeat are handled here, not by canopen's timer-based NmtSlave.
        self.node._write_callbacks.remove(self.node.nmt.on_write)

        # plant-facing values
        self.target_counts = 0
        self.actual_counts = 0
        self.actual_current_ma = 0
        self.actual_velocity = 0
        # device state
        self.nmt_state = NMT_INITIALISING
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.controlword = 0
        self.error_code = 0
        self.error_register = 0
        self.heartbeat_muted = False
        self.emcy_sent: list[int] = []
        self._rpdos: list[_Pdo] = []
        self._tpdos: list[_Pdo] = []
        self._pdo_dirty = True
        self.has_async_tpdo = True  # until the first rebuild says otherwise
        self._next_heartbeat = 0.0
        self._consumer_last: float | None = None

    # ------------------------------------------------------------------ plant-facing API
    @property
    def enabled(self) -> bool:
        """True in OPERATION_ENABLED: the drive follows ``target_counts``."""
        return self.state == State.OPERATION_ENABLED

    @property
    def statusword(self) -> int:
        """Current statusword (0x6041)."""
        extra = 0
        if self.enabled and abs(self.target_counts - self.actual_counts) <= \
                max(1, self._stored(eod.FOLLOWING_ERROR_WINDOW, 0) // 10):
            extra |= cia402.SW_TARGET_REACHED
        if self.enabled and self.mode == cia402.CSP_MODE:
            extra |= cia402.SW_FOLLOWS_COMMAND
        if self.state == State.FAULT and self.error_code == EMCY_FOLLOWING_ERROR:
            extra |= cia402.SW_FOLLOWING_ERROR
        return cia402.statusword_for(self.state, extra)

    @property
    def mode(self) -> int:
        """Mode of operation (0x6060)."""
        return self._stored(eod.MODES_OF_OPERATION, 0)

    def inject_fault(self, code: int) -> None:
        """Enter FAULT with EMCY ``code`` (as a hardware error would)."""
        with self._group.lock:
            self._fault(code)

    # ------------------------------------------------------------------ object dictionary
    def _stored(self, index: int, sub: int) -> int:
        """Stored (or default) value of a numeric object; cached until the next store."""
        key = (index, sub)
        value = self._cache.get(key)
        if value is not None:
            return value
        obj = self.node._find_object(index, sub)
        try:
            value = int(obj.decode_raw(self.node.data_store[index][sub]))
        except KeyError:
            value = int(obj.default)
        self._cache[key] = value
        return value

    def _on_read(self, index: int, subindex: int, od: Any) -> int | None:
        """Live values of the objects the device computes (None: use the stored value)."""
        if index not in _LIVE:
            return None
        if index == 0x6041:
            return self.statusword
        if index == 0x6064:
            return self.actual_counts
        if index == 0x30D1:
            return self.actual_current_ma if subindex else None
        return {0x606C: self.actual_velocity, 0x6061: self.mode, 0x1001: self.error_register,
                0x603F: self.error_code, 0x6040: self.controlword,
                0x607A: self.target_counts}[index]

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        """Validate and apply an SDO write (raising SdoAbortedError refuses it)."""
        value = od.decode_raw(data) if od.data_type in _FMT else data
        if index == INJECT_FAULT:
            if value:
                self._fault(int(value))
            return
        if index == MUTE_HEARTBEAT:
            self.heartbeat_muted = bool(value)
            return
        if index == 0x6040:
            self._apply_controlword(int(value))
        elif index == 0x607A:
            self._apply_target(int(value))
        elif index == 0x6060 and value not in SUPPORTED_MODES:
            raise _abort(0x06090030)
        elif index == 0x60C2 and subindex == 2 and value != -3:
            raise _abort(0x06090030)  # EPOS4: interpolation period in whole ms only
        elif index == 0x1017:
            self._next_heartbeat = self._group.clock()
        elif index == 0x1016:
            self._consumer_last = None  # re-armed by the next heartbeat
        elif od.index in range(0x1400, 0x1404) or od.index in range(0x1800, 0x1804):
            self._check_pdo_comm(index, subindex, int(value))
        elif od.index in range(0x1600, 0x1604) or od.index in range(0x1A00, 0x1A04):
            self._check_pdo_map(index, subindex, int(value))

    def _pdo_valid(self, comm_index: int) -> bool:
        return not self._stored(comm_index, 1) & eod.COB_ID_INVALID

    def _check_pdo_comm(self, index: int, sub: int, value: int) -> None:
        if sub == 1:
            old = self._stored(index, 1)
            if not old & eod.COB_ID_INVALID and not value & eod.COB_ID_INVALID and \
                    (old & 0x7FF) != (value & 0x7FF):
                raise _abort(0x06090030)  # a valid PDO's COB-ID cannot change
            if value & 0x20000000:
                raise _abort(0x06090030)  # 29-bit identifiers unsupported
            if not value & eod.COB_ID_INVALID:
                self._check_mapping_length(index + 0x200, self._stored(index + 0x200, 0))
        elif sub == 2:
            rx = index < 0x1800
            ok = value <= 240 or value in ((254, 255) if rx else (252, 253, 254, 255))
            if not ok:
                raise _abort(0x06090030)
        self._pdo_dirty = True

    def _check_pdo_map(self, index: int, sub: int, value: int) -> None:
        comm = index - 0x200
        if self._pdo_valid(comm):
            raise _abort(0x08000022)  # mapping changes only while the PDO is disabled
        if sub == 0:
            if value > eod.PDO_MAX_ENTRIES:
                raise _abort(0x06090031)
            self._check_mapping_length(index, value)
        else:
            if self._stored(index, 0) != 0:
                raise _abort(0x08000022)  # sub 0 must be 0 while entries are written
            if value:
                self._mapped_struct(value, rx=index < 0x1A00)
        self._pdo_dirty = True

    def _mapped_struct(self, entry: int, rx: bool) -> tuple[int, int, struct.Struct]:
        index, sub, bits = entry >> 16, entry >> 8 & 0xFF, entry & 0xFF
        obj = self.node._find_object(index, sub)  # raises 0x06020000 / 0x06090011
        if not obj.pdo_mappable or (rx and not obj.writable) or (not rx and not obj.readable):
            raise _abort(0x06040041)
        if obj.data_type not in _FMT or len(obj) != bits:
            raise _abort(0x06040043)
        return index, sub, struct.Struct(_FMT[obj.data_type])

    def _check_mapping_length(self, map_index: int, count: int) -> None:
        total = 0
        for i in range(1, count + 1):
            entry = self._stored(map_index, i)
            total += self._mapped_struct(entry, rx=map_index < 0x1A00)[2].size
        if total > 8:
            raise _abort(0x06040042)

    def _rebuild_pdos(self) -> None:
        self._rpdos, self._tpdos = [], []
        for n in range(eod.PDO_COUNT):
            for comm, mapping, out in ((0x1400 + n, 0x1600 + n, self._rpdos),
                                       (0x1800 + n, 0x1A00 + n, self._tpdos)):
                cob = self._stored(comm, 1)
                if cob & eod.COB_ID_INVALID:
                    continue
                count = self._stored(mapping, 0)
                try:
                    entries = [self._mapped_struct(self._stored(mapping, i), mapping < 0x1A00)
                               for i in range(1, count + 1)]
                except SdoAbortedError:
                    log.warning("node %d: PDO 0x%04X maps a bad entry; PDO ignored", self.id,
                                mapping)
                    continue
                out.append(_Pdo(n + 1, cob & 0x7FF, self._stored(comm, 2), entries))
        self._pdo_dirty = False
        self.has_async_tpdo = any(p.trans_type >= 254 for p in self._tpdos)
        self._group._routes_dirty = True

    def rpdo_cob_ids(self) -> list[int]:
        """COB-IDs of this node's enabled RPDOs (current configuration)."""
        if self._pdo_dirty:
            self._rebuild_pdos()
        return [p.cob_id for p in self._rpdos]

    # ------------------------------------------------------------------ CiA 402 behaviour
    def _apply_controlword(self, cw: int) -> None:
        prev_state = self.state
        self.state = cia402.device_transition(self.state, cw, self.controlword)
        self.controlword = cw & 0xFFFF
        if self.state == State.OPERATION_ENABLED and prev_state != State.OPERATION_ENABLED:
            self.target_counts = self.actual_counts  # no jump on enable
        if prev_state == State.FAULT and self.state != State.FAULT:
            self.error_code = 0
            self.error_register = 0
            self._consumer_last = None
            self.target_counts = self.actual_counts
            self._send_emcy(0, 0)

    def _apply_target(self, counts: int) -> None:
        if not self.enabled:
            return  # CSP: the target is ignored unless operation is enabled
        lo, hi = self._stored(eod.SOFTWARE_LIMIT, 1), self._stored(eod.SOFTWARE_LIMIT, 2)
        if lo < hi and not lo <= counts <= hi:
            self._fault(EMCY_SOFTWARE_LIMIT)
            return
        self.target_counts = counts

    def _fault(self, code: int) -> None:
        if self.state == State.FAULT and self.error_code == code:
            return
        self.state = State.FAULT
        self.error_code = code
        self.error_register = _error_register(code)
        self.target_counts = self.actual_counts
        self._send_emcy(code, self.error_register)

    def _send_emcy(self, code: int, register: int) -> None:
        if self.nmt_state in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL):
            self.emcy_sent.append(code)
            self._group.send(0x80 + self.id, pack_emcy(code, register))

    def check_after_sync(self) -> None:
        """Faults the drive detects after a control cycle: the following error."""
        if self.enabled:
            window = self._stored(eod.FOLLOWING_ERROR_WINDOW, 0)
            if abs(self.target_counts - self.actual_counts) > window:
                self._fault(EMCY_FOLLOWING_ERROR)
        elif self.state != State.FAULT:
            self.target_counts = self.actual_counts

    # ------------------------------------------------------------------ NMT, PDO, heartbeat
    def boot(self, reset_application: bool = True) -> None:
        """Power-on / reset: restore defaults, send boot-up, enter pre-operational."""
        self._cache.clear()
        if reset_application:
            self.node.data_store.clear()
            self.state = State.SWITCH_ON_DISABLED
            self.controlword = 0
            self.error_code = 0
            self.error_register = 0
            self.target_counts = self.actual_counts
        else:
            for index in [i for i in self.node.data_store if 0x1000 <= i < 0x2000]:
                del self.node.data_store[index]
        self._pdo_dirty = True
        self._consumer_last = None
        self.nmt_state = NMT_INITIALISING
        self._group.send(0x700 + self.id, b"\x00")
        self.nmt_state = NMT_PRE_OPERATIONAL
        self._next_heartbeat = self._group.clock() + self._stored(0x1017, 0) / 1000.0

    def nmt_command(self, cmd: int) -> None:
        """Apply an NMT command addressed to this node."""
        if cmd == _NMT_START:
            self.nmt_state = NMT_OPERATIONAL
        elif cmd == _NMT_STOP:
            self.nmt_state = NMT_STOPPED
        elif cmd == _NMT_PRE_OP:
            self.nmt_state = NMT_PRE_OPERATIONAL
        elif cmd == _NMT_RESET_NODE:
            self.boot(reset_application=True)
        elif cmd == _NMT_RESET_COMM:
            self.boot(reset_application=False)

    def on_rpdo(self, cob_id: int, data: bytes) -> None:
        """An RPDO frame: apply at once (async) or keep for the next SYNC."""
        if self.nmt_state != NMT_OPERATIONAL:
            return
        for p in self._rpdos:
            if p.cob_id == cob_id:
                if len(data) < p.size:
                    self._send_emcy(EMCY_PDO_LENGTH, 0x11)
                    return
                if p.trans_type >= 254:
                    self._apply_rpdo(p, data)
                else:
                    p.pending = bytes(data)

    def _apply_rpdo(self, p: _Pdo, data: bytes) -> None:
        offset = 0
        for index, sub, st in p.entries:
            (value,) = st.unpack_from(data, offset)
            offset += st.size
            if index == 0x6040:
                self._apply_controlword(value)
            elif index == 0x607A:
                self._apply_target(value)
            else:
                self.node.data_store.setdefault(index, {})[sub] = st.pack(value)
                self._cache.clear()

    def apply_pending_rpdos(self) -> None:
        """SYNC: synchronous RPDO data takes effect now."""
        if self._pdo_dirty:
            self._rebuild_pdos()
        for p in self._rpdos:
            if p.pending is not None:
                data, p.pending = p.pending, None
                self._apply_rpdo(p, data)

    def send_tpdos(self) -> None:
        """SYNC: send the TPDOs whose transmission type is due."""
        if self.nmt_state != NMT_OPERATIONAL:
            return
        if self._pdo_dirty:
            self._rebuild_pdos()
        for p in self._tpdos:
            if p.trans_type > 240:
                continue  # asynchronous / RTR-only TPDOs are not sent on SYNC
            p.sync_count += 1
            if p.trans_type and p.sync_count < p.trans_type:
                continue
            p.sync_count = 0
            data = b"".join(st.pack(self._live_or_stored(index, sub))
                            for index, sub, st in p.entries)
            self._group.send(p.cob_id, data)

    def send_changed_async_tpdos(self) -> None:
        """Event-driven TPDOs (type 254/255): sent when their data changed (no inhibit time)."""
        if self.nmt_state != NMT_OPERATIONAL:
            return
        if self._pdo_dirty:
            self._rebuild_pdos()
        for p in self._tpdos:
            if p.trans_type < 254:
                continue
            data = b"".join(st.pack(self._live_or_stored(index, sub))
                            for index, sub, st in p.entries)
            if data != p.pending:
                p.pending = data
                self._group.send(p.cob_id, data)

    def _live_or_stored(self, index: int, sub: int) -> int:
        live = self._on_read(index, sub, None)
        return int(live) if live is not None else self._stored(index, sub)

    def service(self, now: float) -> float:
        """Heartbeat producer and consumer at time ``now``; returns the next due time."""
        due = now + 0.05
        period = self._stored(0x1017, 0) / 1000.0
        if period > 0 and self.nmt_state != NMT_INITIALISING:
            if now >= self._next_heartbeat:
                if not self.heartbeat_muted:
                    self._group.send(0x700 + self.id, bytes([self.nmt_state]))
                self._next_heartbeat = max(self._next_heartbeat + period, now)
            due = min(due, self._next_heartbeat)
        consumer = self._stored(0x1016, 1)
        timeout = (consumer & 0xFFFF) / 1000.0
        if timeout > 0 and self._consumer_last is not None:
            if now - self._consumer_last > timeout:
                self._consumer_last = None
                self._fault(EMCY_HEARTBEAT)
            else:
                due = min(due, self._consumer_last + timeout)
        return due

    def on_heartbeat(self, producer: int, now: float) -> None:
        """A heartbeat from ``producer`` arrived (feeds the consumer of 0x1016)."""
        consumer = self._stored(0x1016, 1)
        if consumer & 0xFFFF and (consumer >> 16 & 0x7F) == producer:
            self._consumer_last = now


class Epos4EmulatorGroup:
    """The emulated drives on one bus, served by one thread (``start``/``stop``).

    ``on_sync`` is called on every SYNC after RPDO data is applied and before TPDOs are sent.
    """

    def __init__(self, bus: can.BusABC, node_ids: Sequence[int],
                 on_sync: Callable[[], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        if len(set(node_ids)) != len(node_ids):
            raise ValueError(f"node ids {list(node_ids)} must differ")
        self.bus = bus
        self.clock = clock
        self.on_sync = on_sync
        self.lock = threading.RLock()
        self.network = canopen.Network(bus)
        self.nodes = [EmulatedEpos4(n, self) for n in node_ids]
        self.by_id = {n.id: n for n in self.nodes}
        for n in self.nodes:
            n.node.associate_network(self.network)
            self.network.unsubscribe(0, n.node.nmt.on_command)
        self.sync_count = 0
        self.tx_errors = 0
        self._routes: dict[int, EmulatedEpos4] = {}
        self._routes_dirty = True
        self._thread: threading.Thread | None = None
        self._running = False

    def __getitem__(self, node_id: int) -> EmulatedEpos4:
        return self.by_id[node_id]

    def send(self, cob_id: int, data: bytes) -> None:
        """Send one frame; a full transmit queue drops it (as a drive's CAN controller would)."""
        try:
            self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
        except can.CanError:
            self.tx_errors += 1

    def power_on(self) -> None:
        """Boot every node (boot-up message, pre-operational)."""
        with self.lock:
            for n in self.nodes:
                n.boot()

    def handle(self, msg: can.Message) -> None:
        """Process one received frame."""
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        cob = msg.arbitration_id
        data = bytes(msg.data)
        with self.lock:
            if cob == 0x000:
                if len(data) >= 2:
                    for n in self.nodes:
                        if data[1] in (0, n.id):
                            n.nmt_command(data[0])
            elif cob == 0x080:
                self._on_sync()
            elif 0x701 <= cob <= 0x77F:
                now = self.clock()
                for n in self.nodes:
                    n.on_heartbeat(cob - 0x700, now)
            elif 0x601 <= cob <= 0x67F:
                node = self.by_id.get(cob - 0x600)
                if node is not None and node.nmt_state in (NMT_PRE_OPERATIONAL, NMT_OPERATIONAL) \
                        and len(data) == 8:
                    self.network.notify(cob, bytearray(data), msg.timestamp)
            else:
                if self._routes_dirty or any(n._pdo_dirty for n in self.nodes):
                    self._rebuild_routes()
                node = self._routes.get(cob)
                if node is not None:
                    node.on_rpdo(cob, data)
            for n in self.nodes:
                if n.has_async_tpdo:
                    n.send_changed_async_tpdos()

    def _rebuild_routes(self) -> None:
        self._routes_dirty = False
        self._routes = {cob: n for n in self.nodes for cob in n.rpdo_cob_ids()}
        self._routes_dirty = False

    def _on_sync(self) -> None:
        self.sync_count += 1
        for n in self.nodes:
            if n.nmt_state == NMT_OPERATIONAL:
                n.apply_pending_rpdos()
        if self.on_sync is not None:
            self.on_sync()
        for n in self.nodes:
            n.check_after_sync()
        for n in self.nodes:
            n.send_tpdos()
        # the timers too: on a lockstep clock time moves only here, and a receiver called by
        # the bus (HubBus) leaves the serving thread asleep in recv() between frames
        now = self.clock()
        for n in self.nodes:
            n.service(now)

    def service(self) -> float:
        """Run the nodes' timers now; returns the next due time (monotonic clock)."""
        now = self.clock()
        with self.lock:
            return min(n.service(now) for n in self.nodes)

    def run(self) -> None:
        """Serve the bus until :meth:`stop` (the thread body)."""
        while self._running:
            due = self.service()
            timeout = min(max(due - self.clock(), 0.0), 0.05)
            try:
                msg = self.bus.recv(timeout)
            except (can.CanError, OSError) as exc:
                if self._running:
                    log.warning("emulator bus receive failed: %s", exc)
                    time.sleep(0.01)
                continue
            except Exception as exc:  # the remote client raises its own closed error
                if self._running:
                    log.warning("emulator bus receive failed: %r", exc)
                break
            if msg is not None:
                self.handle(msg)

    def start(self, power_on: bool = True) -> Epos4EmulatorGroup:
        """Start the serving thread (and boot the nodes)."""
        if power_on:
            self.power_on()
        self._running = True
        self._thread = threading.Thread(target=self.run, name="epos4-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the serving thread (the bus stays open: the caller owns it)."""
        self._running = False
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def __enter__(self) -> Epos4EmulatorGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def follower(group: Epos4EmulatorGroup, step_counts: float) -> Callable[[], None]:
    """A stand-in for the plant: each SYNC, actual moves towards target by <= step_counts."""
    step = max(1, int(step_counts))

    def on_sync() -> None:
        for n in group.nodes:
            if n.enabled:
                err = n.target_counts - n.actual_counts
                n.actual_counts += max(-step, min(step, err))
    return on_sync


def main(argv: list[str] | None = None) -> int:
    """CLI: serve the rig's four emulated drives on a bus URL until SIGTERM / Ctrl-C."""
    from controller.rig_config import RigConfigError, load_rig
    from firmware_bridge.transport import TransportError, open_bus_from_url

    parser = argparse.ArgumentParser("python -m simulator.epos4_emulator",
                                     description="four emulated EPOS4 drives on a CAN bus")
    parser.add_argument("--bus", required=True,
                        help="bus URL: remote://127.0.0.1:PORT, socketcan://vcan0, ...")
    parser.add_argument("--rig", default=None, help="rig file (default: the shipped one)")
    args = parser.parse_args(argv)
    try:
        rig = load_rig(args.rig)
        bus = open_bus_from_url(args.bus, rig.bus.bitrate)
    except (RigConfigError, TransportError) as exc:
        print(f"epos4_emulator: {exc}", file=sys.stderr)
        return 2
    sys.setswitchinterval(0.0005)
    group = Epos4EmulatorGroup(bus, rig.drives.node_ids)
    step = rig.plant.actuation.max_velocity_mm_s * rig.drives.counts_per_mm / rig.loop.rate_hz
    group.on_sync = follower(group, step)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    group.start()
    print(f"READY {args.bus} nodes={','.join(str(n) for n in rig.drives.node_ids)}", flush=True)
    with contextlib.suppress(KeyboardInterrupt):
        while not stop.wait(0.2):
            pass
    group.stop()
    bus.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
