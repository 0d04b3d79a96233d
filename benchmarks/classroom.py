"""A classroom on this machine: the teacher's world plus one sandbox per student, all at real time.

The lab runs here, with its worlds in ``--world-workers`` worker processes (0: in the lab's own process,
as before issue 21); the students run in a child process (raw websocket clients that load the page's
messages, press "My sandbox" and then receive everything, as a browser tab would). Two lessons, each of
``--students`` sandboxes and a projector for ``--seconds``; in the first, one sandbox worker is SIGKILLed
``--kill-at`` seconds in. Measured, the whole lab's processes counted (the lab and its workers):

* each world's achieved real-time factor over the lesson (min and median over the sandboxes the kill
  did not touch);
* the class world's drawing cost per frame (time on viser's loop) alone with one viewer, and with every
  sandbox running: the ratio is the "shared world's frame cost" figure;
* CPU (CPU seconds per wall second summed over the processes, 2 cores = 200 %), RSS at the start, with
  the sandboxes, and after each lesson's students left (within 10 % of the start; a second lesson must
  not grow it);
* bytes per second received by each student (median, max) and by the projector (the class view);
* after the kill: how long until the killed worker's sandboxes stepped again, and whether the class
  world noticed.

The lab's process runs on the allocator ``khepera-lab serve`` restarts itself on under glibc
(``app.classroom.LEAN_ALLOCATOR``); ``--python-allocator`` keeps Python's own, as before.

Run: ``.venv/bin/python benchmarks/classroom.py`` (defaults: 40 students, 120 s, one worker per core).
Figures are printed and written to ``benchmarks/results/classroom.json`` (``--out``). Network traffic
stays on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.classroom import LEAN_ALLOCATOR, restart_on_lean_allocator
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


def lab_pids(lab: Lab) -> list[int]:
    """The lab's processes: this one and its world workers (training workers are not running here)."""
    pool = lab.pool
    return [os.getpid(), *([w.pid for w in pool.workers] if pool is not None else [])]


