"""CURVE keys of the tcp message bus: the app's server key pair, the client key pairs, and their files.

Every tcp socket of the bus uses ZeroMQ's CURVE security (encryption, and authentication of both ends): the app's
broker is the CURVE server; each bus client (the app's own, its local workers, remote workers) holds the server's
public key and a client key pair whose public key the broker's authenticator knows. An unknown client is refused
before it can read or send a message.

Key files are ZeroMQ certificates (``zmq.auth``: ``NAME.key`` holds a public key, ``NAME.key_secret`` both). A
*client bundle* is a directory with what one remote worker needs (``server.key``, ``client.key``,
``client.key_secret``); ``python -m app.remote --keys BUNDLE`` reads it. A *key directory* (``--bus-keys DIR``, kept
across runs) holds the server pair (``server.key``, ``server.key_secret``) and the bundle for remote workers
(``remote/``). Every directory made here is private (0700) and every secret file 0600.
"""

from __future__ import annotations

import datetime
import os
import stat
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth

SERVER = "server"
"""File stem of the server certificate."""
CLIENT = "client"
"""File stem of the client certificate in a bundle."""
REMOTE_BUNDLE = "remote"
"""Sub-directory of a key directory holding the remote workers' bundle."""
RUN_BUNDLE = "bus-keys"
"""Sub-directory of a run's private runtime directory holding the remote workers' bundle of per-run keys."""


class BusKeyError(ValueError):
    """Bus key files are missing or unreadable, or this ZeroMQ has no CURVE support."""


@dataclass(frozen=True)
class ClientKeys:
    """What one bus client needs to connect to a CURVE bus (Z85 text keys, 40 bytes each). Picklable."""

    server_public: bytes
    """The broker's public key."""
    public: bytes
    """This client's public key (known to the broker's authenticator)."""
    secret: bytes
    """This client's secret key."""

    def __repr__(self) -> str:  # never print a secret into a log
        return f"ClientKeys(public={self.public.decode()})"


@dataclass(frozen=True)
class ServerKeys:
    """The broker's key pair and the client public keys it accepts."""

    public: bytes
    """The broker's public key."""
    secret: bytes
    """The broker's secret key."""
    allowed: tuple[bytes, ...]
    """Public keys of the clients allowed on the bus (Z85)."""

    def __repr__(self) -> str:
        return f"ServerKeys(public={self.public.decode()}, allowed={len(self.allowed)})"


@dataclass(frozen=True)
class BusKeys:
    """The keys of one run: the broker's, the app and its local workers' client pair, and the remote bundle."""

    server: ServerKeys
    """The broker's pair and the allowed clients (local and remote)."""
    local: ClientKeys
    """The client pair of the app and its local workers (held in memory only, never written)."""
    bundle: Path
    """The directory a remote worker copies (``server.key``, ``client.key``, ``client.key_secret``)."""


def require_curve() -> None:
    """Raise :class:`BusKeyError` when this ZeroMQ build cannot do CURVE (libzmq without libsodium)."""
    if not zmq.has("curve"):
        raise BusKeyError("this ZeroMQ build has no CURVE security (zmq.has('curve') is False); install a pyzmq "
                          "wheel (they bundle it), or run the tcp bus with --bus-insecure on a trusted network")


def _private_dir(path: Path) -> Path:
    path.mkdir(mode=stat.S_IRWXU, parents=True, exist_ok=True)
    os.chmod(path, stat.S_IRWXU)
    return path


def _write_cert(path: Path, public: bytes, secret: bytes | None = None) -> None:
    """A ZeroMQ certificate file (the ``zmq.auth`` format, which :func:`zmq.auth.load_certificate` reads)."""
    kind = "Secret" if secret is not None else "Public"
    lines = [f"#   ****  Generated on {datetime.datetime.now():%Y-%m-%d %H:%M:%S} by Online3R  ****",
             f"#   ZeroMQ CURVE {kind} Certificate", "", "metadata", "curve",
             f'    public-key = "{public.decode()}"']
    if secret is not None:
        lines.append(f'    secret-key = "{secret.decode()}"')
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, stat.S_IRUSR | stat.S_IWUSR)
    with os.fdopen(fd, "w") as f:
        f.write("\n".join(lines) + "\n")
    os.chmod(path, stat.S_IRUSR | stat.S_IWUSR if secret is not None else 0o644)


