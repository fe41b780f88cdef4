"""SMBus-compatible clients of the simulator's I2C device emulators.

:class:`LocalSMBus` (in-process) and :class:`RemoteSMBus` (to a :class:`SMBusServer` in the
simulator process, over a Unix domain socket or TCP on loopback) have the method names, arguments
and semantics of ``smbus2.SMBus``, so a register driver runs on them unchanged: block reads and
writes are limited to 32 bytes (``ValueError``, as smbus2), words are little-endian (SMBus word
protocol), ``i2c_rdwr`` takes ``smbus2.i2c_msg`` objects and fills their buffers, and an address
without a device raises ``OSError(ENXIO)`` like the kernel's i2c-dev. Errors injected by an emulator
reach the caller as ``OSError`` with their errno, across the socket too.

A device is any object with ``transfer(ops) -> list[bytes]``, ``ops`` being the messages of one
I2C transaction: ``(False, data)`` for a write (first byte the register pointer), ``(True, n)`` for
a read of ``n`` bytes.

Wire format (little-endian), one round trip per smbus call::

    request  = u16 body_len | u8 n_msgs | n_msgs * (u8 addr | u8 is_read | u16 len | write data)
    response = u16 body_len | u16 errno (0 = ok) | concatenated read data
"""

from __future__ import annotations

import ctypes
import errno
import logging
import os
import socket
import struct
import threading
from typing import Iterable, Mapping, Sequence

__all__ = ["LocalSMBus", "RemoteSMBus", "SMBusServer", "parse_endpoint"]

I2C_SMBUS_BLOCK_MAX = 32
I2C_M_RD = 0x0001

_LOG = logging.getLogger(__name__)
_U16 = struct.Struct("<H")
_OP = struct.Struct("<BBH")
_RESP = struct.Struct("<HH")

Op = tuple[int, bool, object]  # (address, is_read, bytes to write | length to read)


def parse_endpoint(endpoint: str) -> tuple[int, object]:
    """``"unix:/path"`` or ``"tcp:HOST:PORT"`` -> (address family, socket address).

    Raises
    ------
    ValueError
        For any other form.
    """
    if endpoint.startswith("unix:") and len(endpoint) > 5:
        return socket.AF_UNIX, endpoint[5:]
    if endpoint.startswith("tcp:"):
        host, sep, port = endpoint[4:].rpartition(":")
        if sep and host and port.isdigit():
            return socket.AF_INET, (host, int(port))
    raise ValueError(f"endpoint {endpoint!r}: expected 'unix:/path' or 'tcp:127.0.0.1:PORT'")


def _dispatch(devices: Mapping[int, object], ops: Sequence[Op], nack_errno: int) -> list[bytes]:
    """Run the messages of one transaction, device by device in order."""
    out: list[bytes] = []
    i = 0
    while i < len(ops):
        addr = ops[i][0]
        j = i
        while j < len(ops) and ops[j][0] == addr:
            j += 1
        dev = devices.get(addr)
        if dev is None:
            raise OSError(nack_errno, os.strerror(nack_errno))
        out += dev.transfer([(r, p) for _, r, p in ops[i:j]])
        i = j
    return out


class _SMBusMethods:
    """smbus2.SMBus's data-transfer methods on top of ``_xfer(ops)``."""

    def _xfer(self, ops: Sequence[Op]) -> list[bytes]:  # pragma: no cover - abstract
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close()

    def close(self) -> None:
        """Release the bus (idempotent)."""

    def write_quick(self, i2c_addr: int, force=None) -> None:
        self._xfer([(i2c_addr, False, b"")])

    def read_byte(self, i2c_addr: int, force=None) -> int:
        return self._xfer([(i2c_addr, True, 1)])[0][0]

    def write_byte(self, i2c_addr: int, value: int, force=None) -> None:
        self._xfer([(i2c_addr, False, bytes((value & 0xFF,)))])

    def read_byte_data(self, i2c_addr: int, register: int, force=None) -> int:
        return self._xfer([(i2c_addr, False, bytes((register,))), (i2c_addr, True, 1)])[0][0]

    def write_byte_data(self, i2c_addr: int, register: int, value: int, force=None) -> None:
        self._xfer([(i2c_addr, False, bytes((register, value & 0xFF)))])

    def read_word_data(self, i2c_addr: int, register: int, force=None) -> int:
        lo, hi = self._xfer([(i2c_addr, False, bytes((register,))), (i2c_addr, True, 2)])[0]
        return lo | (hi << 8)

    def write_word_data(self, i2c_addr: int, register: int, value: int, force=None) -> None:
        self._xfer([(i2c_addr, False, bytes((register, value & 0xFF, (value >> 8) & 0xFF)))])

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int, force=None) -> list[int]:
        if length > I2C_SMBUS_BLOCK_MAX:
            raise ValueError("Desired block length over %d bytes" % I2C_SMBUS_BLOCK_MAX)
        return list(self._xfer([(i2c_addr, False, bytes((register,))), (i2c_addr, True, length)])[0])

    def write_i2c_block_data(self, i2c_addr: int, register: int, data: Iterable[int], force=None) -> None:
        data = bytes(data)
        if len(data) > I2C_SMBUS_BLOCK_MAX:
            raise ValueError("Data length cannot exceed %d bytes" % I2C_SMBUS_BLOCK_MAX)
        self._xfer([(i2c_addr, False, bytes((register,)) + data)])

    def i2c_rdwr(self, *i2c_msgs) -> None:
        """Combined transaction of ``smbus2.i2c_msg`` messages; read buffers are filled in place."""
        ops: list[Op] = []
        reads = []
        for msg in i2c_msgs:
            if msg.flags & I2C_M_RD:
                ops.append((msg.addr, True, msg.len))
                reads.append(msg)
            else:
                ops.append((msg.addr, False, bytes(msg)))
        for msg, data in zip(reads, self._xfer(ops)):
            ctypes.memmove(msg.buf, data, msg.len)


