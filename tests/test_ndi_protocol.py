"""NDI Combined API codec: CRC, commands, ASCII and BX replies, TX, the reply stream, and the
emulator's protocol state machine (no pty here; see test_ndi_client.py for the wire)."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_bridge.ndi import protocol as p
from firmware_bridge.ndi.crc import crc16, crc16_hex
from simulator.ndi_emulator import CircleSource, TrackerState
from simulator.tracker_model import TrackerFrame

# ---------------------------------------------------------------------------------------------
# CRC and framing


def test_crc_known_vectors():
    # Published NDI exchanges, and the CRC-16/ARC catalogue check value.
    assert p.encode_command("INIT") == b"INIT:E3A5\r"
    assert p.encode_text_reply("OKAY") == b"OKAYA896\r"
    assert p.encode_text_reply("RESET") == b"RESETBE6F\r"
    assert p.encode_command("VER", "0") == b"VER:065EE\r"
    assert crc16(b"123456789") == 0xBB3D


def test_crc_of_data_plus_its_crc_is_zero():
    data = b"BX:0801"
    assert crc16(data + crc16(data).to_bytes(2, "little")) == 0
    assert crc16_hex("INIT:") == "E3A5"


def test_command_round_trip_and_crc_check():
    cmd = p.decode_command(p.encode_command("PENA", "01D")[:-1])
    assert (cmd.name, cmd.args, cmd.had_crc) == ("PENA", "01D", True)
    assert p.decode_command(b"INIT ").name == "INIT"
    assert p.decode_command(b"TSTART").had_crc is False
    with pytest.raises(p.NdiCrcError, match="CRC"):
        p.decode_command(b"INIT:E3A6")
    with pytest.raises(p.NdiFramingError):
        p.decode_command(b"init:E3A5")
    with pytest.raises(p.NdiEncodeError, match="upper-case"):
        p.encode_command("init")


def test_text_reply_decode_rejects_bad_crc():
    assert p.decode_text_reply(b"OKAYA896\r") == "OKAY"
    with pytest.raises(p.NdiCrcError, match="CRC mismatch"):
        p.decode_text_reply(b"OKAYA897\r")
    with pytest.raises(p.NdiTruncatedReply):
        p.decode_text_reply(b"OK\r")


def test_error_codes_are_decoded_with_names():
    err = p.parse_error_reply("ERROR0C", "BX:0801")
    assert isinstance(err, p.NdiErrorReply)
    assert err.code == 0x0C and "current mode" in err.name
    assert "ERROR0C" in str(err) and "BX:0801" in str(err)
    assert p.parse_error_reply("OKAY") is None
    assert p.error_name(0x04) == "invalid CRC in command"
    assert "unknown" in p.error_name(0x77)
    assert p.decode_text_reply(p.encode_error_reply(0x2D)) == "ERROR2D"


# ---------------------------------------------------------------------------------------------
# Tracking replies

f32 = st.floats(min_value=-5000, max_value=5000, width=32, allow_nan=False)
unit32 = st.floats(min_value=-1, max_value=1, width=32, allow_nan=False)


@st.composite
def handle_states(draw, handle: int) -> p.HandleState:
    status = draw(st.sampled_from(list(p.HandleStatus)))
    if status == p.HandleStatus.DISABLED:
        return p.HandleState(handle, status)
    port = draw(st.integers(0, 0xFFFFFFFF))
    frame = draw(st.integers(0, 0xFFFFFFFF))
    if status == p.HandleStatus.MISSING:
        return p.HandleState(handle, status, port_status=port, frame_number=frame)
    q = tuple(draw(unit32) for _ in range(4))
    t = tuple(draw(f32) for _ in range(3))
    return p.HandleState(handle, status, q, t, draw(st.floats(0, 10, width=32)), port, frame)


@st.composite
def tracking_replies(draw) -> p.TrackingReply:
    n = draw(st.integers(0, 5))
    handles = tuple(draw(handle_states(h + 1)) for h in range(n))
    return p.TrackingReply(handles, draw(st.integers(0, 0xFFFF)), binary=True)


@given(tracking_replies())
@settings(max_examples=150, deadline=None)
def test_bx_round_trip(reply):
    frame = p.encode_bx(reply)
    assert frame[:2] == b"\xc4\xa5"
    assert p.decode_bx(frame) == reply


def _quantised(reply: p.TrackingReply) -> p.TrackingReply:
    hs = []
    for h in reply.handles:
        if h.status == p.HandleStatus.VALID:
            h = p.HandleState(h.handle, h.status, tuple(round(v * 1e4) / 1e4 for v in h.quaternion),
                              tuple(round(v * 1e2) / 1e2 for v in h.position_mm),
                              round(min(h.error_mm, 9.9999) * 1e4) / 1e4, h.port_status,
                              h.frame_number)
        hs.append(h)
    return p.TrackingReply(tuple(hs), reply.system_status, binary=False)


@given(tracking_replies())
@settings(max_examples=150, deadline=None)
def test_tx_round_trip_to_the_wire_resolution(reply):
    text = p.encode_tx(reply)
    back = p.decode_tx(text)
    want = _quantised(reply)
    assert len(back.handles) == len(want.handles)
    for got, exp in zip(back.handles, want.handles, strict=True):
        assert (got.handle, got.status, got.port_status, got.frame_number) == \
            (exp.handle, exp.status, exp.port_status, exp.frame_number)
        if exp.status == p.HandleStatus.VALID:
            np.testing.assert_allclose(got.quaternion, exp.quaternion, atol=1e-9)
            np.testing.assert_allclose(got.position_mm, exp.position_mm, atol=1e-9)
            assert got.error_mm == pytest.approx(exp.error_mm, abs=1e-9)
    assert back.system_status == reply.system_status


def test_tx_layout_matches_the_combined_api():
    reply = p.TrackingReply((
        p.HandleState(1, p.HandleStatus.VALID, (1.0, 0.0, 0.0, -0.5), (12.34, -5.0, -1000.0),
                      0.1234, 0x31, 0x2A),
        p.HandleState(2, p.HandleStatus.MISSING, port_status=0x71, frame_number=0x2A),
        p.HandleState(3, p.HandleStatus.DISABLED)), 0)
    text = p.encode_tx(reply)
    assert text == ("03"
                    "01+10000+00000+00000-05000+001234-000500-100000+01234"
                    "000000310000002A\n"
                    "02MISSING000000710000002A\n"
                    "03DISABLED\n"
                    "0000")
    back = p.decode_tx(text)
    assert back.handle(2).missing and back.handle(2).out_of_volume
    assert back.handle(3).status == p.HandleStatus.DISABLED


def test_tx_encoder_refuses_values_the_wire_cannot_carry():
    h = p.HandleState(1, p.HandleStatus.VALID, (1.0, 0, 0, 0), (12000.0, 0, 0), 0.1, 0, 0)
    with pytest.raises(p.NdiEncodeError, match="translation"):
        p.encode_tx(p.TrackingReply((h,)))
    h = p.HandleState(1, p.HandleStatus.VALID, (1.0, 0, 0, 0), (1.0, 0, 0), float("nan"), 0, 0)
    with pytest.raises(p.NdiEncodeError, match="finite"):
        p.encode_tx(p.TrackingReply((h,)))


def _bx_sample() -> bytes:
    return p.encode_bx(p.TrackingReply((
        p.HandleState(1, p.HandleStatus.VALID, (0.5, 0.5, -0.5, 0.5), (1.5, -2.0, -950.25),
                      0.08, 0x31, 1234),), 0))


def test_bx_layout():
    frame = _bx_sample()
    start, length, hcrc = struct.unpack_from("<HHH", frame)
    assert start == 0xA5C4 and hcrc == crc16(frame[:4])
    assert length == len(frame) - 8 == 1 + (2 + 32 + 8) + 2
    assert struct.unpack_from("<H", frame, len(frame) - 2)[0] == crc16(frame[6:-2])


@pytest.mark.parametrize("index", range(len(_bx_sample())))
def test_any_corrupted_bx_byte_is_rejected(index):
    frame = bytearray(_bx_sample())
    frame[index] ^= 0x01
    with pytest.raises(p.NdiProtocolError):
        p.decode_bx(bytes(frame))
    stream = p.ReplyStream()
    stream.feed(bytes(frame))
    items = stream.discard_partial()
    assert not any(isinstance(i, p.RawReply) for i in items)
    assert any(isinstance(i, p.NdiProtocolError) for i in items)


def test_corrupted_body_byte_is_a_crc_error():
    frame = bytearray(_bx_sample())
    frame[20] ^= 0x40
    with pytest.raises(p.NdiCrcError, match="body CRC"):
        p.decode_bx(bytes(frame))


# ---------------------------------------------------------------------------------------------
# Reply stream


def test_has_reply_says_when_a_reply_is_complete_and_consumes_nothing():
    frame = _bx_sample()
    stream = p.ReplyStream()
    for b in frame[:-1]:
        stream.feed(bytes([b]))
        assert not stream.has_reply()
    stream.feed(frame[-1:])
    assert stream.has_reply() and stream.has_reply()  # peeking twice keeps it
    items = stream.drain()
    assert len(items) == 1 and isinstance(items[0], p.RawReply) and items[0].binary
    assert not stream.has_reply()


def test_stream_splits_mixed_replies_fed_byte_by_byte():
    wire = p.encode_text_reply("OKAY") + _bx_sample() + p.encode_error_reply(0x0C)
    stream = p.ReplyStream()
    out = []
    for b in wire:
        stream.feed(bytes([b]))
        out += stream.drain()
    assert [type(o) for o in out] == [p.RawReply] * 3
    assert out[0].text == "OKAY" and out[1].binary and out[2].text == "ERROR0C"
    assert p.decode_bx_body(out[1].body).handle(1).frame_number == 1234


def test_stream_resynchronises_after_garbage_and_damage():
    good = p.encode_text_reply("OKAY")
    damaged = bytearray(_bx_sample())
    damaged[10] ^= 0xFF
    truncated = _bx_sample()[:15]
    stream = p.ReplyStream()
    stream.feed(b"\x00\xff\x13" + bytes(damaged) + good + truncated + p.encode_text_reply("VER"))
    items = stream.discard_partial()
    texts = [i.text for i in items if isinstance(i, p.RawReply)]
    assert texts == ["OKAY", "VER"]
    errors = [i for i in items if isinstance(i, p.NdiProtocolError)]
    assert any(isinstance(e, p.NdiCrcError) for e in errors)


def test_stream_recovers_a_reply_glued_to_a_cut_off_one():
    stream = p.ReplyStream()
    stream.feed(b"OKA" + p.encode_text_reply("0101031"))
    items = stream.drain()
    assert isinstance(items[0], p.NdiTruncatedReply)
    assert isinstance(items[1], p.RawReply) and items[1].text == "0101031"


@given(st.binary(max_size=300))
@settings(max_examples=400, deadline=None)
def test_stream_on_arbitrary_bytes_gives_only_documented_errors_then_resyncs(garbage):
    stream = p.ReplyStream()
    stream.feed(garbage)
    for item in stream.drain():
        assert isinstance(item, p.RawReply | p.NdiProtocolError)
    for item in stream.discard_partial():  # what the client does before its next command
        assert isinstance(item, p.RawReply | p.NdiProtocolError)
    assert stream.pending == 0
    stream.feed(_bx_sample())
    (item,) = stream.drain()
    assert isinstance(item, p.RawReply) and p.decode_bx_body(item.body).handle(1) is not None


@given(st.binary(max_size=200))
@settings(max_examples=300, deadline=None)
def test_decoders_on_arbitrary_bytes_raise_only_protocol_errors(data):
    for fn in (p.decode_bx, p.decode_text_reply, p.decode_command, p.decode_bx_body):
        try:
            fn(data)
        except p.NdiProtocolError:
            pass
    try:
        p.decode_tx(data.decode("latin-1"))
    except p.NdiProtocolError:
        pass


# ---------------------------------------------------------------------------------------------
# Small command payloads


def test_pvwr_and_reply_option_parsers_want_strict_hex():
    args = p.format_pvwr_args(1, 0, b"abc")
    with pytest.raises(p.NdiFramingError, match="hex"):
        p.parse_pvwr_args(args[:6] + " " + args[7:])
    with pytest.raises(p.NdiFramingError, match="4 hex"):
        p.parse_reply_option(" 801")
    assert p.parse_reply_option("0801") == 0x0801 and p.parse_reply_option("") == 1


def test_phsr_pvwr_comm_round_trip():
    assert p.parse_phsr(p.format_phsr([(1, 0x31), (0x0A, 0x01)])) == [(1, 0x31), (0x0A, 0x01)]
    args = p.format_pvwr_args(3, 128, b"\x01\x02")
    assert p.parse_pvwr_args(args) == (3, 128, b"\x01\x02" + b"\0" * 62)
    with pytest.raises(p.NdiEncodeError, match="multiple of 64"):
        p.format_pvwr_args(3, 100, b"x")
    for baud in (9600, 115200, 230400, 921600):
        s = p.CommSettings(baud)
        assert p.parse_comm_args(p.format_comm_args(s)) == s
    assert p.format_comm_args(p.CommSettings(115200)) == "50000"
    with pytest.raises(p.NdiFramingError):
        p.parse_comm_args("Z0000")


# ---------------------------------------------------------------------------------------------
# Emulator protocol state (no pty)


class _FixedSource:
    def __init__(self, frame):
        self.frame = frame

    def latest(self, t_s):
        return self.frame


def _frame(visible=True, oov=False, n=7):
    return TrackerFrame(n, n / 60, n / 60, visible, oov, np.array([1.0, 2.0, -900.0]),
                       np.array([1.0, 0.0, 0.0, 0.0]), 0.1)


def _send(state: TrackerState, name: str, args: str = "") -> str:
    reply, _ = state.handle_line(p.encode_command(name, args)[:-1])
    if reply.startswith(b"\xc4\xa5"):
        return "BX"
    return p.decode_text_reply(reply)


def _ready_state(frame) -> tuple[TrackerState, int]:
    state = TrackerState(_FixedSource(frame), clock=lambda: 1.0)
    assert _send(state, "INIT") == "OKAY"
    h = p.parse_phrq(_send(state, "PHRQ", "*********1****"))
    assert _send(state, "PVWR", p.format_pvwr_args(h, 0, b"ROM")) == "OKAY"
    assert _send(state, "PINIT", f"{h:02X}") == "OKAY"
    assert _send(state, "PENA", f"{h:02X}D") == "OKAY"
    return state, h


def test_emulator_state_enforces_the_command_order():
    state = TrackerState(_FixedSource(_frame()), clock=lambda: 0.0)
    assert _send(state, "PHRQ", "*********1****") == "ERROR10"  # INIT first
    assert _send(state, "INIT") == "OKAY"
    h = p.parse_phrq(_send(state, "PHRQ", "*********1****"))
    assert _send(state, "PINIT", f"{h:02X}") == "ERROR0D"  # no ROM yet
    assert _send(state, "PENA", f"{h:02X}D") == "ERROR0E"  # not initialised
    assert _send(state, "BX", "0801") == "ERROR0C"  # not tracking
    assert _send(state, "PINIT", "7F") == "ERROR2B"
    assert _send(state, "NOSUCH") == "ERROR01"
    reply, _ = state.handle_line(b"INIT:0000")
    assert p.decode_text_reply(reply) == "ERROR04"
    assert _send(state, "PVWR", p.format_pvwr_args(h, 0, b"x")[:-2]) == "ERROR07"
    assert _send(state, "RESET") == "RESET" and not state.initialized


def test_emulator_state_reports_visible_hidden_and_out_of_volume():
    state, h = _ready_state(_frame())
    assert _send(state, "TSTART") == "OKAY"
    r = state.tracking_reply()
    assert r.handle(h).status == p.HandleStatus.VALID and r.handle(h).frame_number == 7
    assert r.handle(h).position_mm == (1.0, 2.0, -900.0)
    state.source = _FixedSource(_frame(visible=False))
    assert state.tracking_reply().handle(h).missing
    nan_frame = TrackerFrame(8, 0.1, 0.1, True, False, np.full(3, np.nan), np.full(4, np.nan),
                            float("nan"))
    state.source = _FixedSource(nan_frame)
    assert state.tracking_reply().handle(h).missing and _send(state, "TX", "0801")[2:4] == "01"
    state.source = _FixedSource(_frame(oov=True))
    r_all = state.tracking_reply(p.OPT_TRANSFORMS | p.OPT_ALL_HANDLES).handle(h)
    r_norm = state.tracking_reply(p.OPT_TRANSFORMS).handle(h)
    assert r_all.out_of_volume and not r_all.missing
    assert r_norm.out_of_volume and r_norm.missing
    assert _send(state, "BX", "0803") == "ERROR23"  # option we do not emulate
    assert _send(state, "PVWR", p.format_pvwr_args(h, 0, b"x")) == "ERROR0C"


def test_emulator_comm_switches_only_after_its_reply():
    state = TrackerState(_FixedSource(None), clock=lambda: 0.0)
    reply, comm = state.handle_line(p.encode_command("COMM", "50000")[:-1])
    assert p.decode_text_reply(reply) == "OKAY" and comm.baud == 115200
    assert state.baud == 9600  # the pty layer switches after writing the reply
    reply, comm = state.handle_line(p.encode_command("COMM", "90000")[:-1])
    assert p.decode_text_reply(reply) == "ERROR06" and comm is None


def test_circle_source():
    src = CircleSource(radius_mm=40.0, period_s=2.0, hide_period_s=1.0, hide_s=0.25)
    assert src.latest(-0.1) is None
    f = src.latest(0.5)
    assert f.frame_number == 30 and f.t_s == pytest.approx(0.5)
    assert np.linalg.norm(f.position_mm[:2]) == pytest.approx(40.0)
    assert np.linalg.norm(f.quaternion) == pytest.approx(1.0)
    assert f.visible and not src.latest(0.9).visible
    later = src.latest(1.3)
    assert later.frame_number > f.frame_number
    with pytest.raises(ValueError, match="hide_s"):
        CircleSource(hide_period_s=1.0, hide_s=1.0)


def test_plant_tracker_model_feeds_the_emulator(rig):
    tm = pytest.importorskip("simulator.tracker_model", reason="plant tracker model not present")
    model = tm.TrackerModel(rig.plant.tracker, rig.tracker.frame_rate_hz)
    t = {"now": 0.0}
    state = TrackerState(model, clock=lambda: t["now"])
    assert _send(state, "INIT") == "OKAY"
    h = p.parse_phrq(_send(state, "PHRQ", "*********1****"))
    _send(state, "PVWR", p.format_pvwr_args(h, 0, b"ROM"))
    _send(state, "PINIT", f"{h:02X}")
    _send(state, "PENA", f"{h:02X}D")
    _send(state, "TSTART")
    for k in range(30):
        t["now"] = k / 100.0
        model.update(t["now"], np.array([10.0, -5.0, 190.0]), np.eye(3))
    frame = model.latest(t["now"])
    assert frame is not None
    reply, _ = state.handle_line(p.encode_command("BX", "0801")[:-1])
    got = p.decode_bx(reply).handle(h)
    assert got.frame_number == frame.frame_number
    if frame.visible:
        np.testing.assert_allclose(got.position_mm, frame.position_mm, atol=1e-3)
        np.testing.assert_allclose(got.quaternion, frame.quaternion, atol=1e-6)
    else:
        assert got.missing


@given(st.lists(st.one_of(
    st.binary(max_size=40),
    st.sampled_from(["INIT", "TSTART", "BX", "TX", "PHRQ", "PVWR", "PINIT", "PENA", "PHSR",
                     "COMM", "PHF", "PDIS", "TSTOP", "RESET", "VER"]).flatmap(
        lambda name: st.text(alphabet="0123456789ABCDEF*SDx ", max_size=140).map(
            lambda args: p.encode_command(name, args)[:-1]))), max_size=25))
@settings(max_examples=200, deadline=None)
def test_emulator_answers_any_command_sequence_with_a_well_formed_reply(lines):
    state = TrackerState(CircleSource(), clock=lambda: 1.0)
    for line in lines:
        reply, _ = state.handle_line(line)
        if reply.startswith(b"\xc4\xa5"):
            p.decode_bx(reply)
        else:
            p.decode_text_reply(reply)  # valid CRC, CR-terminated