def _read_cert(path: Path, *, secret: bool, what: str) -> tuple[bytes, bytes | None]:
    try:
        public, sec = zmq.auth.load_certificate(path)
    except (OSError, ValueError) as exc:
        raise BusKeyError(f"{what}: cannot read {path}: {exc}") from None
    if len(public) != 40 or (secret and (sec is None or len(sec) != 40)):
        raise BusKeyError(f"{what}: {path} does not hold a CURVE {'key pair' if secret else 'public key'}")
    return public, sec


def write_bundle(directory: Path, *, server_public: bytes, client: tuple[bytes, bytes]) -> Path:
    """Write a client bundle (the server's public key and one client pair) into ``directory`` (made 0700)."""
    d = _private_dir(Path(directory))
    _write_cert(d / f"{SERVER}.key", server_public)
    _write_cert(d / f"{CLIENT}.key", client[0])
    _write_cert(d / f"{CLIENT}.key_secret", client[0], client[1])
    return d


def load_client_keys(directory: str | Path) -> ClientKeys:
    """The client keys of a bundle (``python -m app.remote --keys DIR``); :class:`BusKeyError` if incomplete."""
    d = Path(directory)
    what = f"bus keys {d}"
    if not d.is_dir():
        raise BusKeyError(f"{what}: no such directory (copy the bundle the app printed, e.g. with scp -r)")
    server_public, _ = _read_cert(d / f"{SERVER}.key", secret=False, what=what)
    public, secret = _read_cert(d / f"{CLIENT}.key_secret", secret=True, what=what)
    assert secret is not None
    return ClientKeys(server_public=server_public, public=public, secret=secret)


def make_key_dir(directory: str | Path) -> Path:
    """Create a key directory: a server pair and a remote bundle with a fresh client pair. Returns it."""
    require_curve()
    d = _private_dir(Path(directory))
    server_public, server_secret = zmq.curve_keypair()
    _write_cert(d / f"{SERVER}.key", server_public)
    _write_cert(d / f"{SERVER}.key_secret", server_public, server_secret)
    write_bundle(d / REMOTE_BUNDLE, server_public=server_public, client=zmq.curve_keypair())
    return d


def _with_local(server_public: bytes, server_secret: bytes, remote: ClientKeys, bundle: Path) -> BusKeys:
    local_public, local_secret = zmq.curve_keypair()
    local = ClientKeys(server_public=server_public, public=local_public, secret=local_secret)
    server = ServerKeys(public=server_public, secret=server_secret, allowed=(local_public, remote.public))
    return BusKeys(server=server, local=local, bundle=bundle)


def run_keys(runtime_dir: str | Path) -> BusKeys:
    """Fresh keys for one run: the server pair and the local pair in memory, the remote bundle written to
    ``runtime_dir/bus-keys`` (the run's private directory, removed at the end of the run)."""
    require_curve()
    server_public, server_secret = zmq.curve_keypair()
    bundle = write_bundle(Path(runtime_dir) / RUN_BUNDLE, server_public=server_public, client=zmq.curve_keypair())
    return _with_local(server_public, server_secret, load_client_keys(bundle), bundle)


def load_key_dir(directory: str | Path) -> tuple[BusKeys, bool]:
    """The keys of a key directory, made first when ``directory`` does not exist; returns (keys, made now).

    An existing directory must hold ``server.key_secret`` and the bundle ``remote/`` whose ``server.key`` is the
    server's (:class:`BusKeyError` otherwise, saying what to do). The app's local client pair is made per run.
    """
    require_curve()
    d = Path(directory)
    made = not d.exists()
    if made:
        make_key_dir(d)
    what = f"--bus-keys {d}"
    if not (d / f"{SERVER}.key_secret").is_file():
        raise BusKeyError(f"{what} has no {SERVER}.key_secret; give a directory this app made (a path that does "
                          "not exist yet gets fresh keys), or drop --bus-keys for keys made per run")
    if d.stat().st_mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise BusKeyError(f"{what} is readable by other users; make it private: chmod 700 {d}")
    server_public, server_secret = _read_cert(d / f"{SERVER}.key_secret", secret=True, what=what)
    assert server_secret is not None
    remote = load_client_keys(d / REMOTE_BUNDLE)
    if remote.server_public != server_public:
        raise BusKeyError(f"{what}: {REMOTE_BUNDLE}/{SERVER}.key is not this directory's server key; remove {d} to "
                          "make new keys")
    return _with_local(server_public, server_secret, remote, d / REMOTE_BUNDLE), made


__all__ = ["CLIENT", "REMOTE_BUNDLE", "RUN_BUNDLE", "SERVER", "BusKeyError", "BusKeys", "ClientKeys", "ServerKeys",
           "load_client_keys", "load_key_dir", "make_key_dir", "require_curve", "run_keys", "write_bundle"]
