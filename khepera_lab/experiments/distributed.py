"""Ray for the work that fans out: the evaluation suite's layouts as Ray tasks (``evaluate --workers``)
and, through :mod:`khepera_lab.rl.sweep`, training trials as Ray Tune trials.

Ray is an optional extra (``pip install 'khepera-lab[sweep]'``) and is imported only here, inside the
functions. :func:`start_ray` either starts Ray in this process on the local cores (no dashboard, no
usage report, every server bound to 127.0.0.1) or joins an existing cluster by address (``auto``, ``ray://host:10001``
or ``host:6379``), so the same command runs on a laptop and on a cluster. Every node of a cluster needs
khepera-lab installed (the same version) in the Python that runs Ray.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Sequence
from typing import Any

from khepera_lab.controllers.sets import ControllerSet
from khepera_lab.experiments.evaluation import LayoutRun, layout_jobs, run_layout
from khepera_lab.experiments.layouts import SuiteConfig, generate_layout

INSTALL_HINT = "pip install 'khepera-lab[sweep]'"
MAX_WORKERS = 1024


class RayMissingError(ValueError):
    """Ray is not installed: the message says how to install it, in one line."""


def check_ray() -> None:
    """A one-line RayMissingError, saying how to install it, when Ray is not installed (Ray is not imported:
    a local Ray must be configured before its first import)."""
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise RayMissingError(f"this needs Ray, which is not installed: {INSTALL_HINT}")


def import_ray() -> Any:
    """The ``ray`` module, or a one-line RayMissingError saying how to install it."""
    check_ray()
    import ray

    return ray


_LOCAL_TEMP: str | None = None
"""The session folder of the local Ray this process started (removed by :func:`stop_ray`)."""
LOOPBACK = ("127.0.0.1", "localhost", "::1", "[::1]")
PROBE_SECONDS = 5.0
"""How long a cluster address may take to accept a connection before it is refused as unreachable."""


def probe_address(address: str, timeout: float = PROBE_SECONDS) -> str:
    """The host of ``HOST:PORT`` or ``ray://HOST:PORT`` once something accepts a TCP connection there
    within ``timeout`` seconds; a one-line ValueError otherwise (Ray itself would wait for ever)."""
    import socket

    where = address.removeprefix("ray://")
    host, _, port = where.rpartition(":")
    host = host.strip("[]") if host.startswith("[") else host
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            pass
    except (OSError, ValueError) as error:
        reason = getattr(error, "strerror", None) or str(error) or type(error).__name__
        raise ValueError(f"cannot reach the Ray cluster at {address!r}: {reason}") from None
    return host


def start_ray(address: str | None, workers: int | None) -> Any:
    """Connect to Ray: the cluster at ``address``, or (None) a local Ray on ``workers`` CPUs (default:
    every core). Returns the ``ray`` module. A Ray already running in this process is reused."""
    check_ray()
    # Ray reports anonymous usage to its makers unless told not to; a lab must not phone home.
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    if address is None:
        # A local Ray binds its servers to the machine's network address unless it is in single-machine
        # mode (Ray's switch for macOS and Windows): then everything stays on 127.0.0.1, so a local sweep
        # is not reachable from a classroom network. Ray reads the switch when it is first imported.
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    ray = import_ray()
    if address is None:
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False  # in case Ray was imported before the switch was set
    if ray.is_initialized():
        return ray
    # The trial processes must find this package the way the driver does (a checkout on sys.path).
    package_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    paths = [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
    if package_root not in paths:
        os.environ["PYTHONPATH"] = os.pathsep.join([package_root, *paths])
    options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    if address is not None and address != "auto":
        host = probe_address(address)
        if host in LOOPBACK:  # Ray would dial this machine's network address instead of the one given
            options["_node_ip_address"] = "127.0.0.1"
    try:
        if address is None:
            # A local Ray keeps its session (logs, sockets) in a folder of its own that stop_ray removes,
            # not in the system temp directory's ray/session_* for ever.
            global _LOCAL_TEMP
            _LOCAL_TEMP = tempfile.mkdtemp(prefix="khepera-ray-")
            ray.init(num_cpus=workers or os.cpu_count() or 1, _temp_dir=_LOCAL_TEMP, **options)
        else:
            ray.init(address=address, **options)
    except (ConnectionError, RuntimeError, ValueError) as error:
        where = f"the Ray cluster at {address!r}" if address else "a local Ray"
        raise ValueError(f"cannot start {where}: {str(error).splitlines()[0] if str(error) else error}") from None
    return ray


def stop_ray() -> None:
    """Disconnect from Ray (and stop a local Ray started by :func:`start_ray`)."""
    global _LOCAL_TEMP
    ray = import_ray()
    if ray.is_initialized():
        ray.shutdown()
    if _LOCAL_TEMP is not None:
        shutil.rmtree(_LOCAL_TEMP, ignore_errors=True)
        _LOCAL_TEMP = None


def _layout_runs(
    config: SuiteConfig, index: int, controller_sets: Sequence[str | ControllerSet], modes: Sequence[bool]
) -> list[LayoutRun]:
    """Every set and mode of one layout, in the order :func:`~khepera_lab.experiments.evaluation.layout_jobs` gives."""
    scenario = generate_layout(config.seed, index, config)
    return [run_layout(scenario, index, s, mode) for mode in modes for s in controller_sets]


def run_suite_on_ray(
    config: SuiteConfig,
    controller_sets: Sequence[str | ControllerSet],
    modes: Sequence[bool],
    *,
    workers: int | None = None,
    address: str | None = None,
    on_run: Callable[[LayoutRun], None] | None = None,
) -> list[LayoutRun]:
    """The evaluation suite with one Ray task per layout, at most ``workers`` at a time (default: the
    cluster's CPUs); the runs come back in the single-process order, so the table is the same."""
    ray = start_ray(address, workers)
    task = ray.remote(num_cpus=1)(_layout_runs)
    limit = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
    pending: dict[Any, int] = {}
    done: dict[int, list[LayoutRun]] = {}
    indices = iter(range(config.layouts))
    sets, mode_list = list(controller_sets), list(modes)
    for index in indices:
        pending[task.remote(config, index, sets, mode_list)] = index
        if len(pending) >= limit:
            break
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            index = pending.pop(ref)
            done[index] = ray.get(ref)
            if on_run is not None:
                for run in done[index]:
                    on_run(run)
        for index in indices:
            pending[task.remote(config, index, sets, mode_list)] = index
            if len(pending) >= limit:
                break
    order = layout_jobs(config, controller_sets, modes)
    runs = [run for index in range(config.layouts) for run in done[index]]
    assert len(runs) == len(order)
    return runs
