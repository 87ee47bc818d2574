"""The run's message bus: which endpoints, and how a tcp bus is secured (CURVE keys, or ``--bus-insecure``).

Policy (``runtime.bus_keys``, ``runtime.bus_insecure``):

- ``ipc`` bus: sockets in the run's private (0700) runtime directory, as always; the keys options are ignored.
- tcp bus on loopback (127.0.0.1, ::1, localhost): CURVE with fresh per-run keys unless told otherwise.
- tcp bus bound beyond loopback (0.0.0.0, a network address, a host name): refused (exit 2, before anything is
  written, bound or started) unless ``--bus-keys run`` / ``--bus-keys DIR`` or ``--bus-insecure`` is given.
- every CURVE bus admits the app and its local workers (one client pair made per run, held in memory and passed to
  the local workers in their ``WorkerSpec``) and the remote workers' pair (the bundle the app prints a copy command
  for); any other client is refused by the broker's authenticator and the refusal is logged.
- ``--bus-insecure``: today's plaintext tcp bus; the app says so on the console and in the log at start.
"""

from __future__ import annotations

import ipaddress
import logging
import socket
import sys
from pathlib import Path

from app.config import RunConfig
from app.lifecycle import BadInput
from ipc.bus_keys import BusKeyError, BusKeys, load_key_dir, require_curve, run_keys
from ipc.transport import Endpoints

log = logging.getLogger("online3r.app")

RUN_KEYS = "run"
"""``runtime.bus_keys`` value asking for fresh per-run keys explicitly."""


def is_loopback(host: str) -> bool:
    """True when ``host`` is a loopback interface (only this machine can reach a socket bound there)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name or a wildcard (*): treat as reachable from the network


def check_bus(cfg: RunConfig) -> None:
    """Refuse a tcp bus bound beyond loopback without keys or ``--bus-insecure`` (raises ``BadInput``, exit 2);
    also a CURVE bus on a ZeroMQ build without CURVE. Called before anything is written or bound."""
    rt = cfg.runtime
    if rt.bus != "tcp" or rt.single_process or rt.bus_insecure:
        return
    if not rt.bus_keys and not is_loopback(rt.bus_host):
        raise BadInput(
            f"a tcp bus on {rt.bus_host} is reachable from the network and needs keys: add --bus-keys run (new keys "
            f"for this run; the app prints the command that copies them to the remote worker) or --bus-keys DIR "
            f"(keys kept across runs, made in DIR when it does not exist; copy DIR/remote once), or --bus-insecure "
            f"on a trusted network (plaintext, anyone who reaches ports {rt.bus_port} and {rt.bus_port + 1} can read "
            f"and steer the run)")
    try:
        require_curve()
    except BusKeyError as exc:
        raise BadInput(str(exc)) from None


def open_bus(cfg: RunConfig, runtime_dir: Path) -> tuple[Endpoints, BusKeys | None]:
    """The run's endpoints and, for a CURVE bus, its keys (per-run keys go to ``runtime_dir``). Prints where the
    remote workers' keys are and how to copy them, or that the bus is insecure. Raises ``BadInput`` for unusable
    ``--bus-keys``."""
    rt = cfg.runtime
    if rt.bus != "tcp":
        return Endpoints.ipc(runtime_dir), None
    if rt.bus_insecure:
        eps = Endpoints.tcp(host=rt.bus_host, port=rt.bus_port, runtime_dir=runtime_dir)
        msg = (f"the tcp bus on {rt.bus_host}:{rt.bus_port}-{rt.bus_port + 1} is neither encrypted nor authenticated "
               "(--bus-insecure): whoever reaches it can read the run and send it messages")
        log.warning("%s", msg)
        print(f"online3r: {msg}", file=sys.stderr, flush=True)
        return eps, None
    try:
        if not rt.bus_keys or rt.bus_keys == RUN_KEYS:
            keys = run_keys(runtime_dir)
        else:
            keys, made = load_key_dir(Path(rt.bus_keys).expanduser())
            if made:
                log.info("made new bus keys in %s", rt.bus_keys)
                print(f"online3r: made new bus keys in {rt.bus_keys} (the remote workers' copy: "
                      f"{keys.bundle})", flush=True)
    except BusKeyError as exc:
        raise BadInput(str(exc)) from None
    eps = Endpoints.tcp(host=rt.bus_host, port=rt.bus_port, runtime_dir=runtime_dir, curve=keys.local)
    log.info("bus on %s and %s, CURVE (encrypted; only this run's keys admitted); remote workers' keys in %s",
             eps.bus_in, eps.bus_out, keys.bundle)
    print(f"online3r: the bus is encrypted; a remote worker needs its keys: copy them with  "
          f"{copy_command(keys.bundle)}", flush=True)
    return eps, keys


def copy_command(bundle: Path) -> str:
    """The command that copies the remote workers' key bundle from this machine to the current folder of another."""
    return f"scp -r {socket.gethostname()}:{bundle.resolve()} ./bus-keys"


def remote_command(role: str, endpoints: Endpoints, keys: BusKeys | None) -> str:
    """The ``python -m app.remote`` command a remote worker runs (with ``--keys`` on a CURVE bus)."""
    cmd = f"python -m app.remote --role {role} --connect {endpoints.bus_in.replace('0.0.0.0', '<this-host>')}"
    return cmd + (" --keys ./bus-keys" if keys is not None else "")


__all__ = ["RUN_KEYS", "check_bus", "copy_command", "is_loopback", "open_bus", "remote_command"]
