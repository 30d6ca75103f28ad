"""TCP bridge of the IMU's attitude/position stream to remote clients (thesis 3.3.3).

The recorder hands every estimation-filter (0x82) MIP packet to :meth:`TcpBridge.push`, which
never blocks. Each connected client has its own bounded queue and its own sender thread: every
client receives every packet, in order (a second client gets its own copy; nobody takes anything
from another), and a client that stops reading only fills its own queue (the oldest of its
packets are then dropped and counted) and is disconnected after ``send_timeout_s`` without
progress; the others are not slowed. While no client is connected, packets wait in a bounded
backlog (the oldest dropped and counted beyond ``buffer_packets``) that the next client receives
first; a client that leaves hands its unsent packets back to the backlog.

Who may connect: the bridge listens on 127.0.0.1 unless another ``host`` is given; then a
``token`` (the client's first line, ``TOKEN\\n``, within ``auth_timeout_s``) or an ``allow``
list of networks (``192.168.1.0/24``) is required, and a client that fails either is refused
before it receives anything. At most ``max_clients`` are connected at once; others are refused.
(Bytes already handed to the kernel when a client vanishes are lost with the connection: the
bridge has no application-level acknowledgement.)
"""

from __future__ import annotations

import collections
import hmac
import ipaddress
import select
import socket
import threading

from aeromap.errors import ConfigError


