"""Hokuyo URG-04LX over the SCIP 2.0 protocol.

The protocol (Hokuyo URG-04LX, SCIP 2.0):

* A command is two letters, its parameters, an optional ``;tag`` and LF.
* A reply is the echo of the command, a status line (2 characters + checksum), data lines
  and an empty line. Data lines carry at most 64 characters, then one checksum character.
* The checksum of a line is the sum of its bytes before the checksum, low 6 bits, plus
  0x30 (``00`` -> ``P``, ``99`` -> ``b``). Lines of the VV/PP/II replies read
  ``NAME:value;C``: their checksum covers ``NAME:value`` (``DMIN:20`` -> ``4``).
* Values are 6-bit groups, each plus 0x30, most significant first: 2 characters (GS/MS,
  12 bits), 3 characters (GD/MD, 18 bits) and a 4-character time stamp in milliseconds
  (24 bits, so it wraps after about 4.66 h).

:func:`encode`, :func:`decode` and :func:`checksum` are the protocol's primitives;
:func:`parse_reply` checks one reply; :class:`UrgDriver` talks to a device over any byte
stream (a socket, a file-like object, a pty, or a pyserial port with the ``serial`` extra)
and turns its replies into :class:`~sensors.laser.Scan` objects through the model its PP
reply describes. A line that fails its checksum, a bad status and a reply cut short raise
a :class:`ScipError` subclass that carries the offending line; a bad line never yields a
scan.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from enum import Enum, IntEnum, unique
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike, NDArray

from cmlkernel.errors import CmlError, ConfigError
from sensors.laser import Scan, ScannerModel, Urg04lxConfig, urg04lx

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: Offset added to each 6-bit group and to the checksum (protocol constant).
CHAR_OFFSET = 0x30
#: Data characters per line before the checksum (protocol constant).
LINE_DATA_CHARS = 64
#: Bits of the time stamp (protocol constant).
TIMESTAMP_BITS = 24


# ---- errors ----------------------------------------------------------------------------


class ScipError(CmlError):
    """A SCIP exchange failed. ``line`` is the offending raw line (bytes, without LF)
    when there is one, ``command`` the command being answered."""

    def __init__(self, message: str, line: bytes | None = None, command: str | None = None):
        self.line = line
        self.command = command
        self.message = message
        parts = [message]
        if command:
            parts.append(f"command {command!r}")
        if line is not None:
            parts.append(f"line {line!r}")
        super().__init__("; ".join(parts))


class ScipEncodingError(ScipError, ValueError):
    """A value cannot be encoded, or a character is outside the SCIP alphabet."""


class ScipChecksumError(ScipError):
    """A line's checksum character does not match its content."""


class ScipStatusError(ScipError):
    """The device answered with an error status (``status`` holds the 2 characters)."""

    def __init__(self, message: str, status: str, line: bytes | None = None,
                 command: str | None = None):
        self.status = status
        super().__init__(message, line, command)


class ScipProtocolError(ScipError):
    """A reply is malformed: wrong echo, missing lines, wrong number of values."""


class ScipDisconnectedError(ScipError):
    """The byte stream ended (device unplugged) before a reply was complete."""


class ScipTimeoutError(ScipError):
    """The device did not answer in time."""


# ---- primitives ------------------------------------------------------------------------


def encode(value: int, width: int) -> str:
    """SCIP encoding of a non-negative integer in ``width`` characters (2, 3 or 4).

    Example: ``encode(5432, 3) == "1Dh"``, ``encode(1234, 2) == "CB"``.

    Raises:
        ScipEncodingError: ``value`` is negative or needs more than ``6 * width`` bits.
    """
    v = int(value)
    if width < 1:
        raise ScipEncodingError(f"width must be >= 1, got {width}")
    if v < 0 or v >= 1 << (6 * width):
        raise ScipEncodingError(f"{value} does not fit in {width} SCIP characters "
                                f"(0..{(1 << (6 * width)) - 1})")
    return "".join(chr(((v >> (6 * k)) & 0x3F) + CHAR_OFFSET) for k in range(width - 1, -1, -1))


