"""Meshcat helpers: a Meshcat session only its owner drives.

Drake's Meshcat server (C++, uWebSockets) has no access control of its own: any client that
reaches its port can load the page and, through its WebSocket, press the buttons and move the
sliders of a live session (the teleop's target, its tests, its quit button), and it does not
check the ``Origin`` of a WebSocket handshake, so any web page open in the user's browser can
do the same with a cross-site ``ws://localhost:7000``. So :func:`start_meshcat` puts a small
gate (:class:`MeshcatGate`) in front of it:

* Drake's server listens on localhost at a port of the system's choosing; the gate listens
  where the user asked (``localhost`` by default; ``--host 0.0.0.0`` warns).
* Every HTTP request and WebSocket handshake must carry the session's token: in the URL the
  command prints (``http://localhost:7000/?token=...``: the first request trades it for a
  cookie, ``HttpOnly; SameSite=Strict``, and is redirected to the plain page) or in that
  cookie. Anything else gets ``403``.
* A WebSocket handshake whose ``Origin`` is not the page's own origin is refused, token or
  not: a cross-site page cannot drive the session.

What the gate protects against: web pages in the user's browser (cross-site WebSockets, DNS
rebinding: neither can know the token, and the cookie is never sent cross-site), and other
machines on the network when the gate listens beyond localhost (they need the printed URL).
What it does not: another process or user **on this machine** can still connect to Drake's
own port on 127.0.0.1 directly (Drake offers no socket that only its owner can open); and the
traffic, the token included, is plain HTTP, readable by anyone who can watch the network, so
a non-local ``--host`` belongs on a trusted network only.
"""

from __future__ import annotations

import hmac
import secrets
import selectors
import socket
import threading
import urllib.parse
import warnings
import weakref

from pydrake.geometry import Meshcat, MeshcatParams

from scara_drake.base.errors import ConfigError

LOCAL_HOSTS = ("localhost", "127.0.0.1", "::1")
#: the ports the gate tries when none is given (Drake's own default range)
PORTS = range(7000, 7100)
#: the largest request head the gate reads, and how long it waits for it
MAX_HEAD_BYTES = 16 * 1024
HEAD_TIMEOUT_S = 10.0

_SESSIONS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


def start_meshcat(host: str = "localhost", port: int | None = None, gate: bool = True):
    """A ``pydrake.geometry.Meshcat`` reachable at ``host``:``port`` (default localhost, the
    first free port from 7000) only through a :class:`MeshcatGate` that asks for the session's
    token (:func:`session_url` is the URL to open). ``gate=False`` gives Drake's server itself
    on ``host`` (the old behaviour: no access control)."""
    if not isinstance(host, str) or not host.strip() or host != host.strip():
        # Drake takes '' as every interface, and its URL would still say localhost
        raise ConfigError(f"Meshcat host {host!r}: give an interface name or address (localhost, or 0.0.0.0 "
                          "for every interface, which warns)")
    if host not in LOCAL_HOSTS:
        warnings.warn(f"Meshcat will listen on {host!r}: anyone on the network who has the printed URL (with its "
                      "token) can control the session, and the traffic is plain HTTP: use it on a trusted network "
                      "only", stacklevel=2)
    if not gate:
        params = MeshcatParams(host=host)
        if port is not None:
            params.port = int(port)
        return Meshcat(params)
    gate_ = MeshcatGate(host, port)  # first: the user's port is the gate's
    try:
        meshcat = Meshcat(MeshcatParams(host="localhost", port=0))
    except BaseException:
        gate_.close()
        raise
    gate_.start(meshcat.port())
    _SESSIONS[meshcat] = gate_
    return meshcat


def session_url(meshcat) -> str:
    """The URL that opens ``meshcat``'s session: the gate's, with its token (Drake's own URL
    for a Meshcat without a gate)."""
    gate = _SESSIONS.get(meshcat)
    return gate.url if gate is not None else meshcat.web_url()


def replay_written(meshcat, out) -> None:
    """The end of a command's run shown in ``meshcat``: says where its replay.html (in ``out``)
    is and, on a terminal, keeps the page live until Enter."""
    import sys

    print(f"wrote {out / 'replay.html'} (opens offline in any browser)")
    if sys.stdin.isatty():
        input(f"Meshcat is live at {session_url(meshcat)}; press Enter to quit ")


def session_gate(meshcat) -> "MeshcatGate | None":
    return _SESSIONS.get(meshcat)


