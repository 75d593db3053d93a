"""The serial spindle driver against a pseudo-terminal controller; its parser fuzzed."""

from __future__ import annotations

import re
import time

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from loopback.spindle_pty import SpindlePty

from biomill_core.errors import HardwareFault
from biomill_hardware.real.spindle_serial import (
    MAX_RPM,
    SerialSpindle,
    SerialSpindleConfig,
    parse_status,
)

DEFAULT = SerialSpindleConfig()


def _spindle(peer: SpindlePty, **kw: object) -> SerialSpindle:
    s = SerialSpindle(SerialSpindleConfig(port=peer.path, speed="S{rpm}\\n", rpm=20000, **kw))  # type: ignore[arg-type]
    s.connect()
    return s


def test_on_off_speed_and_status_over_the_line() -> None:
    with SpindlePty() as peer:
        s = _spindle(peer)
        try:
            assert "off" in s.self_check()
            s.set_running(True)
            assert peer.running and peer.rpm == 20000 and s.running
            s.set_running(False)
            assert not peer.running and not s.running
            assert peer.commands[:3] == ["?", "S20000", "M3"]
        finally:
            s.close()


@pytest.mark.parametrize("fault", ["mute", "garble"])
def test_a_controller_that_does_not_answer_is_a_bounded_fault(fault: str) -> None:
    with SpindlePty() as peer:
        s = _spindle(peer, timeout_s=0.05, retries=1)
        try:
            s.self_check()
            setattr(peer, fault, True)
            t0 = time.monotonic()
            with pytest.raises(HardwareFault, match="did not answer"):
                s.set_running(True)
            assert time.monotonic() - t0 < 1.0
            assert s.running  # unconfirmed: taken as spinning until a reply says otherwise
            with pytest.raises(HardwareFault):
                s.set_running(False)
            sent = [c for c in peer.commands if c != "?"]
            assert sent[-1] == "M5" and not peer.running  # the off was still sent
        finally:
            s.close()


def test_a_missing_port_is_named_before_anything_opens() -> None:
    assert "does not exist" in (SerialSpindleConfig(port="/dev/nonexistent-tty").probe() or "")
    with pytest.raises(HardwareFault, match="cannot open"):
        SerialSpindle(SerialSpindleConfig(port="/dev/nonexistent-tty")).connect()


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=300))
def test_any_reply_parses_to_a_status_or_to_nothing(line: bytes) -> None:
    st_ = parse_status(line, re.compile(DEFAULT.status_reply), DEFAULT.on_word)
    if st_ is not None:
        assert st_.rpm is None or 0 <= st_.rpm <= MAX_RPM
        assert line.strip().startswith(b"ON" if st_.running else b"OFF")


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(["ON", "OFF"]), st.integers(0, 10**9))
def test_well_formed_replies_parse_and_absurd_speeds_do_not(state: str, rpm: int) -> None:
    got = parse_status(f"{state} {rpm}\r\n".encode(), re.compile(DEFAULT.status_reply), "ON")
    if rpm > MAX_RPM:
        assert got is None
    else:
        assert got is not None and got.running == (state == "ON") and got.rpm == rpm
