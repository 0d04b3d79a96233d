"""The ``serve`` subcommand: start the browser lab. Imports nothing heavy until it runs."""

from __future__ import annotations

import argparse
import contextlib
import errno
import ipaddress
import os
import signal
import socket
import sys
import threading

from khepera_lab.model.validation import InputError, cli_float, cli_int, cli_path, shown


def add_serve_parser(sub: argparse._SubParsersAction) -> None:
    """Register ``khepera-lab serve [SCENARIO_OR_FILE] [--host H] [--port P] [--speed X] [--classroom]``."""
    parser = sub.add_parser(
        "serve",
        help="start the browser lab",
        description="Start the browser lab: a viser server with the simulation running at real time × speed. "
        "It listens on 127.0.0.1 (this computer only) unless --classroom or --host opens it to the network. "
        "Without --classroom every browser shares one world and may change it. With --classroom the lab "
        "prints two addresses: the students' (they watch the teacher's world and can open a sandbox of "
        "their own) and the teacher's (with a secret token: only it changes the shared world). "
        "The run starts when the first browser connects. Ctrl-C stops it.",
    )
    parser.add_argument(
        "scenario",
        nargs="?",
        default="formation",
        metavar="SCENARIO_OR_FILE",
        help="a built-in scenario or a scenario file (default: formation)",
    )
    parser.add_argument(
        "--host",
        type=listen_address,
        help="interface to listen on (default: 127.0.0.1; every interface, 0.0.0.0, with --classroom)",
    )
    parser.add_argument(
        "--classroom",
        action="store_true",
        help="teacher and students, listening on every network interface (unless --host says otherwise)",
    )
    parser.add_argument(
        "--teacher-token",
        type=teacher_token,
        help="the teacher's secret in the teacher's address (default: a random one, printed at start)",
    )
    parser.add_argument(
        "--max-sandboxes",
        type=cli_int("--max-sandboxes", 0, 200),
        default=40,
        help="the most student sandboxes open at once (default: 40)",
    )
    parser.add_argument(
        "--sandboxes-per-address",
        type=cli_int("--sandboxes-per-address", 1, 200),
        default=1,
        help="the most sandboxes open at once from one computer (network address; default: 1)",
    )
    parser.add_argument(
        "--scenario-file",
        action="append",
        default=[],
        metavar="FILE",
        help="another scenario file the Scenario menu offers (may be repeated); the lab reads no other",
    )
    parser.add_argument(
        "--port",
        type=cli_int("--port", 1, 65535),
        default=8080,
        help="port to try first; the next free one is used if taken (and serve says so)",
    )
    parser.add_argument(
        "--speed",
        type=cli_float("--speed", 0.0, 10.0, low_open=True),
        default=1.0,
        help="simulated seconds per wall-clock second, up to 10 (default: 1)",
    )
    parser.add_argument("--paused", action="store_true", help="start paused")
    parser.add_argument(
        "--training-workers",
        type=cli_int("--training-workers", 1, 16),
        default=1,
        help="live trainings (the Training panel) at once, each in its own process on a core of its own "
        "(default: 1; a later Start waits)",
    )
    parser.add_argument(
        "--world-workers",
        type=cli_int("--world-workers", 0, 64),
        default=os.cpu_count() or 1,
        help="worker processes that step the worlds (the class world and the sandboxes), so that stepping "
        "does not share a core with the drawing; 0 steps them in the lab's own process (default: one per "
        f"core, {os.cpu_count() or 1} here)",
    )
    parser.add_argument(
        "--training-dir",
        type=cli_path("--training-dir"),
        help="where live trainings write their folders (default: a temporary folder, removed on exit)",
    )
    parser.set_defaults(handler=_serve)


def teacher_token(text: str) -> str:
    """A teacher token: 8-64 URL-safe characters."""
    if not 8 <= len(text) <= 64 or not all(c.isalnum() or c in "-_" for c in text):
        raise argparse.ArgumentTypeError("must be 8-64 letters, digits, '-' or '_'")
    return text


def listen_address(text: str) -> str:
    """An IP address (or ``localhost``) to listen on; names are not looked up (no DNS wait)."""
    if text == "localhost":
        return "127.0.0.1"
    try:
        return str(ipaddress.ip_address(text))
    except ValueError:
        message = f"must be an IP address such as 127.0.0.1, got {shown(text)}"
        raise argparse.ArgumentTypeError(message) from None


def port_state(host: str, port: int) -> str:
    """``free`` or ``busy``; raises InputError when ``host`` is not an address of this machine."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        try:
            probe.bind((host, port))
        except OSError as error:
            if error.errno in (errno.EADDRINUSE, errno.EACCES):
                return "busy"
            raise InputError(f"--host {host}: not an address of this machine ({error.strerror})") from None
    return "free"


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


def serve_host(args: argparse.Namespace) -> str:
    """Where ``serve`` listens: ``--host``, else every interface for ``--classroom``, else this machine."""
    return args.host or ("0.0.0.0" if args.classroom else "127.0.0.1")


def _serve(args: argparse.Namespace) -> int:
    if sys.argv[1:2] == ["serve"]:  # started as `khepera-lab serve` (not a serve called from other code)
        from .classroom import restart_on_lean_allocator

        restart_on_lean_allocator()
    from .server import Lab

    host = serve_host(args)
    busy = port_state(host, args.port) == "busy"
    lab = Lab(
        args.scenario,
        host=host,
        port=args.port,
        speed=args.speed,
        paused=args.paused,
        wait_for_browser=True,
        classroom=args.classroom,
        teacher_token=args.teacher_token,
        max_sandboxes=args.max_sandboxes,
        sandboxes_per_address=args.sandboxes_per_address,
        scenario_files=tuple(args.scenario_file),
        training_workers=args.training_workers,
        world_workers=args.world_workers,
        training_dir=args.training_dir,
    )
    if busy or lab.port != args.port:
        print(f"khepera-lab: port {args.port} is busy (another lab?), using {lab.port} instead", flush=True)
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        lab.start()
        print(f"khepera-lab: the lab is running at {lab.url}", flush=True)
        addresses = lan_addresses() if host in ("0.0.0.0", "::", "") else [host]
        addresses = [a for a in addresses if a not in ("127.0.0.1", "::1")] or ["127.0.0.1"]
        if args.classroom:
            for address in addresses:
                print(f"khepera-lab: students open http://{address}:{lab.port}/", flush=True)
            print(f"khepera-lab: the teacher opens {lab.teacher_url}", flush=True)
        elif host not in ("127.0.0.1", "::1"):
            for address in addresses:
                print(f"khepera-lab: others can open http://{address}:{lab.port}/", flush=True)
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