def _bind(host: str, port: int | None) -> socket.socket:
    ports = [int(port)] if port is not None else list(PORTS)
    last = None
    for candidate in ports:
        try:
            infos = socket.getaddrinfo(host, candidate, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        except socket.gaierror as err:
            raise RuntimeError(f"Meshcat host {host!r} is not an address of this machine: {err}") from None
        for family, kind, proto, _, address in infos:
            sock = socket.socket(family, kind, proto)
            try:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                sock.bind(address)
                sock.listen(16)
                return sock
            except OSError as err:
                last = err
                sock.close()
    raise RuntimeError(f"Meshcat failed to open a websocket port on {host} "
                       f"({'port ' + str(port) if port is not None else 'ports 7000-7099'}): {last}")


class MeshcatGate:
    """A TCP gate that passes a request to Drake's Meshcat server only with the session's
    token (see the module's docstring). Runs in daemon threads; :meth:`close` stops it."""

    def __init__(self, host: str = "localhost", port: int | None = None):
        self.host = host
        self.token = secrets.token_urlsafe(18)
        self.sock = _bind(host, port)
        self.port = self.sock.getsockname()[1]
        self.cookie = f"scara_meshcat_{self.port}"
        shown = host if host not in ("0.0.0.0", "::", "") else socket.gethostname()
        shown = f"[{shown}]" if ":" in shown else shown
        self.url = f"http://{shown}:{self.port}/?token={self.token}"
        self.backend = None
        self.refused = 0  # requests turned away (tests read it)
        self._closed = threading.Event()

    def start(self, backend_port: int) -> None:
        self.backend = ("127.0.0.1", int(backend_port))
        threading.Thread(target=self._serve, name="meshcat-gate", daemon=True).start()

    def close(self) -> None:
        self._closed.set()
        try:
            self.sock.close()
        except OSError:
            pass

    # ------------------------------------------------------------------ serving
    def _serve(self) -> None:
        while not self._closed.is_set():
            try:
                client, _ = self.sock.accept()
            except OSError:
                return
            threading.Thread(target=self._handle, args=(client,), name="meshcat-gate-conn", daemon=True).start()

    def _read_head(self, client) -> bytes | None:
        client.settimeout(HEAD_TIMEOUT_S)
        data = b""
        while b"\r\n\r\n" not in data:
            if len(data) > MAX_HEAD_BYTES:
                return None
            chunk = client.recv(4096)
            if not chunk:
                return None
            data += chunk
        return data

    def decide(self, head: bytes) -> tuple[str, str]:
        """("pass" | "redirect" | "refuse", detail) for a request head: the rules of the gate."""
        try:
            text = head.split(b"\r\n\r\n", 1)[0].decode("latin-1")
            request, *lines = text.split("\r\n")
            method, target, _ = request.split(" ", 2)
        except ValueError:
            return "refuse", "not an HTTP request"
        headers = {}
        for line in lines:
            name, sep, value = line.partition(":")
            if sep:
                headers[name.strip().lower()] = value.strip()
        parts = urllib.parse.urlsplit(target)
        query = urllib.parse.parse_qs(parts.query)
        token_ok = any(hmac.compare_digest(t.encode(), self.token.encode()) for t in query.get("token", []))
        cookie_ok = False
        for item in headers.get("cookie", "").split(";"):
            name, _, value = item.strip().partition("=")
            if name == self.cookie and hmac.compare_digest(value.encode(), self.token.encode()):
                cookie_ok = True
        if "websocket" in headers.get("upgrade", "").lower():
            origin = headers.get("origin")
            if origin is not None:
                own = urllib.parse.urlsplit(origin)
                if own.scheme not in ("http", "https") or own.netloc.lower() != headers.get("host", "").lower():
                    return "refuse", f"a WebSocket from origin {origin!r}, not this page's"
            if not (token_ok or cookie_ok):
                return "refuse", "a WebSocket without the session's token"
            return "pass", ""
        if method not in ("GET", "HEAD"):
            return "refuse", f"method {method}"
        if token_ok and not cookie_ok:
            return "redirect", parts.path or "/"
        if cookie_ok or token_ok:
            return "pass", ""
        return "refuse", "no session token"

    def _handle(self, client) -> None:
        with client:
            try:
                head = self._read_head(client)
            except OSError:
                return
            if head is None:
                return
            verdict, detail = self.decide(head)
            if verdict == "refuse":
                self.refused += 1
                body = (f"403 Forbidden: {detail}. This Meshcat session is opened by the URL (with its token) "
                        "that scara-drake printed.\n").encode()
                client.sendall(b"HTTP/1.1 403 Forbidden\r\nContent-Type: text/plain; charset=utf-8\r\n"
                               b"Content-Length: " + str(len(body)).encode() + b"\r\nConnection: close\r\n\r\n"
                               + body)
                return
            if verdict == "redirect":
                cookie = f"{self.cookie}={self.token}; HttpOnly; SameSite=Strict; Path=/"
                client.sendall(f"HTTP/1.1 303 See Other\r\nLocation: {detail}\r\nSet-Cookie: {cookie}\r\n"
                               "Cache-Control: no-store\r\nContent-Length: 0\r\nConnection: close\r\n\r\n".encode())
                return
            self._pipe(client, head)

    def _pipe(self, client, head: bytes) -> None:
        try:
            upstream = socket.create_connection(self.backend, timeout=HEAD_TIMEOUT_S)
        except OSError:
            return
        with upstream:
            client.settimeout(None)
            upstream.settimeout(None)
            upstream.sendall(head)
            selector = selectors.DefaultSelector()
            selector.register(client, selectors.EVENT_READ, upstream)
            selector.register(upstream, selectors.EVENT_READ, client)
            try:
                while not self._closed.is_set():
                    for key, _ in selector.select(timeout=1.0):
                        data = key.fileobj.recv(65536)
                        if not data:
                            return
                        key.data.sendall(data)
            except OSError:
                return
            finally:
                selector.close()