def decode(text: str | bytes) -> int:
    """Integer value of SCIP characters (any length; ``decode("1Dh") == 5432``).

    Raises:
        ScipEncodingError: a character is outside ``0x30..0x6F``.
    """
    data = text.encode("latin-1") if isinstance(text, str) else bytes(text)
    if not data:
        raise ScipEncodingError("cannot decode an empty string")
    v = 0
    for b in data:
        g = b - CHAR_OFFSET
        if not 0 <= g < 64:
            raise ScipEncodingError(f"character {chr(b)!r} is not a SCIP character",
                                    line=data)
        v = (v << 6) | g
    return v


def decode_array(data: str | bytes, width: int) -> NDArray[np.int64]:
    """Vectorized :func:`decode` of consecutive ``width``-character values.

    Returns ``(len(data) // width,)`` integers.

    Raises:
        ScipEncodingError: the length is not a multiple of ``width`` or a character is
            outside the alphabet.
    """
    raw = data.encode("latin-1") if isinstance(data, str) else bytes(data)
    if len(raw) % width:
        raise ScipEncodingError(f"{len(raw)} characters is not a whole number of "
                                f"{width}-character values")
    g = np.frombuffer(raw, dtype=np.uint8).astype(np.int64) - CHAR_OFFSET
    if g.size and (g.min() < 0 or g.max() > 63):
        bad = int(np.flatnonzero((g < 0) | (g > 63))[0])
        raise ScipEncodingError(f"character {chr(raw[bad])!r} at {bad} is not a SCIP character")
    g = g.reshape(-1, width)
    shifts = 6 * np.arange(width - 1, -1, -1, dtype=np.int64)
    return cast(NDArray[np.int64], (g << shifts).sum(axis=1))


def checksum(data: str | bytes) -> str:
    """The checksum character of ``data``: byte sum, low 6 bits, plus 0x30
    (``checksum(b"00") == "P"``, ``checksum(b"DMIN:20") == "4"``)."""
    raw = data.encode("latin-1") if isinstance(data, str) else bytes(data)
    return chr((sum(raw) & 0x3F) + CHAR_OFFSET)


def encode_line(payload: str) -> str:
    """``payload`` followed by its checksum character (one data or status line, no LF)."""
    return payload + checksum(payload)


# ---- replies ---------------------------------------------------------------------------


@unique
class ReplyKind(str, Enum):
    """How the data lines of a reply are checked."""

    NONE = "none"  #: status only (BM, QT, RS, the MD/MS ack)
    INFO = "info"  #: ``NAME:value;C`` lines (VV, PP, II)
    DATA = "data"  #: ``<= 64 characters + C`` lines (GD, GS, MD, MS)


@unique
class Encoding(IntEnum):
    """Characters per range value."""

    TWO = 2  #: GS/MS: 12 bits, ranges <= 4095 mm
    THREE = 3  #: GD/MD: 18 bits


#: What the statuses mean (SCIP 2.0 specification, common and command codes).
STATUS_MESSAGES: Mapping[str, str] = {
    "00": "ok",
    "01": "invalid starting step (or BM: laser malfunction)",
    "02": "invalid end step (or BM: laser already on)",
    "03": "invalid cluster count",
    "04": "end step out of range",
    "05": "end step smaller than starting step",
    "06": "invalid scan interval",
    "07": "invalid number of scans",
    "0A": "unable to create transmission data",
    "0B": "buffer shortage or command repeated",
    "0C": "command with insufficient parameters",
    "0D": "undefined command",
    "0E": "undefined command (already in SCIP 2.0 for SCIP2.0)",
    "10": "laser is off",
    "98": "resumption after a hardware error",
    "99": "scan data (streaming)",
}


def status_message(status: str) -> str:
    """Human-readable meaning of a 2-character status."""
    if status in STATUS_MESSAGES:
        return STATUS_MESSAGES[status]
    if status.isdigit() and 50 <= int(status) <= 97:
        return "hardware trouble"
    return "unknown status"


