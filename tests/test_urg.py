"""SCIP 2.0 primitives and the URG driver against a fake device.

The fake device below speaks the protocol with its own, deliberately naive encoder (string
loops), so the driver's vectorized decoder is checked against an independent
implementation.
"""

from __future__ import annotations

import os
import socket
import threading

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from cmlkernel.errors import CmlError
from sensors import urg
from sensors.urg import (
    BadScanPolicy,
    Encoding,
    ScipChecksumError,
    ScipDisconnectedError,
    ScipEncodingError,
    ScipProtocolError,
    ScipStatusError,
    TimestampUnwrapper,
    UrgDriver,
    UrgDriverConfig,
    checksum,
    decode,
    encode,
)

# ---- reference examples ------------------------------------------------------------------


def test_reference_examples():
    assert decode("1Dh") == 5432
    assert decode(b"1Dh") == 5432
    assert decode("CB") == 1234
    assert encode(5432, 3) == "1Dh"
    assert encode(1234, 2) == "CB"
    assert checksum(b"00") == "P"
    assert checksum(b"99") == "b"
    assert checksum(b"DMIN:20") == "4"


@given(st.integers(2, 4).flatmap(lambda w: st.tuples(st.just(w),
                                                     st.integers(0, (1 << (6 * w)) - 1))))
def test_round_trip(wv):
    w, v = wv
    text = encode(v, w)
    assert len(text) == w
    assert all(0x30 <= ord(c) <= 0x6F for c in text)
    assert decode(text) == v


@given(st.lists(st.integers(0, (1 << 18) - 1), min_size=1, max_size=50))
def test_decode_array_matches_scalar(values):
    text = "".join(encode(v, 3) for v in values)
    np.testing.assert_array_equal(urg.decode_array(text, 3), values)


def test_encoding_errors():
    with pytest.raises(ScipEncodingError):
        encode(4096, 2)
    with pytest.raises(ScipEncodingError):
        encode(-1, 3)
    with pytest.raises(ScipEncodingError):
        decode("1D~")
    with pytest.raises(ScipEncodingError):
        urg.decode_array("1D", 3)
    assert issubclass(ScipEncodingError, CmlError)


def test_parse_reply_checks_every_line():
    good = [b"GD0044004601", b"00P", b"0000" + checksum("0000").encode(),
            b"1Dh1Dh1Dh" + checksum("1Dh1Dh1Dh").encode()]
    r = urg.parse_reply(good, urg.ReplyKind.DATA, "GD0044004601")
    assert r.status == "00"
    np.testing.assert_array_equal(urg.decode_array(b"".join(r.lines[1:]), 3), [5432] * 3)
    bad = list(good)
    bad[3] = b"1Dh1Dg1Dh" + good[3][-1:]
    with pytest.raises(ScipChecksumError) as ei:
        urg.parse_reply(bad, urg.ReplyKind.DATA, "GD0044004601")
    assert ei.value.line == bad[3]
    with pytest.raises(ScipProtocolError):
        urg.parse_reply(good, urg.ReplyKind.DATA, "GD0044004602")
    info = urg.parse_reply([b"PP", b"00P", b"DMIN:20;4"], urg.ReplyKind.INFO, "PP")
    assert info.info == {"DMIN": "20"}
    with pytest.raises(ScipChecksumError):
        urg.parse_reply([b"PP", b"00P", b"DMIN:21;4"], urg.ReplyKind.INFO, "PP")


def test_timestamp_unwrapper():
    u = TimestampUnwrapper()
    period = 1 << 24
    raw = [period - 200, period - 100, 0, 100, 99, 300]
    out = [u(r) for r in raw]
    assert out == [period - 200, period - 100, period, period + 100, period + 99, period + 300]
    with pytest.raises(ScipProtocolError):
        u(period)


# ---- fake device -------------------------------------------------------------------------


def _enc(v: int, w: int) -> str:
    out = ""
    for _k in range(w):
        out = chr((v & 63) + 48) + out
        v >>= 6
    return out


def _cs(s: str) -> str:
    return chr((sum(ord(c) for c in s) & 63) + 48)


