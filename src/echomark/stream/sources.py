"""Where frames come from: a TCP socket, a serial device, a file or standard input.

``SOURCE`` strings (the ``--source`` of ``echomark stream``):

- ``tcp://HOST:PORT``: a TCP connection (the sensor simulator, or a bridge in front of a sensor);
- ``serial:DEVICE`` or a character device path (``/dev/ttyACM0``): a serial port via pyserial
  (``serial:`` takes any pyserial URL, e.g. ``serial:socket://HOST:PORT``);
- ``-``: standard input (e.g. ``nc HOST PORT | echomark stream --source -``);
- any other path: a file of frames as they came off the link.

Each source has ``read() -> bytes`` (``b""`` once it has ended, ``None`` when nothing arrived
within its poll interval) and ``close()``. Only TCP and serial sources can be reopened
(``reconnectable``).
"""

from __future__ import annotations

import os
import socket
import stat
import sys
from pathlib import Path
from urllib.parse import urlsplit

from ..errors import InputError

#: bytes asked for per read: a default frame and a half, so that a frame that has arrived is
#: taken in one read (each read wakes the reading thread, which competes with processing)
CHUNK_BYTES = 1 << 20
#: how long a read waits before giving control back (so that a stop request is seen)
POLL_S = 0.2


class Source:
    kind = "source"
    reconnectable = False

    def __init__(self, spec: str):
        self.spec = spec
        self._handle = None  # the open socket, port or file

    def open(self) -> None:  # pragma: no cover - every source overrides it
        raise NotImplementedError

    def read(self) -> bytes | None:  # pragma: no cover
        raise NotImplementedError

    def close(self) -> None:
        handle, self._handle = self._handle, None
        if handle is not None:
            handle.close()

    def __repr__(self):
        return f"{type(self).__name__}({self.spec!r})"


class TcpSource(Source):
    kind = "tcp"
    reconnectable = True

    def __init__(self, spec: str, host: str, port: int, *, connect_timeout_s: float = 5.0):
        super().__init__(spec)
        self.host, self.port, self.connect_timeout_s = host, port, connect_timeout_s

    def open(self) -> None:
        try:
            self._handle = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as exc:
            raise ConnectionError(f"cannot connect to {self.spec}: {exc.strerror or exc}") from None
        self._handle.settimeout(POLL_S)
        self._handle.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)

    def read(self) -> bytes | None:
        try:
            return self._handle.recv(CHUNK_BYTES)
        except socket.timeout:
            return None
        except OSError as exc:  # reset by the peer: the connection has ended
            raise ConnectionError(f"{self.spec}: {exc.strerror or exc}") from None


class SerialSource(Source):
    kind = "serial"
    reconnectable = True

    def __init__(self, spec: str, url: str, *, baud: int = 12_000_000):
        super().__init__(spec)
        self.url, self.baud = url, baud

    def open(self) -> None:
        try:
            import serial
        except ImportError:  # pragma: no cover - a core dependency
            raise InputError("reading a serial port needs pyserial", "pip install pyserial", self.spec) from None
        try:
            self._handle = serial.serial_for_url(self.url, baudrate=self.baud, timeout=POLL_S)
        except (serial.SerialException, ValueError) as exc:
            raise ConnectionError(f"cannot open {self.url}: {exc}") from None

    def read(self) -> bytes | None:
        import serial

        try:  # what has arrived (at least a byte, waiting up to POLL_S for it): never a frame's tail late
            data = self._handle.read(max(1, min(self._handle.in_waiting, CHUNK_BYTES)))
        except (serial.SerialException, OSError) as exc:
            raise ConnectionError(f"{self.url}: {exc}") from None
        return data or None


class FileSource(Source):
    kind = "file"

    def __init__(self, spec: str, path: Path | None, *, live: bool = False):
        super().__init__(spec)
        self.path = path
        #: standard input and FIFOs are fed by a live sender; a regular file is not
        self.live = live or path is None

    def open(self) -> None:
        if self.path is None:  # standard input: not ours to open or close
            return
        try:
            self._handle = open(self.path, "rb", buffering=0)
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror}", "check the path and its permissions", str(self.path)) \
                from None

    def read(self) -> bytes:
        if self.path is None:  # stdin: whatever is there, without waiting for a whole chunk
            return os.read(sys.stdin.buffer.fileno(), CHUNK_BYTES)
        return self._handle.read(CHUNK_BYTES)


def open_source(spec: str, *, baud: int = 12_000_000) -> Source:
    """A :class:`Source` for a ``SOURCE`` string (not yet opened: call ``open()``)."""
    if not isinstance(spec, str) or not spec:
        raise InputError("no source given", "give tcp://HOST:PORT, serial:DEVICE, a file, or - for stdin")
    if spec == "-":
        return FileSource(spec, None)
    if spec.startswith("tcp://"):
        u = urlsplit(spec)
        try:
            port = u.port
        except ValueError:
            port = None
        if not u.hostname or port is None or not 0 < port < 65536:
            raise InputError(f"{spec!r} is not tcp://HOST:PORT", "e.g. tcp://127.0.0.1:5555")
        return TcpSource(spec, u.hostname, port)
    if spec.startswith("serial:"):
        url = spec[len("serial:"):]
        if not url:
            raise InputError(f"{spec!r} names no device", "e.g. serial:/dev/ttyACM0")
        return SerialSource(spec, url, baud=baud)
    if "://" in spec:
        raise InputError(f"source {spec!r}: unknown scheme", "use tcp://HOST:PORT, serial:DEVICE, a file or -")
    path = Path(spec)
    try:
        mode = path.stat().st_mode
    except OSError:
        raise InputError("no such file or device", "give tcp://HOST:PORT, serial:DEVICE, a file or -", spec) from None
    if stat.S_ISCHR(mode):
        return SerialSource(spec, spec, baud=baud)
    if not (stat.S_ISREG(mode) or stat.S_ISFIFO(mode)):
        raise InputError("not a file, a FIFO or a character device", "give a file of frames, or a serial device",
                         spec)
    return FileSource(spec, path, live=stat.S_ISFIFO(mode))