def check_data_line(line: bytes, command: str | None = None) -> bytes:
    """Payload of a data or status line (``payload + checksum``), checksum verified.

    Raises:
        ScipChecksumError: the line is empty or its last character is not the checksum of
            the rest.
    """
    if len(line) < 2:
        raise ScipChecksumError("line too short to carry a checksum", line, command)
    body, got = line[:-1], chr(line[-1])
    if checksum(body) != got:
        raise ScipChecksumError(f"checksum {got!r} != {checksum(body)!r}", line, command)
    return body


def check_info_line(line: bytes, command: str | None = None) -> tuple[str, str]:
    """``(name, value)`` of a VV/PP/II line ``NAME:value;C`` with its checksum verified."""
    if len(line) < 3 or line[-2:-1] != b";":
        raise ScipProtocolError("information line must end with ';' and a checksum", line,
                                command)
    body, got = line[:-2], chr(line[-1])
    if checksum(body) != got:
        raise ScipChecksumError(f"checksum {got!r} != {checksum(body)!r}", line, command)
    text = body.decode("latin-1")
    name, sep, value = text.partition(":")
    if not sep:
        raise ScipProtocolError("information line has no 'NAME:'", line, command)
    return name, value


@dataclass(frozen=True)
class ScipReply:
    """One checked reply.

    Attributes:
        echo: the echoed command (without LF).
        status: the 2-character status (``"0"`` for a SCIP 1.1 answer to ``SCIP2.0``).
        lines: payloads of the data lines (checksums removed), in order.
        info: ``NAME -> value`` of VV/PP/II replies.
    """

    echo: str
    status: str
    lines: tuple[bytes, ...] = ()
    info: Mapping[str, str] = field(default_factory=dict)

    @property
    def data(self) -> bytes:
        """Concatenated payloads of the data lines (values may straddle lines)."""
        return b"".join(self.lines)


def parse_reply(lines: Sequence[bytes], kind: ReplyKind = ReplyKind.DATA,
                command: str | None = None, scip11_status: bool = False) -> ScipReply:
    """Check and split one reply given as its lines (without LF, without the final empty
    line).

    Args:
        lines: echo, status and data lines.
        kind: how data lines are checked.
        command: the command sent (the echo must equal it); ``None`` skips the check.
        scip11_status: accept a bare 1-character SCIP 1.1 status (the ``SCIP2.0`` switch).

    Raises:
        ScipProtocolError: missing or mismatched lines.
        ScipChecksumError: a line fails its checksum.
    """
    if len(lines) < 2:
        raise ScipProtocolError("reply shorter than echo + status",
                                lines[0] if lines else None, command)
    echo = lines[0].decode("latin-1")
    if command is not None and echo != command:
        raise ScipProtocolError(f"echo {echo!r} does not match the command", lines[0], command)
    st = lines[1]
    if scip11_status and len(st) == 1:
        status = st.decode("latin-1")
    else:
        status = check_data_line(st, command).decode("latin-1")
        if len(status) != 2:
            raise ScipProtocolError("status must be 2 characters + checksum", st, command)
    body = lines[2:]
    if kind is ReplyKind.INFO:
        info = dict(check_info_line(ln, command) for ln in body)
        return ScipReply(echo, status, tuple(body), info)
    if kind is ReplyKind.NONE:
        if body:
            raise ScipProtocolError("unexpected data lines", body[0], command)
        return ScipReply(echo, status)
    payloads = []
    for ln in body:
        p = check_data_line(ln, command)
        if len(p) > LINE_DATA_CHARS:
            raise ScipProtocolError(f"data line longer than {LINE_DATA_CHARS} characters", ln,
                                    command)
        payloads.append(p)
    return ScipReply(echo, status, tuple(payloads))


# ---- device description ----------------------------------------------------------------


