"""TCP bridge of the IMU's attitude/position stream to a remote client (thesis 3.3.3).

The recorder hands every estimation-filter (0x82) MIP packet to :meth:`TcpBridge.push`. A
sender thread forwards them, in order, to the one connected client; while no client is
connected (or it is too slow) packets wait in a bounded buffer: nothing is lost up to
``buffer_packets``, beyond that the oldest are dropped and counted. A client that comes back
receives the buffered packets first. (Bytes already handed to the kernel when a client
vanishes are lost with the connection: the bridge has no application-level acknowledgement.)
"""

from __future__ import annotations

import collections
import socket
import threading


class TcpBridge:
    def __init__(self, port: int, *, host: str = "127.0.0.1", buffer_packets: int = 10_000, log=print):
        self.buffer = collections.deque()
        self.buffer_packets = buffer_packets
        self.dropped = self.sent = self.clients = 0
        self._log = log
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._server = socket.create_server((host, port))
        self._server.settimeout(0.2)
        self.port = self._server.getsockname()[1]
        self._thread = threading.Thread(target=self._serve, name="imu-bridge", daemon=True)
        self._thread.start()

    def push(self, packet: bytes) -> None:
        with self._cond:
            if len(self.buffer) >= self.buffer_packets:
                self.buffer.popleft()
                self.dropped += 1
            self.buffer.append(packet)
            self._cond.notify()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, addr = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self.clients += 1
            self._log(f"bridge: client {addr[0]}:{addr[1]} connected ({len(self.buffer)} packets buffered)")
            with conn:
                conn.settimeout(1.0)
                while not self._stop.is_set():
                    with self._cond:
                        while not self.buffer and not self._stop.is_set():
                            self._cond.wait(0.2)
                            if _closed(conn):
                                break
                        if self._stop.is_set() or not self.buffer:
                            if _closed(conn):
                                self._log(f"bridge: client {addr[0]}:{addr[1]} gone; buffering")
                                break
                            continue
                        packet = self.buffer[0]
                    try:
                        if _closed(conn):
                            raise ConnectionResetError
                        conn.sendall(packet)
                    except OSError:
                        self._log(f"bridge: client {addr[0]}:{addr[1]} gone; buffering")
                        break
                    with self._cond:
                        if self.buffer and self.buffer[0] is packet:
                            self.buffer.popleft()
                    self.sent += 1

    def status(self) -> dict:
        with self._cond:
            return {"port": self.port, "buffered": len(self.buffer), "sent": self.sent, "dropped": self.dropped,
                    "clients": self.clients}

    def close(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        self._server.close()
        self._thread.join(timeout=3)


def _closed(conn: socket.socket) -> bool:
    """Has the client hung up? (A readable socket with nothing to read.)"""
    import select

    try:
        readable, _, _ = select.select([conn], [], [], 0)
        return bool(readable) and conn.recv(1, socket.MSG_PEEK) == b""
    except OSError:
        return True
