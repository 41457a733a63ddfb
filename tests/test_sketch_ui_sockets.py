"""The sketch UI's server against slow, stalled and oversized clients, with real sockets.

No storage is needed: what is tested happens before a request reaches NES (the API answers
"storage unreachable" if asked).
"""

from __future__ import annotations

import socket
import time

import pytest

from reward_service.sketch_ui import SketchApi, SketchServer, SketchUiConfig
from wire.bus import BusConfig, open_session
from wire.keys import Keys
from wire.nes import NesClient

TIMEOUT_S = 0.5
HEAD = ("POST /api/sketches HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
        "Content-Length: {n}\r\n\r\n")

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def server(port):
    with open_session(BusConfig.loopback(port, namespace="sockets")) as session:
        api = SketchApi(NesClient(session, Keys("sockets"), timeout_s=0.5),
                        SketchUiConfig(port=0, request_timeout_s=TIMEOUT_S, max_body_bytes=4096))
        with SketchServer(api) as s:
            yield s


def _connect(server: SketchServer) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", server.port), timeout=10)
    sock.settimeout(10)  # the test's own bound: the server must act well before it
    return sock


def _read_all(sock: socket.socket) -> bytes:
    """Everything until the server closes the connection."""
    chunks = []
    while chunk := sock.recv(65536):
        chunks.append(chunk)
    return b"".join(chunks)


def _alive(server: SketchServer) -> bool:
    with _connect(server) as sock:
        sock.sendall(b"GET /api/config HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        return _read_all(sock).startswith(b"HTTP/1.1 200")


def test_a_body_shorter_than_promised_is_answered_408_and_the_thread_freed(server):
    with _connect(server) as sock:
        began = time.monotonic()
        sock.sendall(HEAD.format(n=1000).encode() + b'{"episode')  # promises 1000 bytes, sends 10
        reply = _read_all(sock)
        waited_s = time.monotonic() - began
    assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
    assert waited_s < TIMEOUT_S + 2.0
    assert _alive(server)


def test_a_trickled_request_is_cut_off_at_the_deadline(server):
    with _connect(server) as sock:
        began = time.monotonic()
        sock.sendall(HEAD.format(n=1000).encode())
        try:
            while time.monotonic() - began < 10:  # one byte every 0.2 s: never idle for the timeout
                sock.sendall(b" ")
                time.sleep(0.2)
        except (BrokenPipeError, ConnectionResetError):
            pass
        reply = _read_all(sock)
        waited_s = time.monotonic() - began
    assert reply.startswith(b"HTTP/1.1 408"), reply[:200]
    assert waited_s < 2 * TIMEOUT_S + 2.0


def test_slow_headers_and_idle_connections_are_closed(server):
    with _connect(server) as sock:
        began = time.monotonic()
        try:
            while time.monotonic() - began < 10:  # a request line that never ends
                sock.sendall(b"G")
                time.sleep(0.2)
        except (BrokenPipeError, ConnectionResetError):
            pass
        _read_all(sock)
        assert time.monotonic() - began < 2 * TIMEOUT_S + 2.0
    with _connect(server) as sock:  # connects and says nothing
        began = time.monotonic()
        assert _read_all(sock) == b""
        assert time.monotonic() - began < TIMEOUT_S + 2.0
    assert _alive(server)


def test_a_body_over_the_cap_is_refused_unread(server):
    with _connect(server) as sock:
        sock.sendall(HEAD.format(n=10 ** 9).encode())  # and never sends the gigabyte
        reply = _read_all(sock)
    assert reply.startswith(b"HTTP/1.1 413") and b"4096" in reply
    assert _alive(server)


def test_timeouts_and_cap_are_validated():
    with pytest.raises(ValueError, match="request_timeout_s"):
        SketchUiConfig(request_timeout_s=0)
    with pytest.raises(ValueError, match="max_body_bytes"):
        SketchUiConfig(max_body_bytes=10)