def rss_mb(pids: list[int]) -> float:
    """Resident memory summed over ``pids`` (MB)."""
    total = 0.0
    for pid in pids:
        with open(f"/proc/{pid}/status") as handle:
            for line in handle:
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1]) / 1024
    return total


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU seconds summed over ``pids``."""
    ticks = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as handle:
            fields = handle.read().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / ticks
    return total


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


def settle_memory(lab: Lab) -> float:
    """The lab's RSS once idle workers have been recycled and garbage collected (each process's share
    is printed)."""
    time.sleep(2.0)
    pool = lab.pool
    if pool is not None:
        wait_until(lambda: all(w.alive for w in pool.workers), 30, "the recycled workers")
    gc.collect()
    time.sleep(1.0)
    pids = lab_pids(lab)
    print("RSS MB per process (lab first):", [round(rss_mb([pid]), 1) for pid in pids], flush=True)
    return rss_mb(pids)


def lesson(lab: Lab, students: int, seconds: float, kill_at: float | None) -> dict:
    """One lesson: ``students`` sandboxes and a projector for ``seconds``; with ``kill_at`` a sandbox
    worker is killed that many seconds in (its sandboxes' factors are then left out of the minimum)."""
    import viser

    clients = subprocess.Popen(
        [sys.executable, "-c", STUDENTS_SCRIPT, f"ws://127.0.0.1:{lab.port}", viser.__version__,
         str(students), str(seconds)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )
    wait_until(lambda: len(lab.sandboxes) >= students, 120, "every sandbox")
    time.sleep(3.0)  # every sandbox has drawn its first frames
    clients.stdin.write("go\n")
    clients.stdin.flush()
    wall0, cpu0 = time.monotonic(), cpu_seconds(lab_pids(lab))
    worlds = [lab.class_world, *lab.sandboxes.values()]
    sim0 = [w.latest.time if w.latest else 0.0 for w in worlds]
    killed: dict = {}
    if kill_at is not None and lab.pool is not None:
        class_draws = draw_cost_ms(lab.class_world, kill_at)
        victims = [w for w in worlds[1:] if w.runner.worker is not lab.class_world.runner.worker]
        victim = victims[0].runner.worker
        hit = [w for w in victims if w.runner.worker is victim]
        class_before = lab.class_world.latest.time
        os.kill(victim.pid, signal.SIGKILL)
        struck = time.monotonic()
        wait_until(lambda: all(w.runner.restarts >= 1 and w.latest.time > 0.0 and w.latest.time < 5.0 for w in hit),
                   30, "the killed worker's sandboxes back")
        back = time.monotonic() - struck
        killed = {"sandboxes_hit": len(hit), "back_within_s": round(back, 2),
                  "class_world_restarts": lab.class_world.runner.restarts,
                  "class_time_went_on": lab.class_world.latest.time > class_before}
        class_cost = draw_cost_ms(lab.class_world, seconds - 1.0 - kill_at)
        class_cost = (class_cost + class_draws) / 2
        restarted = {id(w) for w in hit}
        back_at = struck + back
    else:
        class_cost = draw_cost_ms(lab.class_world, seconds - 1.0)
        restarted = set()
    wall1 = time.monotonic()
    cpu1 = cpu_seconds(lab_pids(lab))
    sim1 = [w.latest.time if w.latest else 0.0 for w in worlds]
    rss_full = rss_mb(lab_pids(lab))
    withheld = sum(lab.class_scope.withheld.values())  # read before the students leave (then forgotten)
    per_client = json.loads(clients.communicate(timeout=120)[0])
    factors = [(b - a) / (wall1 - wall0) for a, b in zip(sim0, sim1, strict=True)]
    untouched = [f for w, f in zip(worlds[1:], factors[1:], strict=True) if id(w) not in restarted]
    if restarted:  # from their new run's start (when the last of them was back) to the lesson's end
        killed["restarted_rtf_min"] = round(
            min(w.latest.time / (wall1 - back_at) for w in worlds[1:] if id(w) in restarted), 4
        )
    wait_until(lambda: len(lab.sandboxes) == 0 and len(lab.sessions) == 0, 60, "every student to leave")
    result = {
        "real_time_factor": {
            "class": round(factors[0], 4),
            "sandbox_min": round(min(untouched), 4) if untouched else None,
            "sandbox_median": round(statistics.median(untouched), 4) if untouched else None,
        },
        "class_draw_ms": round(class_cost, 3),
        "lab_cpu_percent": round(100 * (cpu1 - cpu0) / (wall1 - wall0), 1) if not killed else None,
        "rss_with_sandboxes_mb": round(rss_full, 1),
        "bytes_per_s": {
            "sandbox_median": round(statistics.median(per_client[:-1])),
            "sandbox_max": round(max(per_client[:-1])),
            "class_view": round(per_client[-1]),
        },
        "class_messages_withheld_from_sandboxes": withheld,
    }
    if killed:
        result["killed_worker"] = killed
    return result


def main() -> None:
    import viser

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--students", type=int, default=40)
    parser.add_argument("--seconds", type=float, default=120.0)
    parser.add_argument("--world-workers", type=int, default=os.cpu_count() or 1,
                        help="worker processes stepping the worlds (0: in the lab's process, as before issue 21)")
    parser.add_argument("--kill-at", type=float, default=60.0,
                        help="seconds into the first lesson at which a sandbox worker is SIGKILLed (negative: never)")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "classroom.json"))
    parser.add_argument("--python-allocator", action="store_true",
                        help="keep Python's own allocator in the lab's process (serve's before this turn)")
    args = parser.parse_args()
    if not args.python_allocator:
        restart_on_lean_allocator()  # as `khepera-lab serve` does

    lab = Lab("formation", port=free_port(), speed=1.0, classroom=True, max_sandboxes=args.students,
              sandboxes_per_address=args.students, world_workers=args.world_workers).start()
    try:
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
        rss_start = settle_memory(lab)  # the lab as it stands before a lesson: started, and a browser has been
        kill_at = args.kill_at if args.kill_at >= 0 and args.world_workers >= 2 else None
        first = lesson(lab, args.students, args.seconds, kill_at)
        rss_first = settle_memory(lab)
        second = lesson(lab, args.students, args.seconds, None)
        rss_second = settle_memory(lab)
        results = {
            "students": args.students,
            "seconds": args.seconds,
            "world_workers": args.world_workers,
            "class_draw_ms_alone": round(single_cost, 3),
            "bytes_per_s_one_viewer_alone": round(single_bytes),
            "first_lesson": first,
            "second_lesson": second,
            "class_frame_cost_ratio": round(second["class_draw_ms"] / single_cost, 2),
            "rss_mb": {
                "start": round(rss_start, 1),
                "after_first_lesson": round(rss_first, 1),
                "after_second_lesson": round(rss_second, 1),
                "first_returned_within_percent": round(100 * (rss_first - rss_start) / rss_start, 1),
                "second_added_percent": round(100 * (rss_second - rss_first) / rss_first, 1),
            },
            "recycled_workers": lab.pool.recycled if lab.pool is not None else 0,
            "machine": f"{os.cpu_count()} cores",
            "allocator": {name: os.environ.get(name, "(unset)") for name in LEAN_ALLOCATOR},
        }
    finally:
        lab.stop()
    out = Path(args.out)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))
    rtf, rss = results["second_lesson"]["real_time_factor"], results["rss_mb"]
    print(
        f"\n{args.students} sandboxes + the class world, {args.world_workers} world workers, {args.seconds:.0f} s: "
        f"real-time factor class {rtf['class']:.3f}, sandboxes min {rtf['sandbox_min']}; class frame cost "
        f"x{results['class_frame_cost_ratio']:.2f} of alone; "
        f"{results['second_lesson']['bytes_per_s']['sandbox_median'] / 1000:.1f} kB/s per student in a sandbox; "
        f"RSS back to {rss['first_returned_within_percent']:+.1f} %, second lesson {rss['second_added_percent']:+.1f} %"
    )


if __name__ == "__main__":
    main()
