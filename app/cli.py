"""The ``serve`` subcommand: start the browser lab. Imports nothing heavy until it runs."""

from __future__ import annotations

import argparse
import contextlib
import ipaddress
import signal
import socket
import threading


def add_serve_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``khepera-lab serve [SCENARIO_OR_FILE] [--host H] [--port P] [--speed X] [--classroom]``."""
    parser = sub.add_parser(
        "serve",
        help="start the browser lab",
        description="Start the browser lab: a viser server with the simulation running at real time × speed. "
        "It listens on 127.0.0.1 (this computer only) unless --classroom or --host 0.0.0.0 opens it to the "
        "network, so that students can join from their laptops. Every browser shares one world. "
        "Ctrl-C stops it.",
    )
    parser.add_argument(
        "scenario",
        nargs="?",
        default="formation",
        metavar="SCENARIO_OR_FILE",
        help="a built-in scenario or a scenario file (default: formation)",
    )
    parser.add_argument("--host", default="127.0.0.1", help="interface to listen on (default: 127.0.0.1)")
    parser.add_argument(
        "--classroom",
        action="store_true",
        help="listen on every network interface (same as --host 0.0.0.0) so other computers can join",
    )
    parser.add_argument(
        "--port", type=int, default=8080, help="port to try first; the next free one is used if taken"
    )
    parser.add_argument(
        "--speed", type=float, default=1.0, help="simulated seconds per wall-clock second (default: 1)"
    )
    parser.add_argument("--paused", action="store_true", help="start paused")
    parser.set_defaults(handler=_serve)


def usable_addresses(candidates: list[str]) -> list[str]:
    """The candidates other computers could open: IPv4, not loopback, not link-local, each once."""
    usable: list[str] = []
    for text in candidates:
        try:
            address = ipaddress.ip_address(text)
        except ValueError:
            continue
        if address.version != 4 or address.is_loopback or address.is_link_local or address.is_unspecified:
            continue
        if text not in usable:
            usable.append(text)
    return usable


def lan_addresses() -> list[str]:
    """This machine's addresses that students can open, best effort and without sending any packet."""
    found: list[str] = []
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.connect(("192.0.2.1", 9))  # a documentation address: connect() on UDP sends nothing
            found.append(probe.getsockname()[0])
    except OSError:
        pass
    with contextlib.suppress(OSError):
        infos = socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)
        found.extend(str(info[4][0]) for info in infos)
    return usable_addresses(found)


def _serve(args: argparse.Namespace) -> int:
    from .server import Lab

    host = "0.0.0.0" if args.classroom else args.host
    if not args.speed > 0:
        raise ValueError(f"--speed must be positive, got {args.speed}")
    lab = Lab(args.scenario, host=host, port=args.port, speed=args.speed, paused=args.paused)
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        lab.start()
        print(f"khepera-lab: the lab is running at {lab.url}", flush=True)
        if host in ("0.0.0.0", "::", ""):
            for address in lan_addresses():
                print(f"khepera-lab: students can open http://{address}:{lab.port}/", flush=True)
        elif host not in ("127.0.0.1", "localhost", "::1"):
            print(f"khepera-lab: listening on {host}", flush=True)
        print("khepera-lab: press Ctrl-C to stop", flush=True)
        while not stop.wait(0.5):
            if lab.error is not None:
                raise RuntimeError(f"the simulation thread failed: {lab.error}")
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        lab.stop()
        print("khepera-lab: stopped", flush=True)
    return 0
