"""``python -m app.remote --role tuner --connect tcp://HOST:PORT --keys DIR``: join a running ``online3r-app`` from
another machine as its tuner or viewer.

The app must run with ``--bus tcp --bus-host 0.0.0.0 --bus-keys run --remote tuner`` (or ``viewer``); it prints the
command that copies the bus keys (``scp -r HOST:PATH ./bus-keys``) and this command with its address. ``--keys DIR``
is that copy (``server.key``, ``client.key``, ``client.key_secret``): the bus is CURVE-encrypted and the app refuses
clients without the run's keys. Without ``--keys`` the worker connects in plaintext, which only an app started with
``--bus-insecure`` accepts. The remote worker learns the run config from the app's Hello, has no shared memory
(keyframe data comes in the ``KeyframeAdded`` messages) and is otherwise the same worker the app would have started.
Exit codes: 0 ok, 1 internal error, 2 bad input (bad address, missing keys, no app answering or refused).
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

from app.config import ConfigError, config_from_dict
from app.lifecycle import EXIT_BAD_INPUT, load_role, setup_logging
from ipc import fake_cuda
from ipc.bus_keys import BusKeyError, ClientKeys, load_client_keys
from ipc.schema import Hello
from ipc.transport import BusClient, Endpoints, TransportError
from ipc.worker_link import WorkerLink, WorkerSpec
from model.run_config import DeviceError, resolve_device


def endpoints_from(connect: str, *, curve: ClientKeys | None = None) -> Endpoints:
    """Bus endpoints of an app whose bus_in is ``tcp://HOST:PORT`` (bus_out is PORT + 1; no frame pipe), CURVE with
    ``curve`` (None: plaintext)."""
    if not connect.startswith("tcp://") or ":" not in connect[6:]:
        raise TransportError(f"--connect must be tcp://HOST:PORT, got {connect!r}")
    host, port_s = connect[6:].rsplit(":", 1)
    try:
        port = int(port_s)
    except ValueError:
        raise TransportError(f"--connect port {port_s!r} is not a number") from None
    return Endpoints(f"tcp://{host}:{port}", f"tcp://{host}:{port + 1}", "", curve)


def wait_for_hello(eps: Endpoints, *, timeout_s: float) -> Hello | None:
    """The first Hello of a run that asks for remote workers (carries the config), or None after the timeout."""
    bus = BusClient(eps, subscribe=[Hello])
    try:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = bus.recv(0.2)
            if isinstance(msg, Hello) and msg.config:
                return msg
        return None
    finally:
        bus.close()


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    p = argparse.ArgumentParser(prog="python -m app.remote", description=__doc__.split("\n\n")[0])
    p.add_argument("--role", required=True, choices=("tuner", "viewer"), help="which worker to run")
    p.add_argument("--connect", required=True, help="the app's bus address tcp://HOST:PORT")
    p.add_argument("--keys", metavar="DIR", default=None,
                   help="the bus keys the app printed a copy command for (omit only for an app with --bus-insecure)")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for the app (default 120)")
    args = p.parse_args(argv)
    setup_logging(None, level="INFO")
    fake_cuda.install_from_env()  # test-only (ipc/fake_cuda.py): ONLINE3R_FAKE_CUDA=1
    try:
        curve = None if args.keys is None else load_client_keys(args.keys)
        eps = endpoints_from(args.connect, curve=curve)
        hello = wait_for_hello(eps, timeout_s=args.timeout)
    except (TransportError, BusKeyError) as exc:
        print(f"online3r remote: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if hello is None:
        print(f"online3r remote: error: no online3r-app waiting for remote workers at {args.connect} within "
              f"{args.timeout:.0f} s" + (" (an app with an encrypted bus refuses clients without its keys: pass the "
                                          "copy it printed with --keys DIR)" if args.keys is None else
                                          " (or it refused these keys: copy the ones of its current run)"),
              file=sys.stderr)
        return EXIT_BAD_INPUT
    try:
        cfg = config_from_dict(hello.config)
    except ConfigError as exc:
        print(f"online3r remote: error: the app's run config does not fit this installation: {exc}",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    module = load_role(args.role, cfg.runtime.worker_modules)
    if module is None:
        print(f"online3r remote: error: the {args.role} is not installed here", file=sys.stderr)
        return EXIT_BAD_INPUT
    rt = cfg.runtime
    spec = WorkerSpec(role=args.role, run_id=hello.run_id, endpoints=eps, keyframe_dir=None, config=cfg,
                      heartbeat_s=rt.heartbeat_s, handshake_timeout_s=rt.startup_timeout_s, log_level=cfg.log_level)
    if args.role == "tuner":  # the app sends the device as asked (``auto`` too): it is resolved on this machine
        try:
            device = resolve_device(cfg.model.device)
        except DeviceError as exc:
            msg = f"remote {args.role} on {platform.node()}: {exc}"
            print(f"online3r remote: error: {msg}", file=sys.stderr)
            link = WorkerLink(spec)  # the app stops the run with the same line (exit 2)
            link.error(msg, bad_input=True)
            link.finish(summary={})
            return EXIT_BAD_INPUT
        print(f"online3r remote: the {args.role} runs on {device} (model.device {cfg.model.device})", flush=True)
    return int(module.run_worker(spec) or 0)


if __name__ == "__main__":
    sys.exit(main())
