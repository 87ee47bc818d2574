"""ZeroMQ transport: endpoints, the message bus (an XSUB/XPUB broker), bus clients and the bounded frame pipe.

Endpoints are ``ipc://`` sockets in a private (mode 0700) runtime directory by default
(:func:`make_runtime_dir`). ``tcp://`` endpoints (:meth:`Endpoints.tcp`) let a tuner or viewer run on another machine:
start the app with ``--bus tcp --bus-host 0.0.0.0`` (binds all interfaces; the default host is 127.0.0.1) and point
the remote worker's ``bus_in`` / ``bus_out`` at ``tcp://<app-host>:<port>`` and ``tcp://<app-host>:<port + 1>``.
The frame pipe stays local (ingestion and tracker run beside the GPU).

A tcp bus is secured with ZeroMQ CURVE (``ipc.bus_keys``): the broker is the CURVE server (its key pair in
``Broker(server_keys=...)``) and an authenticator in the app accepts only the known client public keys; every client
connects with the client keys its ``Endpoints.curve`` carries. A refused client (unknown key, no CURVE, not ZeroMQ
at all) is logged by the broker and never reaches the bus. ``Endpoints.curve = None`` on tcp is the plaintext bus of
``--bus-insecure``. A bus message that does not decode (``ipc.schema.decode``) is logged and skipped by the
receiving client, never raised.

The broker (:class:`Broker`) runs in the app process: publishers connect their PUB socket to ``bus_in`` (the
broker's XSUB), subscribers connect their SUB socket to ``bus_out`` (the broker's XPUB). High-water marks on the bus
are 0 (unbounded) so that no message is silently dropped; the only bounded queue is the frame pipe, where the
tracker's PULL socket binds and ingestion's PUSH socket connects with a high-water mark of ``queue_size``.
Bulk arrays travel as separate frames with ``copy=False`` (see ``ipc.schema``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import stat
import tempfile
import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth.thread
from zmq.utils.monitor import recv_monitor_message

from ipc.bus_keys import ClientKeys, ServerKeys
from ipc.schema import Message, SchemaError, decode, encode, topic_of

log = logging.getLogger("online3r.bus")


class TransportError(RuntimeError):
    """A socket could not be bound or connected (port in use, bad endpoint, unwritable runtime directory)."""


def make_runtime_dir(base: str | Path | None = None, *, prefix: str = "online3r-") -> Path:
    """Create a fresh private (0700) directory for ipc sockets and shared memory files and return it.

    ``base`` defaults to ``$XDG_RUNTIME_DIR`` when set and writable, else the system temporary directory. The path
    is kept short because ``ipc://`` socket paths are limited to ~100 characters.
    """
    if base is None:
        xdg = os.environ.get("XDG_RUNTIME_DIR")
        base = xdg if xdg and os.access(xdg, os.W_OK) else tempfile.gettempdir()
    try:
        path = Path(tempfile.mkdtemp(prefix=prefix, dir=str(base)))
    except OSError as exc:
        raise TransportError(f"cannot create a runtime directory under {base}: {exc}") from exc
    os.chmod(path, stat.S_IRWXU)
    return path


@dataclass(frozen=True)
class Endpoints:
    """The three ZeroMQ endpoints of a run. Picklable; passed to every worker."""

    bus_in: str
    """Where publishers connect (the broker's XSUB binds here)."""
    bus_out: str
    """Where subscribers connect (the broker's XPUB binds here)."""
    frames: str
    """The frame pipe (the tracker's PULL binds here, ingestion's PUSH connects)."""
    curve: ClientKeys | None = None
    """CURVE client keys for the tcp bus (None: plaintext; ``ipc://`` endpoints ignore it)."""

    @classmethod
    def ipc(cls, runtime_dir: str | Path) -> Endpoints:
        """``ipc://`` endpoints inside ``runtime_dir`` (which should be private, see :func:`make_runtime_dir`)."""
        d = Path(runtime_dir)
        eps = cls(f"ipc://{d / 'bus_in'}", f"ipc://{d / 'bus_out'}", f"ipc://{d / 'frames'}")
        if len(eps.bus_out) > 100:
            raise TransportError(f"runtime directory path {d} is too long for ipc:// sockets; use a shorter one")
        return eps

    @classmethod
    def tcp(cls, *, host: str = "127.0.0.1", port: int, runtime_dir: str | Path,
            curve: ClientKeys | None = None) -> Endpoints:
        """Bus on ``tcp://host:port`` (in) and ``tcp://host:port+1`` (out), CURVE with ``curve`` (None:
        plaintext); the frame pipe stays ``ipc://``."""
        if not 0 < port < 65535:
            raise TransportError(f"bus port {port} is out of range; use 1..65534")
        local = cls.ipc(runtime_dir)
        return cls(f"tcp://{host}:{port}", f"tcp://{host}:{port + 1}", local.frames, curve)

    def for_connect(self) -> Endpoints:
        """The endpoints a client connects to (a bind on 0.0.0.0 / * is reached through 127.0.0.1 locally)."""
        def fix(ep: str) -> str:
            return ep.replace("tcp://0.0.0.0:", "tcp://127.0.0.1:").replace("tcp://*:", "tcp://127.0.0.1:")
        return Endpoints(fix(self.bus_in), fix(self.bus_out), fix(self.frames), self.curve)

    @property
    def is_tcp(self) -> bool:
        """The bus runs over tcp (so CURVE applies)."""
        return self.bus_in.startswith("tcp://")


def _curve_client(sock: zmq.Socket, keys: ClientKeys) -> None:
    sock.curve_serverkey = keys.server_public
    sock.curve_publickey = keys.public
    sock.curve_secretkey = keys.secret


def _bind(sock: zmq.Socket, endpoint: str) -> None:
    try:
        sock.bind(endpoint)
    except zmq.ZMQError as exc:
        if exc.errno == zmq.EADDRINUSE:
            raise TransportError(f"{endpoint} is already in use; pick another port (--bus-port) or stop the other "
                                 "program") from exc
        raise TransportError(f"cannot bind {endpoint}: {exc}") from exc


def _connect(sock: zmq.Socket, endpoint: str) -> None:
    try:
        sock.connect(endpoint)
    except zmq.ZMQError as exc:
        raise TransportError(f"cannot connect to {endpoint}: {exc}") from exc


_REFUSALS = {
    zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL: "the handshake failed",
    zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL: "it does not speak CURVE ZeroMQ (no bus keys, or not a ZeroMQ client)",
    zmq.EVENT_HANDSHAKE_FAILED_AUTH: "its key is not one of this run's (wrong bus keys)",
}
"""Handshake failures of the broker's CURVE sockets, as logged (the socket monitor's events)."""

ZAP_DOMAIN = "online3r-bus"
"""The ZAP domain of the broker's CURVE sockets (the authenticator's callback is registered for it)."""


class _KeyCheck:
    """The authenticator's CURVE callback: only the run's client keys; the first refusal of each key is logged."""

    def __init__(self, allowed: Iterable[bytes]) -> None:
        self.allowed = frozenset(allowed)
        self.refused: dict[bytes, int] = {}

    def callback(self, domain: str, key: bytes) -> bool:
        if key in self.allowed:
            return True
        n = self.refused[key] = self.refused.get(key, 0) + 1
        (log.warning if n == 1 else log.debug)("bus: refused a client with an unknown CURVE key %s (not this run's "
                                               "bus keys)", key.decode(errors="replace"))
        return False


class Broker:
    """The bus: an XSUB (``bus_in``) / XPUB (``bus_out``) proxy running in a background thread of the app.

    With ``server_keys`` (a tcp bus) both sockets are CURVE servers: the broker gets its own ZeroMQ context with a
    ``zmq.auth`` authenticator that accepts only ``server_keys.allowed``, and a monitor thread logs every refused
    connection (the first of each kind as a warning; the count at :meth:`close`). Binding happens in the
    constructor, so a port in use raises :class:`TransportError` right away.
    """

    def __init__(self, endpoints: Endpoints, *, server_keys: ServerKeys | None = None,
                 context: zmq.Context | None = None) -> None:
        self._own_ctx = server_keys is not None and context is None
        self._ctx = zmq.Context() if self._own_ctx else (context or zmq.Context.instance())
        self._auth = None
        self._check: _KeyCheck | None = None
        self.refused: dict[str, int] = {}
        """Refused connections so far, by reason (see ``_REFUSALS``)."""
        if server_keys is not None:
            self._check = _KeyCheck(server_keys.allowed)
            self._auth = zmq.auth.thread.ThreadAuthenticator(self._ctx, log=logging.getLogger("online3r.bus.zap"))
            self._auth.start()
            self._auth.configure_curve_callback(domain=ZAP_DOMAIN, credentials_provider=self._check)
        self._xsub = self._ctx.socket(zmq.XSUB)
        self._xpub = self._ctx.socket(zmq.XPUB)
        monitors = []
        for s in (self._xsub, self._xpub):
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.SNDHWM, 0)
            s.setsockopt(zmq.RCVHWM, 0)
            if server_keys is not None:
                s.curve_server = True
                s.curve_publickey = server_keys.public
                s.curve_secretkey = server_keys.secret
                s.zap_domain = ZAP_DOMAIN.encode()
                monitors.append(s.get_monitor_socket(sum(_REFUSALS)))
        try:
            _bind(self._xsub, endpoints.bus_in)
            _bind(self._xpub, endpoints.bus_out)
        except TransportError:
            for m in monitors:
                m.close(linger=0)
            self._xsub.close()
            self._xpub.close()
            self._stop_auth()
            raise
        self._ctrl_addr = f"inproc://broker-ctrl-{id(self)}"
        self._ctrl = self._ctx.socket(zmq.PAIR)
        self._ctrl.bind(self._ctrl_addr)
        self._watching = threading.Event()
        self._monitor_thread = None
        if monitors:
            self._watching.set()
            self._monitor_thread = threading.Thread(target=self._watch, args=(monitors,),
                                                    name="online3r-bus-monitor", daemon=True)
            self._monitor_thread.start()
        self._thread = threading.Thread(target=self._run, name="online3r-broker", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        peer = self._ctx.socket(zmq.PAIR)
        peer.connect(self._ctrl_addr)
        try:
            zmq.proxy_steerable(self._xsub, self._xpub, None, peer)
        except zmq.ZMQError:
            pass
        finally:
            peer.close(linger=0)
            self._xsub.close(linger=0)
            self._xpub.close(linger=0)

    def _watch(self, monitors: list[zmq.Socket]) -> None:
        poller = zmq.Poller()
        for m in monitors:
            poller.register(m, zmq.POLLIN)
        try:
            while self._watching.is_set():
                for m, _ in poller.poll(100):
                    try:
                        ev = recv_monitor_message(m, zmq.NOBLOCK)
                    except (zmq.Again, zmq.ZMQError, ValueError):
                        continue
                    why = _REFUSALS.get(ev["event"])
                    if why is None:
                        continue
                    n = self.refused[why] = self.refused.get(why, 0) + 1
                    endpoint = ev["endpoint"].decode(errors="replace") if isinstance(ev["endpoint"], bytes) \
                        else str(ev["endpoint"])
                    (log.warning if n == 1 else log.debug)(
                        "bus: refused a connection on %s: %s (code %s); further ones are counted", endpoint, why,
                        ev["value"])
        finally:
            for m in monitors:
                m.close(linger=0)

    def _stop_auth(self) -> None:
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._own_ctx:
            self._ctx.term()
            self._own_ctx = False

    def close(self) -> None:
        """Stop the proxy thread and close its sockets (idempotent); logs how many connections were refused."""
        if self._thread.is_alive():
            self._ctrl.send(b"TERMINATE")
            self._thread.join(timeout=5.0)
        self._ctrl.close(linger=0)
        if self._monitor_thread is not None:
            self._watching.clear()
            self._monitor_thread.join(timeout=5.0)
            self._monitor_thread = None
            if self.refused:
                log.warning("bus: refused %d connection attempt(s) in this run: %s", sum(self.refused.values()),
                            "; ".join(f"{n} x {why}" for why, n in self.refused.items()))
        self._stop_auth()


class BusClient:
    """A process's connection to the bus: a PUB socket on ``bus_in`` and a SUB socket on ``bus_out``.

    ``subscribe`` lists the message classes to receive (None = every message). Not thread-safe: one per thread.
    """

    def __init__(self, endpoints: Endpoints, *, subscribe: Iterable[type[Message]] | None = None,
                 context: zmq.Context | None = None) -> None:
        self._ctx = context or zmq.Context.instance()
        eps = endpoints.for_connect()
        self._pub = self._ctx.socket(zmq.PUB)
        self._pub.setsockopt(zmq.LINGER, 2000)
        self._pub.setsockopt(zmq.SNDHWM, 0)
        self._sub = self._ctx.socket(zmq.SUB)
        self._sub.setsockopt(zmq.LINGER, 0)
        self._sub.setsockopt(zmq.RCVHWM, 0)
        if eps.is_tcp and eps.curve is not None:
            _curve_client(self._pub, eps.curve)
            _curve_client(self._sub, eps.curve)
        self.skipped = 0
        """Messages received that did not decode (logged and skipped)."""
        _connect(self._pub, eps.bus_in)
        _connect(self._sub, eps.bus_out)
        topics = [b""] if subscribe is None else [topic_of(c) for c in subscribe]
        for t in topics:
            self._sub.setsockopt(zmq.SUBSCRIBE, t)
        self._poller = zmq.Poller()
        self._poller.register(self._sub, zmq.POLLIN)

    def publish(self, msg: Message) -> None:
        """Send ``msg`` on the bus (arrays zero-copy; never blocks, the bus is unbounded)."""
        self._pub.send_multipart(encode(msg), copy=False)

    def recv(self, timeout_s: float | None = 0.0) -> Message | None:
        """Next message, waiting up to ``timeout_s`` seconds (None = forever); None on timeout.

        A message that does not decode (wrong schema version, unknown type, fields or arrays that do not fit the
        schema, not a message at all) is logged and skipped: a bad peer never stops the receiving process."""
        deadline = None if timeout_s is None else time.monotonic() + max(0.0, timeout_s)
        while True:
            timeout_ms = None if deadline is None else max(0, int((deadline - time.monotonic()) * 1000))
            if not self._poller.poll(timeout_ms):
                return None
            frames = self._sub.recv_multipart(copy=False)
            try:
                return decode(frames)
            except SchemaError as exc:
                self.skipped += 1
                (log.warning if self.skipped <= 3 else log.debug)("bus: skipped a message that does not decode "
                                                                  "(%s)", exc)

    def drain(self, *, limit: int = 10000) -> list[Message]:
        """Every message already waiting (up to ``limit``), without blocking."""
        out: list[Message] = []
        while len(out) < limit:
            msg = self.recv(0.0)
            if msg is None:
                break
            out.append(msg)
        return out

    def close(self) -> None:
        """Close both sockets (pending publishes are flushed for up to 2 s)."""
        self._sub.close(linger=0)
        self._pub.close()


class FrameSender:
    """Ingestion's end of the frame pipe: PUSH, connected, high-water mark ``queue_size``."""

    def __init__(self, endpoint: str, *, queue_size: int = 8, context: zmq.Context | None = None) -> None:
        if queue_size < 1:
            raise TransportError(f"queue_size must be >= 1, got {queue_size}")
        self._ctx = context or zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.PUSH)
        self._sock.setsockopt(zmq.SNDHWM, queue_size)
        self._sock.setsockopt(zmq.LINGER, 5000)
        _connect(self._sock, endpoint)

    def send(self, msg: Message, *, block: bool = True, timeout_s: float | None = None) -> bool:
        """Queue ``msg`` for the tracker. ``block=False``: return False at once when the queue is full (live
        mode drops the frame). ``block=True`` waits up to ``timeout_s`` (None = forever) and returns False on timeout.
        """
        frames = encode(msg)
        if not block:
            try:
                self._sock.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
                return True
            except zmq.Again:
                return False
        if timeout_s is not None and not self._sock.poll(int(timeout_s * 1000), zmq.POLLOUT):
            return False
        self._sock.send_multipart(frames, copy=False)
        return True

    def poll_writable(self, timeout_s: float) -> bool:
        """True when a message can be queued within ``timeout_s`` seconds."""
        return bool(self._sock.poll(int(timeout_s * 1000), zmq.POLLOUT))

    def close(self, *, linger_s: float = 5.0) -> None:
        """Close, waiting up to ``linger_s`` for queued frames to be delivered."""
        self._sock.close(linger=int(linger_s * 1000))


