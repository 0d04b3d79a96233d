"""A lesson's live training while the lab serves a class: how soon it beats Villela, and what it costs.

``serve`` as a classroom on 127.0.0.1 (the ``formation`` scenario at real time, the control surfaces
shown), 10 raw websocket clients in a child process that receive everything a browser tab would, and
the teacher as a wire client that proves its token and presses **Start** with the same messages the
panel sends. The class world is reset every ``--reset-every`` s in both windows, so its robots keep
driving (a settled world sends almost nothing). Two windows:

* **before**: no training, ``--baseline`` seconds;
* **training**: from Start until the training ends (the default lesson: 15,000 steps).

Reported: the time from Start to the first snapshot whose validation beats Villela (median total IAE on
the 4 validation layouts), the curve of that ratio over wall time, the class world's real-time factor
and drawing cost per frame in both windows (and their ratio), bytes per client per second in both, the
server's RSS before and after, and, for the snapshot that first beat Villela and for the kept actor,
their figures on the evaluation suite's first ``--suite-layouts`` layouts (non-cooperative, against
Villela; layouts they were not selected on). Written to ``benchmarks/results/live_training.json``.

Run: ``.venv/bin/python benchmarks/live_training.py [--seed 0]``. Network traffic stays on 127.0.0.1.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import statistics
import subprocess
import sys
import textwrap
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from classroom import free_port, rss_mb, wait_until

from app._viser import element_uuid, messages
from app.server import TOKEN_FIELD, Lab
from tests.wire import WireClient, connect, gui_set

TOKEN = "live-training-benchmark"
VIEWERS_SCRIPT = textwrap.dedent(
    """
    import asyncio, json, sys, time
    import msgspec, websockets

    CAMERA = {"type": "ViewerCameraMessage", "wxyz": [1, 0, 0, 0], "position": [0, -3, 3], "fov": 1.3,
              "near": 0.01, "far": 100.0, "image_height": 700, "image_width": 1100,
              "look_at": [0, 0, 0], "up_direction": [0, 0, 1]}

    async def main():
        url, version, count = sys.argv[1], sys.argv[2], int(sys.argv[3])
        counted = [0] * count
        window = [None]

        async def one(index):
            async with websockets.connect(url, subprotocols=[f"viser-v{version}"], max_size=None) as ws:
                await ws.send(msgspec.msgpack.encode(CAMERA))
                async for raw in ws:
                    if window[0] is not None:
                        counted[index] += len(raw)

        tasks = [asyncio.create_task(one(k)) for k in range(count)]
        loop = asyncio.get_running_loop()
        while True:
            line = (await loop.run_in_executor(None, sys.stdin.readline)).strip()
            if line == "start":
                counted[:] = [0] * count
                window[0] = time.monotonic()
            elif line == "stop":
                seconds = time.monotonic() - window[0]
                window[0] = None
                print(json.dumps([c / seconds for c in counted]), flush=True)
            else:
                break
        for task in tasks:
            task.cancel()

    asyncio.run(main())
    """
)


class Window:
    """Real-time factor and drawing cost of the class world over a stretch of wall time."""

    def __init__(self, lab: Lab) -> None:
        self.lab, self.world = lab, lab.class_world
        self.wall, self.sim = time.monotonic(), 0.0
        self.draws, self.spent = self.world.draws, self.world.draw_seconds
        self.resets = 0

    def tick(self, reset_every: float) -> None:
        """Keep the robots driving: reset the world every ``reset_every`` s (its simulated time counted)."""
        latest = self.world.latest
        if latest is not None and latest.time >= reset_every:
            self.sim += latest.time
            self.world.reset()
            wait_until(lambda: self.world.latest is not None and self.world.latest.time < 1.0, 10, "the reset")
            self.resets += 1

    def close(self) -> dict:
        wall = time.monotonic() - self.wall
        latest = self.world.latest
        sim = self.sim + (latest.time if latest is not None else 0.0)
        draws = self.world.draws - self.draws
        return {
            "seconds": round(wall, 1),
            "real_time_factor": round(sim / wall, 4),
            "draw_ms": round(1e3 * (self.world.draw_seconds - self.spent) / max(draws, 1), 3),
            "resets": self.resets,
        }


def suite_check(policy: Path, layouts: int) -> dict:
    """The snapshot on the evaluation suite's first layouts, non-cooperative, against Villela."""
    from khepera_lab.controllers.sets import policy_set
    from khepera_lab.experiments.evaluation import SuiteConfig, run_suite, summarise

    runs = run_suite(SuiteConfig(layouts=layouts), ("villela", policy_set(policy, name="lesson")), (False,))
    summary = next(s for s in summarise(runs) if s.controllers == "lesson")
    villela = next(s for s in summarise(runs) if s.controllers == "villela")
    return {
        "layouts": layouts,
        "beats_villela": summary.beats_baseline,
        "median_total_iae_ratio": summary.median_total_iae_ratio,
        "median_total_iae": round(summary.median_total_iae, 3),
        "villela_median_total_iae": round(villela.median_total_iae, 3),
        "beats_on_median": summary.median_total_iae < villela.median_total_iae,
        "arrivals": summary.arrivals,
        "collisions": summary.collisions,
        "stalls": summary.stalls,
    }