class FakeUrg:
    """A URG-04LX speaking SCIP 1.1 at boot and SCIP 2.0 after the switch.

    Faults: ``corrupt`` is a set of ``(scan_number, data_line_index)`` whose line gets one
    character changed (the checksum then fails); ``hangup_after`` closes the connection
    after that many lines of the next scan reply.
    """

    def __init__(self, conn, *, amin=44, amax=725, afrt=384, ares=1024, ts0=1000,
                 scip2=False, laser_broken=False, free_run=3):
        self.conn = conn
        self.params = dict(MODL="URG-04LX(Hokuyo Automatic Co.,Ltd.)", DMIN=20, DMAX=5600,
                           ARES=ares, AMIN=amin, AMAX=amax, AFRT=afrt, SCAN=600)
        self.scip2 = scip2
        self.laser = False
        self.laser_broken = laser_broken
        self.ts = ts0
        self.scans = 0
        self.free_run = free_run
        self.corrupt: set[tuple[int, int]] = set()
        self.hangup_after: int | None = None
        self.received: list[str] = []
        self.thread = threading.Thread(target=self.serve, daemon=True)

    # values of one sweep: a smooth profile with error codes at every 50th step
    @staticmethod
    def value(step: int) -> int:
        if step % 50 == 7:
            return 1 + step % 19  # error code (< DMIN)
        return 500 + (step * 37) % 4000

    def write(self, lines):
        data = "".join(ln + "\n" for ln in lines)
        self.conn.sendall(data.encode("latin-1"))

    def status(self, cmd, st_):
        return [cmd, st_ + _cs(st_)]

    def info(self, cmd, items):
        out = self.status(cmd, "00")
        for k, v in items.items():
            body = f"{k}:{v}"
            out.append(body + ";" + _cs(body))
        return out + [""]

    def scan_reply(self, echo, st_, start, end, cluster, width):
        vals = []
        for s0 in range(start, end + 1, cluster):
            group = [self.value(s) for s in range(s0, min(s0 + cluster, end + 1))]
            vals.append(min(min(group), (1 << (6 * width)) - 1))
        data = "".join(_enc(v, width) for v in vals)
        ts = _enc(self.ts % (1 << 24), 4)
        self.ts += 100
        body = [data[i:i + 64] for i in range(0, len(data), 64)]
        lines = []
        for i, chunk in enumerate(body):
            line = chunk + _cs(chunk)
            if (self.scans, i) in self.corrupt:
                line = ("1" if line[0] != "1" else "2") + line[1:]
            lines.append(line)
        self.scans += 1
        out = [*self.status(echo, st_), ts + _cs(ts), *lines, ""]
        if self.hangup_after is not None:
            self.write(out[: self.hangup_after])
            self.conn.close()
            raise ConnectionAbortedError
        return out

    def handle(self, cmd):
        self.received.append(cmd)
        if cmd == "SCIP2.0":
            if self.scip2:
                return self.write([cmd, "0Ee", ""])
            self.scip2 = True
            return self.write([cmd, "0", ""])
        if not self.scip2:
            return self.write([cmd, "E", ""])  # SCIP 1.1 does not know the command
        if cmd == "VV":
            return self.write(self.info(cmd, dict(VEND="Hokuyo Automatic Co.,Ltd.",
                                                  PROD="SOKUIKI Sensor URG-04LX",
                                                  FIRM="3.3.00", PROT="SCIP 2.0",
                                                  SERI="H0000001")))
        if cmd == "PP":
            return self.write(self.info(cmd, self.params))
        if cmd == "II":
            return self.write(self.info(cmd, dict(MODL="URG-04LX", LASR="ON" if self.laser
                                                  else "OFF", SCSP="600", MESM="Normal",
                                                  SBPS="USB only", TIME=_enc(self.ts, 4),
                                                  STAT="sensor is working normally")))
        if cmd == "BM":
            if self.laser_broken:
                return self.write(self.status(cmd, "01") + [""])
            st_ = "02" if self.laser else "00"
            self.laser = True
            return self.write(self.status(cmd, st_) + [""])
        if cmd in ("QT", "RS"):
            self.laser = False
            return self.write(self.status(cmd, "00") + [""])
        if cmd[:2] in ("GD", "GS") and len(cmd) == 12:
            if not self.laser:
                return self.write(self.status(cmd, "10") + [""])
            s, e, c = int(cmd[2:6]), int(cmd[6:10]), int(cmd[10:12])
            return self.write(self.scan_reply(cmd, "00", s, e, c, 3 if cmd[1] == "D" else 2))
        if cmd[:2] in ("MD", "MS") and len(cmd) == 15:
            s, e, c = int(cmd[2:6]), int(cmd[6:10]), int(cmd[10:12])
            n = int(cmd[13:15])
            self.write(self.status(cmd, "00") + [""])
            self.laser = True
            total = n if n else self.free_run
            for k in range(total):
                left = max(n - k - 1, 0)
                self.write(self.scan_reply(cmd[:13] + f"{left:02d}", "99", s, e, c,
                                           3 if cmd[1] == "D" else 2))
            return None
        return self.write(self.status(cmd, "0E") + [""])

    def serve(self):
        f = self.conn.makefile("rb")
        try:
            for raw in f:
                self.handle(raw.decode("latin-1").rstrip("\n"))
        except (ConnectionAbortedError, OSError, ValueError):
            pass
        finally:
            try:
                self.conn.close()
            except OSError:
                pass