class LocalSMBus(_SMBusMethods):
    """In-process bus over emulators, ``{address: device}``.

    Parameters
    ----------
    devices : mapping
        I2C address -> device with ``transfer(ops)``.
    nack_errno : int
        errno for an address nobody answers (``ENXIO``; some adapters give ``EREMOTEIO``).
    """

    def __init__(self, devices: Mapping[int, object], nack_errno: int = errno.ENXIO):
        self.devices = dict(devices)
        self._nack = nack_errno
        self._closed = False

    def close(self) -> None:
        self._closed = True

    def _xfer(self, ops):
        if self._closed:
            raise OSError(errno.EBADF, "bus is closed")
        return _dispatch(self.devices, ops, self._nack)


def _encode(ops: Sequence[Op]) -> bytes:
    parts = [bytes((len(ops),))]
    for addr, is_read, payload in ops:
        if is_read:
            parts.append(_OP.pack(addr, 1, payload))
        else:
            parts.append(_OP.pack(addr, 0, len(payload)))
            parts.append(payload)
    body = b"".join(parts)
    return _U16.pack(len(body)) + body


def _decode(body: bytes) -> tuple[list[Op], int]:
    """Request body -> (ops, total bytes to read)."""
    n = body[0]
    pos = 1
    ops: list[Op] = []
    nread = 0
    for _ in range(n):
        addr, is_read, length = _OP.unpack_from(body, pos)
        pos += _OP.size
        if is_read:
            ops.append((addr, True, length))
            nread += length
        else:
            ops.append((addr, False, body[pos:pos + length]))
            pos += length
    if pos != len(body):
        raise ValueError("malformed request")
    return ops, nread


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            raise ConnectionResetError(errno.ECONNRESET, "connection closed by peer")
        buf += chunk
    return bytes(buf)


def _open_socket(endpoint: str) -> tuple[socket.socket, object]:
    family, address = parse_endpoint(endpoint)
    sock = socket.socket(family, socket.SOCK_STREAM)
    if family == socket.AF_INET:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return sock, address


class RemoteSMBus(_SMBusMethods):
    """Bus client of an :class:`SMBusServer`; one request/response round trip per smbus call.

    Parameters
    ----------
    endpoint : str
        ``"unix:/path"`` or ``"tcp:127.0.0.1:PORT"``.
    timeout_s : float
        Socket timeout per call, s. A timeout or a broken connection raises ``OSError``
        (``ETIMEDOUT`` / the socket's errno) and the next call reconnects.
    """

    def __init__(self, endpoint: str, timeout_s: float = 2.0):
        self.endpoint = endpoint
        self._timeout = timeout_s
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._connect()

    def _connect(self) -> None:
        sock, address = _open_socket(self.endpoint)
        sock.settimeout(self._timeout)
        try:
            sock.connect(address)
        except OSError:
            sock.close()
            raise
        self._sock = sock

    def close(self) -> None:
        with self._lock:
            if self._sock is not None:
                self._sock.close()
                self._sock = None

    def _xfer(self, ops):
        request = _encode(ops)
        with self._lock:
            if self._sock is None:
                self._connect()
            sock = self._sock
            try:
                sock.sendall(request)
                head = sock.recv(4096)
                if len(head) < 4:
                    head += _recv_exact(sock, 4 - len(head))
                length, status = _RESP.unpack_from(head)
                data = head[4:]
                if len(data) < length - 2:
                    data += _recv_exact(sock, length - 2 - len(data))
            except OSError as exc:
                sock.close()
                self._sock = None
                if isinstance(exc, TimeoutError) or exc.errno is None:
                    code = errno.ETIMEDOUT if isinstance(exc, TimeoutError) else errno.EIO
                    raise OSError(code, f"{os.strerror(code)} ({self.endpoint})") from exc
                raise
        if status:
            raise OSError(status, os.strerror(status))
        out = []
        pos = 0
        for _, is_read, n in ops:
            if is_read:
                out.append(data[pos:pos + n])
                pos += n
        return out


