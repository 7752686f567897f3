"""EMCY, PDO frame codecs, unit conversion and the shipped EDS."""

from __future__ import annotations

import canopen
import pytest
from hypothesis import given
from hypothesis import strategies as st

from firmware_bridge import epos4_od as eod
from firmware_bridge import pdo_frames as pf
from firmware_bridge.drive_units import DriveUnits
from firmware_bridge.emcy import EmcyFrameError, emcy_name, pack_emcy, parse_emcy


def test_emcy_roundtrip_and_epos4_names():
    msg = parse_emcy(3, pack_emcy(0x8611, 0x21, b"\x01"))
    assert (msg.node_id, msg.code, msg.register) == (3, 0x8611, 0x21)
    assert msg.name == "following error"
    assert "0x8611 following error" in str(msg)
    assert emcy_name(0x8130) == "CAN heartbeat error"
    assert emcy_name(0x8A82) == "software position limit error"
    assert parse_emcy(1, pack_emcy(0, 0)).is_reset


def test_unknown_emcy_code_is_named_by_class():
    assert "voltage" in emcy_name(0x3299)
    assert "0x3299" in emcy_name(0x3299)


@given(st.binary(max_size=12))
def test_emcy_parser_only_raises_its_own_error(data):
    try:
        msg = parse_emcy(1, data)
    except EmcyFrameError as exc:
        assert "bytes" in str(exc)
    else:
        assert len(data) == 8 and isinstance(msg.name, str)


@given(st.binary(max_size=8))
def test_tpdo_parsers_only_raise_their_own_error(data):
    for parse, size in ((pf.parse_tpdo1, 6), (pf.parse_tpdo2, 4)):
        try:
            parse(data)
        except pf.PdoFrameError:
            assert len(data) != size
        else:
            assert len(data) == size


@given(st.integers(0, 0xFFFF), st.integers(-(1 << 31), (1 << 31) - 1))
def test_rpdo_pack_in_place(cw, target):
    frames = pf.RpdoFrames((1, 2, 3, 4), 0x7F)
    data_before = frames.rpdo[2].data
    frames.pack(2, cw, target)
    assert frames.rpdo[2].data is data_before  # no new buffer
    assert int.from_bytes(data_before[:2], "little") == cw
    assert int.from_bytes(data_before[2:], "little", signed=True) == target
    assert frames.rpdo[2].arbitration_id == 0x203


def test_router_covers_each_drive():
    r = pf.FrameRouter((1, 2, 3, 4))
    assert r.route(0x182) == (pf.KIND_TPDO1, 1)
    assert r.route(0x284) == (pf.KIND_TPDO2, 3)
    assert r.route(0x081) == (pf.KIND_EMCY, 0)
    assert r.route(0x703) == (pf.KIND_HEARTBEAT, 2)
    assert r.route(0x185) is None


def test_units_from_rig(rig):
    u = DriveUnits.from_drives(rig.drives)
    assert u.counts_per_mm == pytest.approx(4096 * 4.4 / 1.0)
    assert u.mm_to_counts(1.0) == round(u.counts_per_mm)
    assert u.counts_to_mm(u.mm_to_counts(-3.25)) == pytest.approx(-3.25, abs=1e-4)
    # 20 mm/s -> 20 * 4.4 screw... motor turns/s = 20 * 4.4 = 88 -> 5280 rpm
    assert u.mm_s_to_rpm(20.0) == 5280
    with pytest.raises(ValueError, match="int32"):
        u.mm_to_counts(1e9)


def test_shipped_eds_is_generated_from_the_table():
    assert eod.EDS_PATH.read_text() == eod.eds_text()


def test_eds_loads_with_the_objects_used():
    d = canopen.import_od(str(eod.EDS_PATH), 5)
    for index in (0x1000, 0x1001, 0x1016, 0x1017, 0x1018, 0x1400, 0x1600, 0x1800, 0x1A00,
                  0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x606C, 0x30D1, 0x607A, 0x6065,
                  0x607D, 0x607F, 0x6080, 0x60C5, 0x60C2):
        assert index in d, hex(index)
    assert d[0x1800][1].default == 0x185
    assert d[0x1401][1].default == 0x80000305  # disabled by default
    assert d[0x1A02][2].default == 0x60640020  # EPOS4 TPDO3 {6041, 6064}
    assert d[0x6041].access_type == "ro" and d[0x6041].pdo_mappable
    assert d[0x1018][1].default == eod.MAXON_VENDOR_ID


def test_abort_names():
    assert "does not exist" in eod.abort_name(0x06020000)
    assert "read-only" in eod.abort_name(0x06010002)
    assert "0x12345678" in eod.abort_name(0x12345678)