@dataclass(frozen=True)
class UrgParameters:
    """The PP reply: model name and scan geometry.

    Attributes:
        model: MODL string.
        dmin: shortest range (mm).
        dmax: longest range (mm).
        ares: steps per turn.
        amin: first valid step.
        amax: last valid step.
        afrt: step straight ahead.
        scan_rpm: motor speed (rev/min).
    """

    model: str
    dmin: int
    dmax: int
    ares: int
    amin: int
    amax: int
    afrt: int
    scan_rpm: int

    @classmethod
    def from_info(cls, info: Mapping[str, str], line: bytes | None = None) -> UrgParameters:
        """Parse the ``NAME -> value`` map of a PP reply.

        Raises:
            ScipProtocolError: a field is missing or not an integer.
        """
        out: dict[str, Any] = {"model": info.get("MODL", "")}
        for key, name in (("DMIN", "dmin"), ("DMAX", "dmax"), ("ARES", "ares"),
                          ("AMIN", "amin"), ("AMAX", "amax"), ("AFRT", "afrt"),
                          ("SCAN", "scan_rpm")):
            if key not in info:
                raise ScipProtocolError(f"PP reply has no {key}", line, "PP")
            try:
                out[name] = int(info[key])
            except ValueError:
                raise ScipProtocolError(f"PP field {key} is not an integer: {info[key]!r}",
                                        line, "PP") from None
        return cls(**out)

    def scanner_config(self, base: Urg04lxConfig | None = None,
                       cluster: int = 1) -> Urg04lxConfig:
        """The :class:`~sensors.laser.Urg04lxConfig` with this device's figures (noise
        taken from ``base``)."""
        b = base or Urg04lxConfig()
        return replace(b, amin=self.amin, amax=self.amax, afrt=self.afrt, ares=self.ares,
                       dmin_mm=self.dmin, dmax_mm=self.dmax,
                       rate_hz=self.scan_rpm / 60.0 if self.scan_rpm > 0 else b.rate_hz,
                       cluster=cluster)

    def model_for(self, start: int | None = None, end: int | None = None, cluster: int = 1,
                  sensor: ArrayLike = (0.0, 0.0, 0.0), sensor_id: str = "urg04lx",
                  base: Urg04lxConfig | None = None) -> ScannerModel:
        """The scanner model of steps ``start..end`` (default AMIN..AMAX) by ``cluster``."""
        return urg04lx(self.scanner_config(base, cluster), sensor, sensor_id, start, end)


@dataclass(frozen=True, eq=False)
class UrgFrame:
    """One decoded sweep, before conversion to a :class:`~sensors.laser.Scan`.

    Attributes:
        echo: the echoed command.
        timestamp: raw device time stamp (ms, 24 bits, wraps).
        time: unwrapped time (s) since the driver's first time stamp plus the time offset.
        start, end, cluster: the step range and grouping of the values.
        values: ``(n,)`` raw values (mm; below DMIN they are error codes).
    """

    echo: str
    timestamp: int
    time: float
    start: int
    end: int
    cluster: int
    values: NDArray[np.int64]


class TimestampUnwrapper:
    """Turns the 24-bit millisecond time stamps into a continuous clock.

    A stamp smaller than the previous one by more than half the period is a wrap-around
    (``2**24`` ms, about 4.66 h); a small step backwards is kept as is (jitter).
    """

    def __init__(self, bits: int = TIMESTAMP_BITS):
        self.period = 1 << bits
        self._last: int | None = None
        self._wraps = 0

    def __call__(self, raw: int) -> int:
        """Unwrapped time stamp (ms) of raw stamp ``raw``."""
        if not 0 <= raw < self.period:
            raise ScipProtocolError(f"time stamp {raw} outside 0..{self.period - 1}")
        if self._last is not None and self._last - raw > self.period // 2:
            self._wraps += 1
        elif self._last is not None and raw - self._last > self.period // 2 and self._wraps:
            self._wraps -= 1  # a late stamp from before the last wrap
        self._last = raw
        return raw + self._wraps * self.period


# ---- driver ----------------------------------------------------------------------------