def main() -> None:
    import viser

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--clients", type=int, default=10)
    parser.add_argument("--baseline", type=float, default=50.0)
    parser.add_argument("--reset-every", type=float, default=25.0)
    parser.add_argument("--suite-layouts", type=int, default=20)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results" / "live_training.json")
    args = parser.parse_args()

    lab = Lab("formation", port=free_port(), speed=1.0, classroom=True, teacher_token=TOKEN).start()
    lab.class_world.view.surface = True
    viewers = subprocess.Popen(
        [sys.executable, "-c", VIEWERS_SCRIPT, f"ws://127.0.0.1:{lab.port}", viser.__version__, str(args.clients)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )
    teacher: WireClient | None = None
    try:
        wait_until(lambda: len(lab.sessions) >= args.clients, 60, "the viewers")
        teacher = connect(lab)
        gui_set(teacher, TOKEN_FIELD, TOKEN)
        wait_until(lambda: teacher.session.training_panel is not None, 30, "the teacher's Training panel")
        time.sleep(2.0)  # every page has its first frames
        gc.collect()
        rss_before = rss_mb()

        def measure(until) -> tuple[dict, list[float]]:
            lab.class_world.reset()
            wait_until(lambda: lab.class_world.latest.time < 1.0, 10, "the reset")
            viewers.stdin.write("start\n")
            viewers.stdin.flush()
            window = Window(lab)
            while not until():
                window.tick(args.reset_every)
                time.sleep(0.1)
            figures = window.close()
            viewers.stdin.write("stop\n")
            viewers.stdin.flush()
            return figures, json.loads(viewers.stdout.readline())

        started = time.monotonic()
        before, before_bytes = measure(lambda: time.monotonic() - started >= args.baseline)

        panel = teacher.session.training_panel
        gui_set(teacher, panel.seed, args.seed)
        wait_until(lambda: panel.seed.value == args.seed, 10, "the seed field")
        job_holder: dict = {}

        def ended() -> bool:
            job = lab.training.current
            if job is not None:
                job_holder["job"] = job
            return job is not None and job.ended

        start_sent = time.monotonic()
        teacher.send(messages.GuiUpdateMessage(uuid=element_uuid(panel.start), updates={"value": True}))
        during, during_bytes = measure(ended)
        job = job_holder["job"]
        assert job.state == "finished", job.why
        offset = job.started_at - start_sent  # the Start message's trip to the lab
        curve = [
            {"seconds_after_start": round(s.elapsed + offset, 1), "step": s.step, "ratio": round(s.ratio, 3),
             "beats_layouts": s.beats, "beats_villela": s.beats_villela}
            for s in job.snapshots
        ]
        first = next((s for s in job.snapshots if s.beats_villela), None)
        gc.collect()
        rss_after = rss_mb()
        results = {
            "seed": args.seed,
            "clients": args.clients,
            "lesson": job.command_line,
            "seconds_to_beat_villela": round(first.elapsed + offset, 1) if first is not None else None,
            "step_that_beat_villela": first.step if first is not None else None,
            "training_seconds": round(job.elapsed, 1),
            "ratio_over_time": curve,
            "before": {**before, "bytes_per_client_s": round(statistics.median(before_bytes))},
            "training": {**during, "bytes_per_client_s": round(statistics.median(during_bytes)),
                         "bytes_per_client_s_max": round(max(during_bytes))},
            "draw_cost_ratio": round(during["draw_ms"] / before["draw_ms"], 3),
            "rss_mb": {"before": round(rss_before, 1), "after": round(rss_after, 1)},
            "machine": f"{os.cpu_count()} cores",
        }
        if first is not None:
            results["suite_first_beating"] = suite_check(first.path, args.suite_layouts)
        if job.policy_path is not None:
            kept = job.best
            results["suite_kept"] = {
                "step": kept.step if kept else None, **suite_check(job.policy_path, args.suite_layouts)
            }
    finally:
        if teacher is not None:
            teacher.close()
        viewers.stdin.write("quit\n")
        viewers.stdin.flush()
        viewers.wait(30)
        lab.stop()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2) + "\n")
    print(json.dumps(results, indent=2))
    beat = results["seconds_to_beat_villela"]
    print(
        f"\nseed {args.seed}: beats Villela {'at ' + str(beat) + ' s' if beat is not None else 'never'} after Start; "
        f"real-time factor {before['real_time_factor']:.3f} before, {during['real_time_factor']:.3f} while "
        f"training; frame cost x{results['draw_cost_ratio']:.2f}; "
        f"{results['training']['bytes_per_client_s'] / 1000:.1f} kB/s per client; "
        f"RSS {rss_before:.0f} -> {rss_after:.0f} MB"
    )


if __name__ == "__main__":
    main()
