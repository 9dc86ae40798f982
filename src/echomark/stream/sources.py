"""Where frames come from: a TCP socket, a serial device, a file or standard input.

``SOURCE`` strings (the ``--source`` of ``echomark stream``):

- ``tcp://HOST:PORT``: a TCP connection (the sensor simulator, or a bridge in front of a sensor);
- ``serial:DEVICE`` or a character device path (``/dev/ttyACM0``): a serial port via pyserial
  (``serial:`` takes any pyserial URL, e.g. ``serial:socket://HOST:PORT``);
- ``-``: standard input (e.g. ``nc HOST PORT | echomark stream --source -``);
- any other path: a file of frames as they came off the link.

Each source has ``read() -> bytes`` (``b""`` once it has ended, ``None`` when nothing arrived
within its poll interval) and ``close()``; no read waits longer than :data:`POLL_S`, so that a
stalled source is noticed. Only TCP and serial sources can be reopened (``reconnectable``). A
source that cannot be opened or read raises :class:`SourceError`, which says what went wrong and
what to check.
"""

from __future__ import annotations

import errno
import os
import select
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
#: TCP keepalive: probe after this many idle seconds, every ``INTVL`` s, give up after ``CNT``
#: probes, so that a peer that vanished (power cut, cable pulled) ends the connection in ~11 s
KEEPALIVE = dict(TCP_KEEPIDLE=5, TCP_KEEPINTVL=2, TCP_KEEPCNT=3)


class SourceError(ConnectionError):
    """A source could not be opened or read: ``problem`` (what) and ``fix`` (what to check).

    A ``ConnectionError``, so that a reconnectable source is retried (``--reconnect``).
    """

    def __init__(self, problem: str, fix: str):
        self.problem, self.fix = problem, fix
        super().__init__(problem)


def _connect_error(exc: OSError, host: str, port: int) -> SourceError:
    """What a failed TCP connection means, in words, with what to check."""
    listening = ("is the sensor, its bridge or `echomark sensor-sim` listening there? --reconnect keeps trying")
    if isinstance(exc, socket.gaierror):
        return SourceError(f"cannot resolve host {host!r}: {exc.strerror or exc}",
                           "check the host name and the network's name service, or give an IP address")
    if isinstance(exc, ConnectionResetError):  # the peer accepted and reset before the connect returned
        return SourceError(f"connection reset by the peer {host}:{port} as it opened",
                           "the sender closed the connection abruptly: check it (its log, whether it takes one "
                           "client only); --reconnect retries")
    if isinstance(exc, ConnectionRefusedError):
        return SourceError(f"connection refused by {host}:{port}", listening)
    if isinstance(exc, (socket.timeout, TimeoutError)):
        return SourceError(f"no answer from {host}:{port} within the connect timeout",
                           "check the address, that the host is up and that no firewall drops the connection")
    if exc.errno in (errno.ENETUNREACH, errno.EHOSTUNREACH, errno.EADDRNOTAVAIL):
        return SourceError(f"cannot reach {host}:{port}: {exc.strerror or exc}",
                           "check the address and the network route to it")
    return SourceError(f"cannot connect to {host}:{port}: {exc.strerror or exc}", listening)


def _keepalive(sock: socket.socket) -> None:
    """Keepalive probes where the platform has them (a silent dead peer otherwise keeps the
    connection open for hours)."""
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_KEEPALIVE, 1)
    for name, value in KEEPALIVE.items():
        if hasattr(socket, name):
            try:
                sock.setsockopt(socket.IPPROTO_TCP, getattr(socket, name), value)
            except OSError:  # the platform names it but refuses it: the OS defaults stand
                pass


