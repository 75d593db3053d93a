"""The Net F/T driver against a loopback RDT server, and the RDT codec fuzzed."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from loopback.rdt_server import RdtServer, constant

from biomill_core.errors import HardwareFault
from biomill_hardware.real.common import RigClock
from biomill_hardware.real.netft import (
    RECORD_BYTES,
    NetFtConfig,
    NetFtSensor,
    RdtRecord,
    decode_record,
    encode_record,
    seq_delta,
)


def _sensor(server: RdtServer, **kw: object) -> NetFtSensor:
    s = NetFtSensor(NetFtConfig(host="127.0.0.1", port=server.port, **kw), RigClock())  # type: ignore[arg-type]
    s.connect()
    return s


def test_streams_calibrated_tared_wrench_in_the_tool_frame() -> None:
    load = np.array([0.5, -0.25, 2.0, 10.0, 0.0, -5.0])
    with RdtServer(constant((0.1, 0.2, 0.3), (1.0, 2.0, 3.0))) as srv:
        s = _sensor(srv, sensor_rpy_deg=(180.0, 0.0, 0.0), burr_in_sensor_mm=(0.0, 0.0, -20.0))
        try:
            s.tare()
            bias = np.r_[0.1, 0.2, 0.3, 1.0, 2.0, 3.0]
            srv.source = lambda: bias + load
            time.sleep(0.05)
            w = s.read()
            # 180 deg about x: y and z flip; the burr 20 mm along sensor -z is 20 mm along
            # tool +z, so the moment there is m - r x f with r = (0, 0, -20)
            f = np.array([0.5, 0.25, -2.0])
            m = np.array([10.0, 0.0, 5.0]) + np.cross([0.0, 0.0, -20.0], f)
            np.testing.assert_allclose(w.force_n, f, atol=1e-5)
            np.testing.assert_allclose(w.torque_nmm, m, atol=1e-3)
            assert len(s.stream(w.time_s - 0.02)) >= 5
        finally:
            s.close()


@pytest.mark.parametrize("fault", ["duplicate", "truncate", "late"])
def test_duplicated_truncated_and_late_records_are_dropped_and_counted(fault: str) -> None:
    with RdtServer() as srv:
        s = _sensor(srv)
        try:
            srv.inject(fault, 3)
            time.sleep(0.1)
            key = {"duplicate": "duplicate", "truncate": "malformed", "late": "out_of_order"}
            assert s.dropped[key[fault]] >= 1
            s.read()  # the stream stays healthy
        finally:
            s.close()


@pytest.mark.parametrize(
    ("fault", "n", "why"), [("drop", 50, "lost in a row"), ("nan", 1, "reports an error")]
)
def test_lost_runs_and_error_records_latch_a_fault(fault: str, n: int, why: str) -> None:
    with RdtServer() as srv:
        s = _sensor(srv)
        try:
            srv.inject(fault, n)
            time.sleep(0.15)
            with pytest.raises(HardwareFault, match=why):
                s.read()
        finally:
            s.close()


def test_a_silent_sensor_is_stale_within_its_timeout() -> None:
    with RdtServer() as srv:
        s = _sensor(srv, stale_s=0.02)
        try:
            s.read()
            srv.silent = True
            time.sleep(0.05)
            with pytest.raises(HardwareFault, match="stale"):
                s.read()
        finally:
            s.close()


def test_no_box_at_the_address_is_a_bounded_fault() -> None:
    with RdtServer() as srv:
        port = srv.port
    t0 = time.monotonic()
    with pytest.raises(HardwareFault, match="no RDT record"):
        s = NetFtSensor(NetFtConfig(host="127.0.0.1", port=port, connect_timeout_s=0.2), RigClock())
        s.connect()
    assert time.monotonic() - t0 < 1.5


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=80))
def test_any_datagram_decodes_to_a_record_or_to_nothing(data: bytes) -> None:
    rec = decode_record(data)
    if len(data) != RECORD_BYTES:
        assert rec is None
        return
    assert rec is not None
    assert encode_record(rec) == data
    assert all(-(2**31) <= c < 2**31 for c in rec.counts)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=80), st.floats(1.0, 1e7), st.floats(1.0, 1e7))
def test_no_datagram_puts_a_non_finite_value_in_the_stream(
    data: bytes, cpf: float, cpt: float
) -> None:
    s = NetFtSensor(NetFtConfig(counts_per_force=cpf, counts_per_torque=cpt, buffer=16), RigClock())
    s._accept(data, 1.0)
    assert np.all(np.isfinite(s._buf))


@given(st.integers(0, 2**32 - 1), st.integers(-1000, 1000))
def test_sequence_arithmetic_wraps(last: int, step: int) -> None:
    assert seq_delta((last + step) % 2**32, last) == step


def test_record_roundtrip() -> None:
    r = RdtRecord(1, 2, 0, (1, -2, 3, -4, 5, -(2**31)))
    assert decode_record(encode_record(r)) == r