@pytest.fixture
def device():
    a, b = socket.socketpair()
    made = []

    def make(cfg=None, **kw):
        dev = FakeUrg(b, **kw)
        dev.thread.start()
        drv = UrgDriver(a, UrgDriverConfig(timeout=2.0, **(cfg or {})))
        made.append(dev)
        return dev, drv

    yield make
    a.shutdown(socket.SHUT_RDWR)
    a.close()
    for d in made:
        d.thread.join(timeout=2.0)


def expected_mm(start, end, cluster=1):
    return np.array([min(FakeUrg.value(s) for s in range(s0, min(s0 + cluster, end + 1)))
                     for s0 in range(start, end + 1, cluster)])


def test_connect_configures_model_from_pp(device):
    dev, drv = device(amax=700, afrt=380)
    params = drv.connect()
    assert dev.received[:3] == ["SCIP2.0", "PP", "BM"]
    assert (params.amin, params.amax, params.afrt, params.ares) == (44, 700, 380, 1024)
    assert drv.model.n_beams == 700 - 44 + 1
    np.testing.assert_allclose(drv.model.angles[0], (44 - 380) * 2 * np.pi / 1024)
    assert drv.model.min_range == 0.02 and drv.model.max_range == 5.6
    assert drv.version()["PROT"] == "SCIP 2.0"
    assert drv.state()["LASR"] == "ON"


def test_switch_when_already_in_scip2(device):
    dev, drv = device(scip2=True)
    drv.switch_to_scip2()
    drv.laser_on()
    drv.laser_on()  # status 02 (already on) is fine


def test_laser_malfunction_raises(device):
    _, drv = device(laser_broken=True)
    drv.switch_to_scip2()
    with pytest.raises(ScipStatusError) as ei:
        drv.laser_on()
    assert ei.value.status == "01"


def test_get_scan_decodes_values_and_masks_error_codes(device):
    dev, drv = device()
    drv.connect()
    scan = drv.get_scan()
    exp = expected_mm(44, 725)
    assert len(scan) == 682
    code = exp < 20
    assert code.any()
    np.testing.assert_array_equal(scan.valid, ~code)
    np.testing.assert_allclose(scan.ranges[~code], exp[~code] / 1000.0)
    # points never come from error codes
    assert scan.points().shape == (int((~code).sum()), 2)
    # a sub-range with clusters, two-character encoding (values clipped at 4095)
    frame = drv.get_frame(100, 200, cluster=3, encoding=Encoding.TWO)
    exp2 = np.minimum(expected_mm(100, 200, 3), 4095)
    np.testing.assert_array_equal(frame.values, exp2)
    sub = drv.to_scan(frame)
    assert len(sub) == exp2.size == 34


def test_gd_with_laser_off_is_a_status_error(device):
    _, drv = device()
    drv.switch_to_scip2()
    drv.parameters()
    with pytest.raises(ScipStatusError) as ei:
        drv.get_scan()
    assert ei.value.status == "10"
    assert ei.value.line == b"10" + checksum(b"10").encode()


def test_corrupted_line_raises_with_the_line(device):
    dev, drv = device()
    drv.connect()
    dev.corrupt = {(0, 5)}
    with pytest.raises(ScipChecksumError) as ei:
        drv.get_scan()
    assert ei.value.line is not None and len(ei.value.line) == 65
    # the stream stays in sync: the next scan is fine
    scan = drv.get_scan()
    assert scan.n_valid > 600