class FrameReceiver:
    """The tracker's end of the frame pipe: PULL, bound, high-water mark ``queue_size``."""

    def __init__(self, endpoint: str, *, queue_size: int = 8, context: zmq.Context | None = None) -> None:
        self._ctx = context or zmq.Context.instance()
        self._sock = self._ctx.socket(zmq.PULL)
        self._sock.setsockopt(zmq.RCVHWM, queue_size)
        self._sock.setsockopt(zmq.LINGER, 0)
        if endpoint.startswith("ipc://"):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(endpoint[len("ipc://"):])
        _bind(self._sock, endpoint)

    def recv(self, timeout_s: float | None = 0.0) -> Message | None:
        """Next frame-pipe message (FrameMsg or EndOfStream), waiting up to ``timeout_s``; None on timeout."""
        timeout_ms = -1 if timeout_s is None else max(0, int(timeout_s * 1000))
        if not self._sock.poll(timeout_ms, zmq.POLLIN):
            return None
        return decode(self._sock.recv_multipart(copy=False))

    def close(self) -> None:
        """Close the socket."""
        self._sock.close(linger=0)


def wait_for(bus: BusClient, types: Sequence[type[Message]], *, timeout_s: float,
             predicate=None) -> Message | None:
    """Receive until a message of one of ``types`` (and satisfying ``predicate``) arrives; None after timeout.

    Other messages received meanwhile are discarded; use it only where that is intended (tests, handshakes).
    """
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            return None
        msg = bus.recv(left)
        if msg is not None and isinstance(msg, tuple(types)) and (predicate is None or predicate(msg)):
            return msg