class Source:
    kind = "source"
    reconnectable = False

    def __init__(self, spec: str):
        self.spec = spec
        self._handle = None  # the open socket, port or file
        self._fd = None  # a file's or standard input's descriptor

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
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as exc:
            raise _connect_error(exc, self.host, self.port) from None
        try:
            sock.settimeout(POLL_S)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            _keepalive(sock)
        except OSError as exc:  # reset already
            sock.close()
            raise _connect_error(exc, self.host, self.port) from None
        self._handle = sock

    def read(self) -> bytes | None:
        try:
            return self._handle.recv(CHUNK_BYTES)
        except socket.timeout:
            return None
        except ConnectionResetError:
            raise SourceError(f"connection reset by the peer {self.host}:{self.port}",
                              "the sender closed the connection abruptly: check it (its log, whether it "
                              "restarted); --reconnect reconnects") from None
        except OSError as exc:  # a keepalive timeout or a broken link: the connection has ended
            raise SourceError(f"connection to {self.host}:{self.port} lost: {exc.strerror or exc}",
                              "check the sender and the network; --reconnect reconnects") from None


SERIAL_FIX = ("check the device path (e.g. /dev/ttyACM0), that it is plugged in and that you may open it "
              "(the dialout group)")
STDIN_FIX = "pipe the frames in (e.g. nc HOST PORT | echomark stream --source -) or give tcp://HOST:PORT or a file"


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
            raise SourceError(f"cannot open {self.url}: {exc}", SERIAL_FIX) from None

    def read(self) -> bytes | None:
        import serial

        try:  # what has arrived (at least a byte, waiting up to POLL_S for it): never a frame's tail late
            data = self._handle.read(max(1, min(self._handle.in_waiting, CHUNK_BYTES)))
        except (serial.SerialException, OSError) as exc:
            raise SourceError(f"{self.url}: {exc}", "check the cable and the device; --reconnect reopens it") \
                from None
        return data or None


def _stdin_is_regular_file() -> bool:
    try:
        return stat.S_ISREG(os.fstat(sys.stdin.fileno()).st_mode)
    except (AttributeError, OSError, ValueError):  # no stdin, closed, or replaced by an object without a descriptor
        return False


class FileSource(Source):
    kind = "file"

    def __init__(self, spec: str, path: Path | None, *, live: bool = False):
        super().__init__(spec)
        self.path = path
        #: standard input and FIFOs are fed by a live sender; a regular file is not, nor is standard
        #: input redirected from one (``< capture.bin``: nothing is lost by reading it at processing speed)
        self.live = live or (path is None and not _stdin_is_regular_file())

    def open(self) -> None:
        if self.path is None:  # standard input: not ours to open or close
            self._fd = self._stdin_fd()
            return
        try:
            self._handle = open(self.path, "rb", buffering=0)
        except OSError as exc:
            raise InputError(f"cannot read: {exc.strerror}", "check the path and its permissions", str(self.path)) \
                from None
        self._fd = self._handle.fileno()

    @staticmethod
    def _stdin_fd() -> int:
        """Standard input's descriptor, or why there is none (closed: ``python -c ... <&-``)."""
        stdin = sys.stdin
        try:
            fd = (stdin.buffer if hasattr(stdin, "buffer") else stdin).fileno()
            os.fstat(fd)
        except (AttributeError, ValueError, OSError):  # no stdin, a detached or closed one, a closed fd
            raise SourceError("standard input is closed", STDIN_FIX) from None
        return fd

    def read(self) -> bytes | None:
        # stdin and FIFOs can block forever: wait at most POLL_S (a regular file is always ready)
        try:
            if self.live and not select.select([self._fd], [], [], POLL_S)[0]:
                return None
            return os.read(self._fd, CHUNK_BYTES)
        except (OSError, ValueError) as exc:  # ValueError: a descriptor closed under us
            if self.path is None:
                closed = isinstance(exc, ValueError) or exc.errno == errno.EBADF
                raise SourceError("standard input is closed" if closed else f"cannot read standard input: "
                                  f"{exc.strerror or exc}", STDIN_FIX) from None
            raise SourceError(f"cannot read: {getattr(exc, 'strerror', None) or exc}",
                              "check the path and its permissions") from None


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