def is_loopback(host: str) -> bool:
    """Whether listening on ``host`` keeps the server to this machine (127.0.0.0/8, ::1, [::1], localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class _Client:
    def __init__(self, conn: socket.socket, addr, limit: int):
        self.conn, self.addr, self.limit = conn, addr, limit
        self.queue: collections.deque = collections.deque()
        self.sent = self.dropped = 0
        self.gone = threading.Event()

    @property
    def name(self) -> str:
        return f"{self.addr[0]}:{self.addr[1]}"


class TcpBridge:
    def __init__(self, port: int, *, host: str = "127.0.0.1", buffer_packets: int = 10_000, token: str | None = None,
                 allow=(), max_clients: int = 4, auth_timeout_s: float = 2.0, send_timeout_s: float = 10.0, log=print):
        self.allow = [_network(a) for a in allow]
        if not is_loopback(host) and not token and not self.allow:
            raise ConfigError(f"--bridge-host {host}: opens the bridge beyond this machine; allowed only with "
                              "--bridge-token (or AEROMAP_BRIDGE_TOKEN) or --bridge-allow NETWORK")
        self.host, self.token, self.max_clients = host, token, max_clients
        self.auth_timeout_s, self.send_timeout_s = auth_timeout_s, send_timeout_s
        self.buffer_packets = buffer_packets
        self.backlog: collections.deque = collections.deque()
        self.clients: list[_Client] = []  # connected and let in
        self.dropped = self.sent = self.accepted = self.refused = 0
        self._log = log
        self._cond = threading.Condition()
        self._stop = threading.Event()
        try:
            self._server = socket.create_server((host, port))
        except OSError as e:
            raise ConfigError(f"--bridge-port {port} on {host}: {e.strerror}") from None
        self._server.settimeout(0.2)
        self.port = self._server.getsockname()[1]
        self._threads: list[threading.Thread] = []
        self._thread = threading.Thread(target=self._accept, name="imu-bridge", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ packets in

    def push(self, packet: bytes) -> None:
        """One packet to every client (or to the backlog while there is none); never blocks."""
        with self._cond:
            targets = self.clients
            if not targets:
                self._append(self.backlog, packet, self.buffer_packets)
            for c in targets:
                before = len(c.queue)
                self._append(c.queue, packet, c.limit)
                c.dropped += before + 1 - len(c.queue)
            self._cond.notify_all()

    def _append(self, queue: collections.deque, packet: bytes, limit: int) -> None:
        if len(queue) >= limit:
            queue.popleft()
            self.dropped += 1
        queue.append(packet)

    # ------------------------------------------------------------------ clients

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, addr = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if self.allow and not any(ipaddress.ip_address(addr[0]) in net for net in self.allow):
                self._refuse(conn, addr, "not in --bridge-allow")
                continue
            with self._cond:
                full = len(self.clients) + self._pending() >= self.max_clients
            if full:
                self._refuse(conn, addr, f"already {self.max_clients} clients")
                continue
            client = _Client(conn, addr, self.buffer_packets)
            t = threading.Thread(target=self._serve, args=(client,), name=f"imu-bridge-{addr[1]}", daemon=True)
            self._threads = [x for x in self._threads if x.is_alive()] + [t]
            t.start()

    def _pending(self) -> int:
        """Client threads started but not yet let in (counted against the cap)."""
        return sum(1 for t in self._threads if t.is_alive()) - len(self.clients)

    def _refuse(self, conn: socket.socket, addr, why: str) -> None:
        self.refused += 1
        self._log(f"bridge: refused {addr[0]}:{addr[1]} ({why})")
        conn.close()

    def _serve(self, c: _Client) -> None:
        with c.conn:
            if self.token and not self._authorized(c):
                self._refuse(c.conn, c.addr, "wrong or missing token")
                return
            with self._cond:
                if not self.clients:  # the first one back receives what waited
                    c.queue.extend(self.backlog)
                    self.backlog.clear()
                self.clients.append(c)
                self.accepted += 1
                queued = len(c.queue)
            self._log(f"bridge: client {c.name} connected ({queued} packets waiting for it)")
            try:
                self._send_loop(c)
            finally:
                with self._cond:
                    self.clients.remove(c)
                    if not self.clients:  # nobody else to send them to: kept for the next client
                        self.backlog.extendleft(reversed(c.queue))
                        while len(self.backlog) > self.buffer_packets:
                            self.backlog.popleft()
                            self.dropped += 1
                self._log(f"bridge: client {c.name} gone; {'buffering' if not self.clients else 'others remain'}")

    def _authorized(self, c: _Client) -> bool:
        c.conn.settimeout(self.auth_timeout_s)
        line = b""
        try:
            while not line.endswith(b"\n") and len(line) < 4096:
                chunk = c.conn.recv(1)
                if not chunk:
                    return False
                line += chunk
        except OSError:
            return False
        return hmac.compare_digest(line.strip(), self.token.encode())

    def _send_loop(self, c: _Client) -> None:
        c.conn.settimeout(self.send_timeout_s)
        while not self._stop.is_set():
            with self._cond:
                while not c.queue and not self._stop.is_set():
                    self._cond.wait(0.2)
                    if _closed(c.conn):
                        return
                if self._stop.is_set():
                    return
                packet = c.queue[0]
            try:
                if _closed(c.conn):
                    return
                c.conn.sendall(packet)
            except OSError:  # gone, or not reading for send_timeout_s: the connection cannot resume mid-packet
                with self._cond:
                    if c.queue and c.queue[0] is packet:
                        c.queue.popleft()  # maybe partly sent: not sent again
                self._log(f"bridge: client {c.name} stopped reading or vanished; disconnected")
                return
            with self._cond:
                if c.queue and c.queue[0] is packet:
                    c.queue.popleft()
                c.sent += 1
                self.sent += 1

    def status(self) -> dict:
        with self._cond:
            return {"host": self.host, "port": self.port, "buffered": len(self.backlog), "sent": self.sent,
                    "dropped": self.dropped, "clients": self.accepted, "connected": len(self.clients),
                    "refused": self.refused}

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._server.close()
        self._thread.join(timeout=3)
        for t in self._threads:
            t.join(timeout=3)


def _network(text: str):
    try:
        return ipaddress.ip_network(text, strict=False)
    except ValueError:
        raise ConfigError(f"--bridge-allow {text!r}: allowed: an address or network (192.168.1.0/24)") from None


def _closed(conn: socket.socket) -> bool:
    """Has the client hung up? (Readable with nothing to read; what a client sends is discarded.)"""
    try:
        readable, _, _ = select.select([conn], [], [], 0)
        if not readable:
            return False
        return conn.recv(4096, socket.MSG_DONTWAIT) == b""
    except BlockingIOError:
        return False
    except OSError:
        return True
