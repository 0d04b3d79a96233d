"""Where the lab's time goes with a full classroom: py-spy samples of the lab's process during a lesson.

Runs a lesson of ``--students`` sandboxes (as ``benchmarks/classroom.py``: raw websocket students in
another process, 127.0.0.1) with the worlds in ``--world-workers`` processes (0: in the lab's own, as
before issue 21), samples the lab's process with py-spy for ``--seconds`` and sorts each sample into
what it was doing (the first of these on its stack): receiving frames from the workers, stepping a world
(in-process only), building the scene and panel messages (a world's drawing), viser's encoding of the
windows (msgpack, zstd), the websocket's send, reading the browsers' messages, anything else. Sleeping
and waiting threads are not sampled (py-spy's default), so the shares are of the CPU time the process
used. Needs ``pip install py-spy`` (not a dependency of the project) and permission to trace the process.

Run: ``.venv/bin/python benchmarks/classroom_profile.py --world-workers 0`` and ``--world-workers 2``.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import classroom as bench

from app.server import Lab

CATEGORIES = (
    ("receiving frames from the workers", ("sim/pool.py:_read", "sim/pool.py:_deliver")),
    ("stepping worlds", ("sim/runner.py:poll", "sim/simulation.py:step")),
    ("encoding (msgpack, zstd)", ("infra/_infra.py:_message_producer",)),
    ("websocket send", ("websockets/",)),
    ("reading browsers' messages", ("_message_consumer", "app/guard.py")),
    ("drawing: scene and panel messages", ("app/world.py:_draw", "app/world.py:_draw_frames")),
)


def category(stack: list[str]) -> str:
    """What a sample was doing: the first category any frame of its stack (outermost first) names."""
    for name, marks in CATEGORIES:
        for frame in stack:
            if any(mark in frame for mark in marks):
                return name
    return "other"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--students", type=int, default=40)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--world-workers", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(spy).exists():
        raise SystemExit("needs py-spy: pip install py-spy")
    lab = Lab("formation", port=bench.free_port(), classroom=True, max_sandboxes=args.students,
              sandboxes_per_address=args.students, world_workers=args.world_workers).start()
    out = Path(tempfile.mkdtemp()) / "samples.txt"
    try:
        import threading

        sampled = {}

        def sample() -> None:
            time.sleep(8.0)  # the sandboxes open and draw their first frames
            done = subprocess.run([spy, "record", "-p", str(os.getpid()), "-d", str(int(args.seconds)), "-r", "100",
                                   "-f", "raw", "-o", str(out), "--nonblocking"], capture_output=True, text=True)
            sampled["rc"] = done.returncode

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        result = bench.lesson(lab, args.students, args.seconds + 12.0, None)
        sampler.join(60)
    finally:
        lab.stop()
    counts: collections.Counter[str] = collections.Counter()
    for line in out.read_text().splitlines():
        stack, _, count = line.rpartition(" ")
        frames = []
        for frame in stack.split(";"):  # "Class.function (path:line)" -> "path:function"
            function, _, where = frame.partition(" (")
            frames.append(f"{where.rsplit(':', 1)[0]}:{function.rsplit('.', 1)[-1]}")
        counts[category(frames)] += int(count)
    total = sum(counts.values())
    seconds = total / 100.0
    shares = {name: round(100.0 * n / total, 1) for name, n in counts.most_common()}
    report = {
        "students": args.students,
        "world_workers": args.world_workers,
        "sampled_seconds": args.seconds,
        "busy_threads_per_s": round(seconds / args.seconds, 2),  # threads running or waiting for the GIL
        "shares_percent": shares,
        "real_time_factor": result["real_time_factor"],
    }
    print(json.dumps(report, indent=2))
    target = Path(__file__).parent / "results" / f"classroom_profile_{args.world_workers}.json"
    target.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
