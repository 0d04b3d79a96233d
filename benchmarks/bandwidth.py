"""What a classroom's pages receive while the robots drive, and after they have settled.

A classroom lab (the "formation" scenario, real time) with one student in a sandbox and one projector,
both raw websocket clients in a child process that read everything a browser tab would (the students'
client of ``benchmarks/classroom.py``). Two windows are measured, each with a fresh pair of clients:

* **moving**: from the class world's start, while every robot of both worlds drives (the script checks
  that the leaders moved and had not arrived when the window closed);
* **settled**: once both worlds' leaders have arrived and their robots stand still.

Bytes per second received by the projector (the class world) and by the student (the sandbox; until issue
21 also the class world, which viser broadcast to every page) are printed and written to
``benchmarks/results/bandwidth.json``. Run: ``.venv/bin/python benchmarks/bandwidth.py [--seconds 15]``.
Network traffic stays on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from classroom import STUDENTS_SCRIPT, free_port, wait_until

from app.server import Lab


def window(lab: Lab, seconds: float, *, before_go=None) -> tuple[float, float, dict]:
    """One student (in a sandbox) and one projector for ``seconds``: their bytes per second, and how far
    each world's leader drove in the window."""
    import viser

    clients = subprocess.Popen(
        [sys.executable, "-c", STUDENTS_SCRIPT, f"ws://127.0.0.1:{lab.port}", viser.__version__, "1", str(seconds)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        wait_until(lambda: len(lab.sandboxes) == 1 and len(lab.sessions) == 2, 60, "the student's sandbox")
        sandbox = next(iter(lab.sandboxes.values()))
        wait_until(lambda: sandbox.latest is not None, 30, "the sandbox's first frame")
        if before_go is not None:
            before_go(sandbox)
        worlds = {"class": lab.class_world, "sandbox": sandbox}
        start = {name: world.latest.poses[0, :2].copy() for name, world in worlds.items()}
        clients.stdin.write("go\n")
        clients.stdin.flush()
        student, projector = json.loads(clients.communicate(timeout=seconds + 60)[0])
        motion = {
            name: {
                "leader_moved_m": round(float(np.linalg.norm(world.latest.poses[0, :2] - start[name])), 3),
                "leader_arrived": bool(world.latest.arrived),
                "time_s": round(world.latest.time, 1),
            }
            for name, world in worlds.items()
        }
    finally:
        if clients.poll() is None:
            clients.kill()
    wait_until(lambda: not lab.sandboxes and not lab.sessions, 60, "the clients to leave")
    return student, projector, motion


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=15.0, help="length of each window (default 15)")
    args = parser.parse_args()
    lab = Lab("formation", port=free_port(), speed=1.0, classroom=True, paused=True).start()
    results: dict = {"scenario": "formation", "seconds": args.seconds}
    try:
        # Moving: both worlds from their start (the sandbox starts from the class's layout).
        def play_from_start(sandbox) -> None:
            lab.class_world.play()

        student, projector, motion = window(lab, args.seconds, before_go=play_from_start)
        results["moving"] = {"projector_bytes_per_s": round(projector), "student_bytes_per_s": round(student),
                             "worlds": motion}
        # Settled: the class world has arrived; the next sandbox is run to its end before the window.
        lab.class_world.set_speed(8.0)
        wait_until(lambda: lab.class_world.latest.arrived, 120, "the class's leader to arrive")
        time_arrived = lab.class_world.latest.time
        wait_until(lambda: lab.class_world.latest.time > time_arrived + 20, 120, "the class to settle")
        lab.class_world.set_speed(1.0)

        def run_to_the_end(sandbox) -> None:
            sandbox.set_speed(8.0)
            wait_until(lambda: sandbox.latest.arrived, 120, "the sandbox's leader to arrive")
            arrived = sandbox.latest.time
            wait_until(lambda: sandbox.latest.time > arrived + 20, 120, "the sandbox to settle")
            sandbox.set_speed(1.0)

        student, projector, motion = window(lab, args.seconds, before_go=run_to_the_end)
        results["settled"] = {"projector_bytes_per_s": round(projector), "student_bytes_per_s": round(student),
                              "worlds": motion}
    finally:
        lab.stop()
    moving = results["moving"]["worlds"]
    assert all(w["leader_moved_m"] > 0.1 and not w["leader_arrived"] for w in moving.values()), moving
    out = Path(__file__).parent / "results" / "bandwidth.json"
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))
    for phase in ("moving", "settled"):
        figures = results[phase]
        print(
            f"{phase}: projector {figures['projector_bytes_per_s'] / 1000:.1f} kB/s, student in a sandbox "
            f"{figures['student_bytes_per_s'] / 1000:.1f} kB/s"
        )


if __name__ == "__main__":
    main()