@unique
class BadScanPolicy(str, Enum):
    """What a stream does with a sweep that fails its checks."""

    RAISE = "raise"  #: raise the :class:`ScipError`
    SKIP = "skip"  #: drop the sweep, count it in ``UrgDriver.skipped`` and go on


@dataclass(frozen=True)
class UrgDriverConfig:
    """Driver settings.

    Attributes:
        timeout: seconds to wait for a line on sockets and serial ports.
        max_line: longest line accepted (bytes) before the stream is declared corrupt.
        max_skip_lines: lines skipped while looking for the ``SCIP2.0`` echo.
        bad_scan: :class:`BadScanPolicy` of :meth:`UrgDriver.stream`.
        time_offset: seconds added to the unwrapped device clock.
        scanner: noise and rate defaults of the model (geometry comes from PP).
    """

    timeout: float = 1.0
    max_line: int = 4096
    max_skip_lines: int = 16
    bad_scan: BadScanPolicy = BadScanPolicy.RAISE
    time_offset: float = 0.0
    scanner: Urg04lxConfig = field(default_factory=Urg04lxConfig)


class _Channel:
    """Line-oriented reads and writes over a socket or a file-like object."""

    def __init__(self, stream: Any, timeout: float):
        self._sock = None
        if hasattr(stream, "recv") and hasattr(stream, "sendall"):
            self._sock = stream
            stream.settimeout(timeout)
            self._reader = stream.makefile("rb")
            self._write = stream.sendall
        elif hasattr(stream, "readline") and hasattr(stream, "write"):
            self._reader = stream
            self._write = stream.write
        else:
            raise ConfigError("the URG stream must be a socket or have readline() and write()",
                              key="stream")
        self._flush = getattr(stream, "flush", None)

    def write(self, data: bytes) -> None:
        try:
            self._write(data)
            if self._flush is not None:
                self._flush()
        except TimeoutError:
            raise ScipTimeoutError("the device does not accept data") from None
        except OSError as e:  # broken pipe: the device is gone
            raise ScipDisconnectedError(f"cannot write to the device: {e}") from None

    def readline(self, limit: int) -> bytes:
        try:
            return bytes(self._reader.readline(limit))
        except TimeoutError:
            raise ScipTimeoutError("no reply from the device") from None
        except OSError as e:  # a pty whose other side closed, a reset socket
            raise ScipDisconnectedError(f"stream error: {e}") from None

    def close(self) -> None:
        if self._sock is not None:
            self._reader.close()


