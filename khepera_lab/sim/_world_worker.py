"""The entry point of a world worker process (``python -m khepera_lab.sim._world_worker``): it reads
where to connect and the key on its standard input, connects to the lab and serves its worlds
(:func:`khepera_lab.sim.pool.serve_worlds`) until the lab stops it or goes."""

from __future__ import annotations

import json
import signal
import sys
from multiprocessing.connection import Client


def main() -> int:
    # Ctrl-C in the lab's terminal reaches its whole process group: the lab stops its workers itself
    # (and a worker whose lab has gone ends when its connection closes).
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    settings = json.loads(sys.stdin.readline())
    connection = Client(settings["address"], family="AF_UNIX", authkey=bytes.fromhex(settings["key"]))
    from khepera_lab.sim.pool import serve_worlds

    serve_worlds(connection)
    return 0


if __name__ == "__main__":
    sys.exit(main())
