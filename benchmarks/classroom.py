"""A classroom on this machine: the teacher's world plus one sandbox per student, all at real time.

Measured in one process (the lab) with the students in a child process (raw websocket clients that load
the page's messages, press "My sandbox" and then receive everything, as a browser tab would):

* each world's achieved real-time factor over the measuring window (min over the sandboxes);
* the class world's drawing cost per frame (time on viser's loop) alone with one viewer, and with every
  sandbox running: the ratio is the "shared world's frame cost" figure;
* server CPU (process CPU seconds per wall second, 2 cores = 200 %), RSS at start, with the sandboxes,
  per sandbox, and after every student left (memory must return to within 10 % of the start);
* bytes per second received by each client (median, max) and by the projector.

Run: ``.venv/bin/python benchmarks/classroom.py`` (defaults: 40 students, 120 s). Figures are printed and
written to ``benchmarks/results/classroom.json``. Network traffic stays on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import resource
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.server import Lab

STUDENTS_SCRIPT = textwrap.dedent(
    """
    import asyncio, json, sys, time
    import msgspec, websockets, zstandard

    CAMERA = {"type": "ViewerCameraMessage", "wxyz": [1, 0, 0, 0], "position": [0, -3, 3], "fov": 1.3,
              "near": 0.01, "far": 100.0, "image_height": 700, "image_width": 1100,
              "look_at": [0, 0, 0], "up_direction": [0, 0, 1]}

    def decode(raw, decompressor):
        size = int.from_bytes(raw[:8], "little")
        compressed = int.from_bytes(raw[8:16], "little")
        return msgspec.msgpack.decode(decompressor.decompress(raw[16:16 + compressed], max_output_size=size))

    async def one(url, version, sandbox, seconds, results, index, started):
        decompressor = zstandard.ZstdDecompressor()
        async with websockets.connect(url, subprotocols=[f"viser-v{version}"], max_size=None) as ws:
            await ws.send(msgspec.msgpack.encode(CAMERA))
            button, pressed, counted, window = None, False, 0, None
            async def read():
                nonlocal button, pressed, counted, window
                async for raw in ws:
                    now = time.monotonic()
                    if window is not None and window[0] <= now < window[1]:
                        counted += len(raw)
                    if sandbox and not pressed:
                        for message in decode(raw, decompressor)["messages"]:
                            props = message.get("props") or {}
                            if props.get("label") == "My sandbox":
                                button = message["uuid"]
                        if button is not None:
                            pressed = True
                            await ws.send(msgspec.msgpack.encode(
                                {"type": "GuiUpdateMessage", "uuid": button, "updates": {"value": True}}))
            reader = asyncio.create_task(read())
            await started.wait()
            window = (time.monotonic(), time.monotonic() + seconds)
            await asyncio.sleep(seconds)
            results[index] = counted / seconds
            reader.cancel()

    async def main():
        url, version, students, seconds = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
        results = [0.0] * (students + 1)
        started = asyncio.Event()
        tasks = [asyncio.create_task(one(url, version, k < students, seconds, results, k, started))
                 for k in range(students + 1)]  # the last one is the projector: no sandbox
        line = await asyncio.get_running_loop().run_in_executor(None, sys.stdin.readline)
        started.set()
        await asyncio.gather(*tasks)
        print(json.dumps(results), flush=True)

    asyncio.run(main())
    """
)


def rss_mb() -> float:
    with open("/proc/self/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def free_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def wait_until(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise SystemExit(f"timed out waiting for {what}")
        time.sleep(0.05)


def draw_cost_ms(world, seconds: float) -> float:
    draws, spent = world.draws, world.draw_seconds
    time.sleep(seconds)
    count = world.draws - draws
    return 1e3 * (world.draw_seconds - spent) / max(count, 1)


def main() -> None:
    import viser

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--students", type=int, default=40)
    parser.add_argument("--seconds", type=float, default=120.0)
    args = parser.parse_args()

    lab = Lab("formation", port=free_port(), speed=1.0, classroom=True, max_sandboxes=args.students,
              sandboxes_per_address=args.students).start()  # every simulated student is on 127.0.0.1
    try:
        gc.collect()
        rss_start = rss_mb()
        # The class world's drawing cost with one viewer (the projector), before any sandbox exists.
        alone = subprocess.Popen(
            [sys.executable, "-c", STUDENTS_SCRIPT, f"ws://127.0.0.1:{lab.port}", viser.__version__, "0", "8"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )
        wait_until(lambda: len(lab.sessions) >= 1, 30, "the projector")
        alone.stdin.write("go\n")
        alone.stdin.flush()
        time.sleep(1.0)
        single_cost = draw_cost_ms(lab.class_world, 6.0)
        single_bytes = json.loads(alone.communicate(timeout=60)[0])[0]
        wait_until(lambda: len(lab.sessions) == 0, 30, "the projector to leave")
        time.sleep(1.0)
        gc.collect()
        rss_start = rss_mb()  # the lab as it stands before a lesson: started, and a browser has been

        students = subprocess.Popen(
            [sys.executable, "-c", STUDENTS_SCRIPT, f"ws://127.0.0.1:{lab.port}", viser.__version__,
             str(args.students), str(args.seconds)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
        )
        wait_until(lambda: len(lab.sandboxes) >= args.students, 120, "every sandbox")
        time.sleep(3.0)  # every sandbox has drawn its first frames
        students.stdin.write("go\n")
        students.stdin.flush()
        wall0, cpu0 = time.monotonic(), cpu_seconds()
        worlds = [lab.class_world, *lab.sandboxes.values()]
        sim0 = [w.latest.time if w.latest else 0.0 for w in worlds]
        class_cost = draw_cost_ms(lab.class_world, args.seconds - 1.0)
        wall1, cpu1 = time.monotonic(), cpu_seconds()
        sim1 = [w.latest.time if w.latest else 0.0 for w in worlds]
        rss_full = rss_mb()
        per_client = json.loads(students.communicate(timeout=120)[0])
        factors = [(b - a) / (wall1 - wall0) for a, b in zip(sim0, sim1, strict=True)]
        wait_until(lambda: len(lab.sandboxes) == 0 and len(lab.sessions) == 0, 60, "every student to leave")
        time.sleep(2.0)
        gc.collect()
        rss_end = rss_mb()
        sandbox_bytes, projector_bytes = per_client[:-1], per_client[-1]
        results = {
            "students": args.students,
            "seconds": args.seconds,
            "real_time_factor": {
                "class": round(factors[0], 4),
                "sandbox_min": round(min(factors[1:]), 4),
                "sandbox_median": round(statistics.median(factors[1:]), 4),
            },
            "class_draw_ms": {"alone": round(single_cost, 3), "with_sandboxes": round(class_cost, 3),
                              "ratio": round(class_cost / single_cost, 2)},
            "server_cpu_percent": round(100 * (cpu1 - cpu0) / (wall1 - wall0), 1),
            "rss_mb": {"start": round(rss_start, 1), "with_sandboxes": round(rss_full, 1),
                       "per_sandbox": round((rss_full - rss_start) / args.students, 2),
                       "after_everyone_left": round(rss_end, 1),
                       "returned_within_percent": round(100 * (rss_end - rss_start) / rss_start, 1)},
            "bytes_per_s": {
                "one_viewer_alone": round(single_bytes),
                "sandbox_median": round(statistics.median(sandbox_bytes)),
                "sandbox_max": round(max(sandbox_bytes)),
                "projector": round(projector_bytes),
            },
            "machine": f"{os.cpu_count()} cores",
        }
    finally:
        lab.stop()
    out = Path(__file__).parent / "results" / "classroom.json"
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))
    rtf, cost, rss = results["real_time_factor"], results["class_draw_ms"], results["rss_mb"]
    print(
        f"\n{args.students} sandboxes + the class world for {args.seconds:.0f} s: real-time factor class "
        f"{rtf['class']:.3f}, sandboxes min {rtf['sandbox_min']:.3f}; class frame cost x{cost['ratio']:.2f} "
        f"of alone; {results['bytes_per_s']['sandbox_median'] / 1000:.1f} kB/s per student; RSS "
        f"{rss['per_sandbox']:.1f} MB per sandbox, back to {rss['returned_within_percent']:+.1f} %"
    )


if __name__ == "__main__":
    main()