class UrgDriver:
    """SCIP 2.0 driver for a Hokuyo URG-04LX over any byte stream.

    Typical use::

        drv = UrgDriver(socket_or_serial)
        drv.connect()                 # SCIP2.0, PP (configures the model), BM
        scan = drv.get_scan()         # one GD sweep -> Scan
        for scan in drv.stream(count=100):   # MD stream
            ...

    Args:
        stream: a connected socket, a file-like object opened in binary mode (a pty), or
            a pyserial port (see :meth:`open_serial`).
        config: :class:`UrgDriverConfig`.
        sensor: mounting pose of the scanner on the robot ``(3,)``.
        sensor_id: name given to the scans.
    """

    def __init__(self, stream: Any, config: UrgDriverConfig | None = None,
                 sensor: ArrayLike = (0.0, 0.0, 0.0), sensor_id: str = "urg04lx"):
        self.config = config or UrgDriverConfig()
        self._ch = _Channel(stream, self.config.timeout)
        self.sensor = np.asarray(sensor, dtype=float)
        self.sensor_id = sensor_id
        self.parameters_: UrgParameters | None = None
        self.model: ScannerModel = urg04lx(self.config.scanner, self.sensor, sensor_id)
        self.skipped = 0
        self._clock = TimestampUnwrapper()
        self._models: dict[tuple[int, int, int], ScannerModel] = {}
        self._owned: Any = None

    @classmethod
    def open_serial(cls, port: str, baudrate: int = 19200,
                    config: UrgDriverConfig | None = None, **kwargs: Any) -> UrgDriver:
        """Open a serial port with pyserial (``pip install cmlkernel[serial]``).

        ``port`` is a device (``/dev/ttyACM0``, ``COM3``) or any pyserial URL
        (``socket://host:port`` for a URG behind a serial-to-network bridge)."""
        try:
            import serial
        except ImportError:
            raise ConfigError("pyserial is not installed: pip install 'cmlkernel[serial]'",
                              key="port") from None
        cfg = config or UrgDriverConfig()
        try:
            port_obj = serial.serial_for_url(port, baudrate=baudrate, timeout=cfg.timeout)
        except (serial.SerialException, ValueError) as e:
            raise ScipDisconnectedError(f"cannot open {port!r}: {e}") from None
        drv = cls(port_obj, cfg, **kwargs)
        drv._owned = port_obj
        return drv

    def close(self) -> None:
        """Release the stream's reader; a port opened by :meth:`open_serial` is closed too
        (other streams belong to the caller)."""
        self._ch.close()
        if self._owned is not None:
            self._owned.close()
            self._owned = None

    # ---- low level ---------------------------------------------------------------------
    def send(self, command: str) -> None:
        """Write one command (LF appended)."""
        if "\n" in command:
            raise ConfigError("a SCIP command must not contain LF", key="command")
        self._ch.write(command.encode("latin-1") + b"\n")

    def _line(self, command: str | None, pending: list[bytes]) -> bytes:
        raw = self._ch.readline(self.config.max_line + 1)
        if not raw:
            where = "before the reply" if not pending else "in the middle of a reply"
            raise ScipDisconnectedError(f"stream ended {where} (device unplugged?)",
                                        pending[-1] if pending else None, command)
        if not raw.endswith(b"\n"):
            if len(raw) > self.config.max_line:
                raise ScipProtocolError(f"line longer than {self.config.max_line} bytes",
                                        raw[:80], command)
            raise ScipDisconnectedError("stream ended in the middle of a line", raw, command)
        return raw[:-1]

    def read_lines(self, command: str | None = None) -> list[bytes]:
        """Lines of one reply up to (not including) the terminating empty line."""
        lines: list[bytes] = []
        while True:
            ln = self._line(command, lines)
            if not ln:
                if not lines:
                    continue  # a stray empty line between replies
                return lines
            lines.append(ln)

    def command(self, command: str, kind: ReplyKind = ReplyKind.NONE,
                ok: Sequence[str] = ("00",)) -> ScipReply:
        """Send ``command``, read and check its reply.

        Raises:
            ScipStatusError: the status is not in ``ok``.
            ScipChecksumError, ScipProtocolError, ScipDisconnectedError, ScipTimeoutError.
        """
        self.send(command)
        lines = self.read_lines(command)
        reply = parse_reply(lines, kind, command)
        if reply.status not in ok:
            raise ScipStatusError(f"status {reply.status} ({status_message(reply.status)})",
                                  reply.status, lines[1], command)
        return reply

    # ---- commands ----------------------------------------------------------------------
    def switch_to_scip2(self) -> None:
        """Send ``SCIP2.0``: the sensor boots in SCIP 1.1 and answers status ``0``; one
        already in SCIP 2.0 answers ``0E``. Both are success."""
        cmd = "SCIP2.0"
        self.send(cmd)
        for _ in range(self.config.max_skip_lines):
            ln = self._line(cmd, [])
            if ln == cmd.encode():
                break
        else:
            raise ScipProtocolError("no SCIP2.0 echo from the device", None, cmd)
        rest = self.read_lines(cmd)
        reply = parse_reply([ln, *rest], ReplyKind.NONE, cmd, scip11_status=True)
        if reply.status not in ("0", "00", "0E"):
            raise ScipStatusError(f"cannot switch to SCIP 2.0: status {reply.status}",
                                  reply.status, rest[0] if rest else None, cmd)

    def version(self) -> dict[str, str]:
        """VV: vendor, product, firmware, protocol and serial number."""
        return dict(self.command("VV", ReplyKind.INFO).info)

    def parameters(self) -> UrgParameters:
        """PP: the device's scan geometry; configures :attr:`model` from it."""
        reply = self.command("PP", ReplyKind.INFO)
        params = UrgParameters.from_info(reply.info)
        self.parameters_ = params
        self._models.clear()
        self.model = params.model_for(sensor=self.sensor, sensor_id=self.sensor_id,
                                      base=self.config.scanner)
        return params

    def state(self) -> dict[str, str]:
        """II: model, laser state, motor speed, measurement mode, bit rate, time, status."""
        return dict(self.command("II", ReplyKind.INFO).info)

    def laser_on(self) -> None:
        """BM: switch the laser on (status 02, already on, is fine; 01 is a malfunction)."""
        self.command("BM", ReplyKind.NONE, ok=("00", "02"))

    def laser_off(self) -> None:
        """QT: switch the laser off (also stops a stream, see :meth:`stop_stream`)."""
        self.command("QT", ReplyKind.NONE)

    def reset(self) -> None:
        """RS: reset the device's settings (laser off, default speed)."""
        self.command("RS", ReplyKind.NONE)

    def connect(self) -> UrgParameters:
        """Switch to SCIP 2.0, read PP (configuring the model) and switch the laser on."""
        self.switch_to_scip2()
        params = self.parameters()
        self.laser_on()
        return params

    # ---- scans -------------------------------------------------------------------------
    def _range(self, start: int | None, end: int | None, cluster: int) -> tuple[int, int, int]:
        p = self.parameters_
        amin = p.amin if p else self.config.scanner.amin
        amax = p.amax if p else self.config.scanner.amax
        s = amin if start is None else int(start)
        e = amax if end is None else int(end)
        if not (0 <= s <= e <= 9999) or not 1 <= cluster <= 99:
            raise ConfigError(f"invalid step range {s}..{e} or cluster {cluster}", key="start")
        return s, e, int(cluster)

    def _model(self, start: int, end: int, cluster: int) -> ScannerModel:
        key = (start, end, cluster)
        m = self._models.get(key)
        if m is None:
            p = self.parameters_
            if p is None:
                cfg = replace(self.config.scanner, cluster=cluster)
                m = urg04lx(cfg, self.sensor, self.sensor_id, start, end)
            else:
                m = p.model_for(start, end, cluster, self.sensor, self.sensor_id,
                                self.config.scanner)
            self._models[key] = m
        return m

    def _frame(self, lines: list[bytes], command: str, start: int, end: int, cluster: int,
               width: int, ok: str) -> UrgFrame:
        """Decode one scan reply (echo already checked by the caller)."""
        reply = parse_reply(lines, ReplyKind.DATA, None)
        if reply.status != ok:
            raise ScipStatusError(f"status {reply.status} ({status_message(reply.status)})",
                                  reply.status, lines[1], command)
        if not reply.lines:
            raise ScipProtocolError("scan reply without a time stamp", lines[-1], command)
        ts_line = reply.lines[0]
        if len(ts_line) != 4:
            raise ScipProtocolError("time stamp line must hold 4 characters + checksum",
                                    lines[2], command)
        ts = decode(ts_line)  # the checksum character is already stripped
        n = -(-(end - start + 1) // cluster)
        data = b"".join(reply.lines[1:])
        if len(data) != n * width:
            raise ScipProtocolError(f"expected {n} values of {width} characters, got "
                                    f"{len(data)} characters", lines[-1], command)
        values = decode_array(data, width)
        t = self._clock(ts) / 1000.0 + self.config.time_offset
        return UrgFrame(reply.echo, ts, t, start, end, cluster, values)

    def to_scan(self, frame: UrgFrame) -> Scan:
        """The :class:`~sensors.laser.Scan` of a frame (error codes below DMIN masked)."""
        return self._model(frame.start, frame.end, frame.cluster).scan_from_mm(frame.values,
                                                                               frame.time)

    def get_frame(self, start: int | None = None, end: int | None = None, cluster: int = 1,
                  encoding: Encoding = Encoding.THREE) -> UrgFrame:
        """GD (3 characters) or GS (2 characters): one sweep of steps ``start..end``.

        Raises:
            ScipStatusError: e.g. status 10 when the laser is off.
        """
        s, e, c = self._range(start, end, cluster)
        enc = Encoding(encoding)
        cmd = f"{'GD' if enc is Encoding.THREE else 'GS'}{s:04d}{e:04d}{c:02d}"
        self.send(cmd)
        lines = self.read_lines(cmd)
        if lines[0].decode("latin-1") != cmd:
            raise ScipProtocolError("echo does not match the command", lines[0], cmd)
        return self._frame(lines, cmd, s, e, c, int(enc), "00")

    def get_scan(self, start: int | None = None, end: int | None = None, cluster: int = 1,
                 encoding: Encoding = Encoding.THREE) -> Scan:
        """One GD/GS sweep as a :class:`~sensors.laser.Scan`."""
        return self.to_scan(self.get_frame(start, end, cluster, encoding))

    def stream_frames(self, start: int | None = None, end: int | None = None,
                      cluster: int = 1, interval: int = 0, count: int = 0,
                      encoding: Encoding = Encoding.THREE) -> Iterator[UrgFrame]:
        """MD (3 characters) or MS (2 characters): a stream of sweeps.

        Args:
            start, end, cluster: step range and grouping.
            interval: sweeps skipped between two transmitted ones (0-9).
            count: number of sweeps (1-99); 0 streams until :meth:`stop_stream`.
            encoding: :class:`Encoding` of the values.

        Yields:
            Frames in order. A sweep failing its checks raises, or is skipped and counted in
            :attr:`skipped` with ``BadScanPolicy.SKIP``; it is never yielded.
        """
        s, e, c = self._range(start, end, cluster)
        if not (0 <= interval <= 9 and 0 <= count <= 99):
            raise ConfigError(f"interval must be 0-9 and count 0-99, got {interval}, {count}",
                              key="count")
        enc = Encoding(encoding)
        head = f"{'MD' if enc is Encoding.THREE else 'MS'}{s:04d}{e:04d}{c:02d}{interval:d}"
        cmd = f"{head}{count:02d}"
        self.command(cmd, ReplyKind.NONE)  # the ack: echo, 00, empty line
        received = 0
        while count == 0 or received < count:
            lines = self.read_lines(cmd)
            try:
                echo = lines[0].decode("latin-1")
                if not (echo.startswith(head) and len(echo) == len(cmd)):
                    raise ScipProtocolError("stream echo does not match the command",
                                            lines[0], cmd)
                frame = self._frame(lines, cmd, s, e, c, int(enc), "99")
            except (ScipChecksumError, ScipProtocolError, ScipStatusError) as err:
                received += 1
                if self.config.bad_scan is BadScanPolicy.RAISE:
                    raise
                self.skipped += 1
                log.warning("skipping a bad sweep: %s", err)
                continue
            received += 1
            yield frame

    def stream(self, start: int | None = None, end: int | None = None, cluster: int = 1,
               interval: int = 0, count: int = 0,
               encoding: Encoding = Encoding.THREE) -> Iterator[Scan]:
        """:meth:`stream_frames` converted to :class:`~sensors.laser.Scan` objects."""
        for frame in self.stream_frames(start, end, cluster, interval, count, encoding):
            yield self.to_scan(frame)

    def stop_stream(self) -> None:
        """Send QT and skip stream data until its reply (laser off, stream stopped)."""
        self.send("QT")
        for _ in range(10_000):
            lines = self.read_lines("QT")
            if lines and lines[0] == b"QT":
                reply = parse_reply(lines, ReplyKind.NONE, "QT")
                if reply.status != "00":
                    raise ScipStatusError(f"QT status {reply.status}", reply.status,
                                          lines[1], "QT")
                return
        raise ScipProtocolError("no QT reply after 10000 replies", None, "QT")