class SMBusServer:
    """Serves ``{address: device}`` to :class:`RemoteSMBus` clients from a thread of this process.

    Parameters
    ----------
    devices : mapping
        I2C address -> device with ``transfer(ops)``.
    endpoint : str
        ``"unix:/path"`` or ``"tcp:127.0.0.1:PORT"`` (port 0 picks a free port; see
        :attr:`endpoint` after :meth:`start`).
    nack_errno : int
        errno for an address without a device.

    Use as a context manager, or call :meth:`start` and :meth:`stop`.
    """

    def __init__(self, devices: Mapping[int, object], endpoint: str, nack_errno: int = errno.ENXIO):
        self.devices = dict(devices)
        self.endpoint = endpoint
        self._nack = nack_errno
        self._listener: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._conns: dict[socket.socket, threading.Thread] = {}
        self._conns_lock = threading.Lock()
        self._unix_path: str | None = None

    def __enter__(self):
        return self.start()

    def __exit__(self, exc_type, exc, tb):
        self.stop()

    def start(self) -> "SMBusServer":
        """Bind, listen and start the accept thread; returns self."""
        sock, address = _open_socket(self.endpoint)
        if sock.family == socket.AF_UNIX:
            if os.path.exists(address):
                os.unlink(address)
            self._unix_path = address
        else:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
        sock.listen(8)
        if sock.family == socket.AF_INET:
            host, port = sock.getsockname()[:2]
            self.endpoint = f"tcp:{host}:{port}"
        self._listener = sock
        self._thread = threading.Thread(target=self._accept_loop, name="smbus-server", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Close the listener and every connection, and join the threads."""
        listener, self._listener = self._listener, None
        if listener is None:
            return
        try:
            listener.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        listener.close()
        if self._thread is not None:
            self._thread.join(timeout_s)
        with self._conns_lock:
            conns = list(self._conns.items())
        for conn, _ in conns:
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for _, thread in conns:
            thread.join(timeout_s)
        if self._unix_path and os.path.exists(self._unix_path):
            os.unlink(self._unix_path)

    @property
    def running(self) -> bool:
        """True while the accept thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def _accept_loop(self) -> None:
        listener = self._listener
        while True:
            try:
                conn, _ = listener.accept()
            except OSError:
                return
            if conn.family == socket.AF_INET:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            thread = threading.Thread(target=self._serve, args=(conn,), name="smbus-conn", daemon=True)
            with self._conns_lock:
                if self._listener is None:
                    conn.close()
                    return
                self._conns[conn] = thread
            thread.start()

    def _serve(self, conn: socket.socket) -> None:
        buf = bytearray()
        try:
            while True:
                # one recv takes a whole request (usually): a 2-byte length, then the body
                try:
                    while len(buf) < 2 or len(buf) < 2 + _U16.unpack_from(buf)[0]:
                        chunk = conn.recv(4096)
                        if not chunk:
                            return
                        buf += chunk
                except OSError:
                    return
                (length,) = _U16.unpack_from(buf)
                body = bytes(buf[2:2 + length])
                del buf[:2 + length]
                conn.sendall(self._handle(body))
        except OSError:
            return
        finally:
            with self._conns_lock:
                self._conns.pop(conn, None)
            conn.close()

    def _handle(self, body: bytes) -> bytes:
        try:
            ops, _ = _decode(body)
            data = b"".join(_dispatch(self.devices, ops, self._nack))
            status = 0
        except OSError as exc:
            status, data = exc.errno or errno.EIO, b""
        except (ValueError, IndexError, struct.error):
            status, data = errno.EINVAL, b""
        except Exception:  # a device bug must not kill the server
            _LOG.exception("device transfer failed")
            status, data = errno.EIO, b""
        return _RESP.pack(2 + len(data), status) + data