def test_stream_skips_or_raises_on_a_bad_sweep(device):
    dev, drv = device(cfg={"bad_scan": BadScanPolicy.SKIP})
    drv.connect()
    dev.corrupt = {(2, 0)}
    scans = list(drv.stream(count=5))
    assert len(scans) == 4 and drv.skipped == 1
    times = [s.time for s in scans]
    assert np.all(np.diff(times) > 0)
    for s in scans:
        np.testing.assert_allclose(s.ranges[s.valid], expected_mm(44, 725)[s.valid] / 1000.0)


def test_stream_raise_policy(device):
    dev, drv = device()
    drv.connect()
    dev.corrupt = {(1, 3)}
    got = []
    with pytest.raises(ScipChecksumError):
        for s in drv.stream(count=4):
            got.append(s)
    assert len(got) == 1


def test_unlimited_stream_then_stop(device):
    dev, drv = device(free_run=4)
    drv.connect()
    it = drv.stream(count=0)
    first = next(it)
    assert len(first) == 682
    drv.stop_stream()
    assert dev.received[-1] == "QT"
    drv.laser_on()
    assert drv.get_scan().n_valid > 600


def test_timestamp_wraps_in_stream(device):
    period = 1 << 24
    dev, drv = device(ts0=period - 250)
    drv.connect()
    frames = list(drv.stream_frames(count=5))
    raws = [f.timestamp for f in frames]
    assert raws[-1] < raws[0]  # the device clock wrapped
    np.testing.assert_allclose(np.diff([f.time for f in frames]), 0.1, atol=1e-9)


def test_unplugged_mid_reply(device):
    dev, drv = device()
    drv.connect()
    dev.hangup_after = 4  # echo, status, time stamp, one data line
    with pytest.raises(ScipDisconnectedError):
        drv.get_scan()


def test_eof_before_reply():
    a, b = socket.socketpair()
    b.close()
    drv = UrgDriver(a, UrgDriverConfig(timeout=1.0))
    with pytest.raises(ScipDisconnectedError):
        drv.switch_to_scip2()
    a.close()


def test_timeout_is_reported():
    a, b = socket.socketpair()
    drv = UrgDriver(a, UrgDriverConfig(timeout=0.05))
    with pytest.raises(urg.ScipTimeoutError):
        drv.version()
    a.close()
    b.close()


@pytest.mark.skipif(not hasattr(os, "openpty"), reason="no pseudo-terminals on this system")
def test_over_a_pty():
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)

    class PtyConn:
        """The device end of the pty, with the socket methods the fake uses."""

        def __init__(self, fd):
            self.fd = fd
            self.f = os.fdopen(os.dup(fd), "rb", buffering=0)

        def sendall(self, data):
            os.write(self.fd, data)

        def makefile(self, mode):
            return self.f

        def close(self):
            pass

    dev = FakeUrg(PtyConn(master))
    dev.thread.start()
    port = os.fdopen(slave, "r+b", buffering=0)
    drv = UrgDriver(port, UrgDriverConfig(timeout=2.0))
    drv.connect()
    scan = drv.get_scan(44, 300)
    exp = expected_mm(44, 300)
    np.testing.assert_allclose(scan.ranges[scan.valid], exp[exp >= 20] / 1000.0)
    port.close()
    os.close(master)


def test_through_pyserial():
    """The driver on a pyserial port (a socket:// URL to the fake device)."""
    pytest.importorskip("serial")
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    port = server.getsockname()[1]
    box = {}

    def accept():
        conn, _ = server.accept()
        box["dev"] = FakeUrg(conn)
        box["dev"].serve()

    th = threading.Thread(target=accept, daemon=True)
    th.start()
    drv = UrgDriver.open_serial(f"socket://127.0.0.1:{port}", config=UrgDriverConfig(timeout=2.0))
    drv.connect()
    scan = drv.get_scan(44, 200)
    exp = expected_mm(44, 200)
    np.testing.assert_allclose(scan.ranges[scan.valid], exp[exp >= 20] / 1000.0)
    drv.close()
    th.join(timeout=2.0)
    server.close()
    with pytest.raises(ScipDisconnectedError):
        UrgDriver.open_serial("socket://127.0.0.1:1", config=UrgDriverConfig(timeout=0.2))
