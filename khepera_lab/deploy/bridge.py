"""The simulator bridge: a pymunk world that external robot programs drive, in lockstep, over TCP on loopback.

The robot program in ``deploy/khepera4`` reaches its hardware through ``robot_io.h``; built with the
simulator implementation (``make sim``) it connects here instead of to libkhepera. The protocol is
lines of ASCII (each at most :data:`MAX_LINE` bytes), so that it can be read with ``nc``:

* program → bridge, once: ``HELLO <robot name>``;
* bridge → program: ``WELCOME <Ts> <x> <y> <theta>`` (the control period and the robot's start pose),
  or ``ERROR <why>`` and the connection closes;
* bridge → program, every control period k: ``SENSE <k> <left pulses> <right pulses> <ir_0> … <ir_7>``:
  the encoder counts (the wheel travel so far at the calibration's 147.4 pulses per mm, rounded) and the
  eight IR raw readings (0..1023, firmware order) the world computed this step;
* program → bridge: ``WHEELS <k> <v_left> <v_right>`` (m/s);
* bridge → program, at the end: ``END``.

The world steps once every program has answered, so the closed loop is the same whatever the machine's
speed: the programs' own radio (UDP between them, paper §3) runs between SENSE and WHEELS. Avoidance and
the shield are the programs' (the robot runs them on board), so the world runs without them
(:func:`bridge_scenario`); saturation, robot faults and the physics are the world's. A program that
disconnects, goes silent past ``wait`` or sends a malformed line ends the run with a :class:`BridgeError`
naming its robot: after that the closed loop is no longer the one under test.
"""

from __future__ import annotations

import contextlib
import math
import selectors
import socket
import time
from collections.abc import Callable

import numpy as np

from khepera_lab.controllers.base import ExternalWheels
from khepera_lab.model.robot import calibration
from khepera_lab.model.scenario import Scenario
from khepera_lab.sim.frame import Frame
from khepera_lab.sim.simulation import Simulation

MAX_LINE = 512
PULSES_PER_M = calibration()["wheels"]["encoder_pulses_per_mm"] * 1000.0
"""Encoder pulses per metre of wheel travel (K-Team: 147.4 per mm, ``khepera_iv.toml``)."""
SPEED_UNIT = calibration()["wheels"]["speed_unit_mm_s"] / 1000.0
"""One firmware speed unit in m/s (K-Team: 0.678181 mm/s, ``khepera_iv.toml``)."""
LOOPBACK = ("127.0.0.1", "localhost")


class BridgeError(RuntimeError):
    """A run the bridge could not carry on: the message names the robot and what its program did."""


def bridge_scenario(scenario: Scenario, *, duration: float | None = None, cooperative: bool | None = None) -> Scenario:
    """The scenario as the bridge's world runs it: avoidance, the reversal hysteresis and the shield off
    (the programs run their own), no liveness fallback (the robot program drives, whatever happens),
    with the given duration and cooperation."""
    data = scenario.model_dump()
    data["avoidance"]["enabled"] = False
    data["safety"]["enabled"] = False
    data["smoothing"]["reversal_hold"] = 0.0
    data["fallback"]["enabled"] = False
    if duration is not None:
        data["duration"] = duration
    if cooperative is not None:
        data["formation"]["cooperative"] = cooperative
    return Scenario.model_validate(data)


class _RemoteWheels(ExternalWheels):
    """A controller whose output is what the robot's program answered this step."""

    name = "bridge"


class _Program:
    """One connected robot program: its socket and what it has sent that is not a whole line yet."""

    def __init__(self, connection: socket.socket) -> None:
        self.connection = connection
        self.buffer = bytearray()

    def send(self, line: str) -> None:
        self.connection.sendall(line.encode() + b"\n")

    def lines(self) -> list[str] | None:
        """The whole lines received so far (None once the program has disconnected)."""
        try:
            data = self.connection.recv(4096)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            return None
        if not data:
            return None
        self.buffer += data
        lines = []
        while (end := self.buffer.find(b"\n")) >= 0:
            raw, self.buffer = bytes(self.buffer[:end]), self.buffer[end + 1 :]
            if len(raw) > MAX_LINE:
                raise ValueError(f"a line of {len(raw)} bytes (at most {MAX_LINE})")
            lines.append(raw.decode("ascii", errors="replace").strip())
        if len(self.buffer) > MAX_LINE:
            raise ValueError(f"more than {MAX_LINE} bytes without a line break")
        return lines


class SimulatorBridge:
    """A world of ``scenario`` (see :func:`bridge_scenario`) whose robots are driven by connected programs."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        wait: float = 30.0,
        firmware_speeds: bool = False,
    ) -> None:
        """``firmware_speeds``: round each answered wheel speed to the firmware's unit, as
        ``kh4_set_speed`` on the robot does (off: the world drives the m/s the program asked for)."""
        if host not in LOOPBACK:
            raise BridgeError(f"host {host!r}: the bridge listens on loopback only")
        self.scenario = scenario
        self.simulation = Simulation(scenario)
        self.names = self.simulation.names
        self.wait = wait
        self.speed_unit = SPEED_UNIT if firmware_speeds else None
        self._remotes = [_RemoteWheels() for _ in self.names]
        for index, remote in enumerate(self._remotes):
            self.simulation.install_controller(index, remote)
        self._travel = np.zeros((len(self.names), 2))
        self._programs: dict[int, _Program] = {}
        self._selector = selectors.DefaultSelector()
        self._listener = socket.create_server((host, port))
        self._listener.setblocking(False)
        self.port = int(self._listener.getsockname()[1])

    # ------------------------------------------------------------------------------------ connecting
    def connect_all(self) -> None:
        """Accept one program per robot (each names its robot in its first line) within ``wait`` seconds."""
        deadline = time.monotonic() + self.wait
        pending: dict[socket.socket, _Program] = {}
        self._selector.register(self._listener, selectors.EVENT_READ)
        try:
            while len(self._programs) < len(self.names):
                left = deadline - time.monotonic()
                if left <= 0:
                    missing = [n for i, n in enumerate(self.names) if i not in self._programs]
                    raise BridgeError(f"no program connected for {', '.join(missing)} within {self.wait:g} s")
                for key, _ in self._selector.select(timeout=min(left, 0.5)):
                    if key.fileobj is self._listener:
                        connection, _ = self._listener.accept()
                        connection.setblocking(False)
                        pending[connection] = _Program(connection)
                        self._selector.register(connection, selectors.EVENT_READ)
                    else:
                        self._hello(pending, key.fileobj)  # type: ignore[arg-type]
        finally:
            self._selector.unregister(self._listener)
            for connection in pending:
                self._selector.unregister(connection)
                connection.close()

    def _hello(self, pending: dict[socket.socket, _Program], connection: socket.socket) -> None:
        program = pending[connection]
        try:
            lines = program.lines()
        except ValueError:
            lines = None
        if not lines:
            if lines is None:
                self._selector.unregister(connection)
                del pending[connection]
                connection.close()
            return
        words = lines[0].split()
        name = words[1] if len(words) == 2 and words[0] == "HELLO" else None
        index = self.names.index(name) if name in self.names else None
        problem = None
        if index is None:
            problem = f"the first line must be HELLO <robot>, with a robot of {', '.join(self.names)}"
        elif index in self._programs:
            problem = f"robot {name} already has a program"
        self._selector.unregister(connection)
        del pending[connection]
        if problem is not None:
            with contextlib.suppress(OSError):
                program.send(f"ERROR {problem}")
            connection.close()
            return
        x, y, theta = self.simulation.world.poses()[index].tolist()
        connection.setblocking(True)
        program.send(f"WELCOME {self.scenario.control_period!r} {x!r} {y!r} {theta!r}")
        connection.setblocking(False)
        self._programs[index] = program  # type: ignore[index]

    # --------------------------------------------------------------------------------------- running
    def run(self, steps: int | None = None, on_frame: Callable[[Frame], None] | None = None) -> list[Frame]:
        """Connect every program, step ``steps`` control periods (the scenario's duration by default) and
        tell the programs the run is over; returns the frames."""
        self.connect_all()
        for index, program in self._programs.items():
            self._selector.register(program.connection, selectors.EVENT_READ, index)
        frames = []
        try:
            for _ in range(self.scenario.steps if steps is None else steps):
                frame = self.simulation.step(self._exchange)
                self._travel += np.asarray(frame.wheel_speeds) * self.scenario.control_period
                frames.append(frame)
                if on_frame is not None:
                    on_frame(frame)
        finally:
            for program in list(self._programs.values()):  # close() may empty it from another thread
                try:
                    program.connection.setblocking(True)
                    program.send("END")
                except OSError:
                    pass
        return frames

    def _exchange(self, raw: np.ndarray) -> None:
        """Send every robot its readings for this step and wait for every program's wheel speeds."""
        step = self.simulation.step_index
        pulses = np.rint(self._travel * PULSES_PER_M).astype(np.int64)
        for index, program in self._programs.items():
            readings = " ".join(repr(float(v)) for v in raw[index])
            line = f"SENSE {step} {pulses[index, 0]} {pulses[index, 1]} {readings}"
            try:
                program.connection.setblocking(True)
                program.send(line)
                program.connection.setblocking(False)
            except OSError as error:
                raise BridgeError(f"robot {self.names[index]}: its program is gone ({error})") from None
        waiting = set(self._programs)
        deadline = time.monotonic() + self.wait
        while waiting:
            left = deadline - time.monotonic()
            if left <= 0:
                names = ", ".join(self.names[i] for i in sorted(waiting))
                raise BridgeError(f"step {step}: no WHEELS from {names} within {self.wait:g} s")
            for key, _ in self._selector.select(timeout=left):
                index = key.data
                if index in waiting and self._answered(index, step):
                    waiting.discard(index)

    def _answered(self, index: int, step: int) -> bool:
        """Read robot ``index``'s program; True once its WHEELS line for ``step`` is in."""
        name = self.names[index]
        try:
            lines = self._programs[index].lines()
        except ValueError as error:
            raise BridgeError(f"robot {name}: {error}") from None
        if lines is None:
            raise BridgeError(f"robot {name}: its program disconnected at step {step}")
        for line in lines:
            words = line.split()
            try:
                if len(words) != 4 or words[0] != "WHEELS" or int(words[1]) != step:
                    raise ValueError
                left, right = float(words[2]), float(words[3])
            except ValueError:
                raise BridgeError(
                    f"robot {name}: expected 'WHEELS {step} <v_left> <v_right>', got {line[:80]!r}"
                ) from None
            if not (math.isfinite(left) and math.isfinite(right)):
                raise BridgeError(f"robot {name}: non-finite wheel speeds {line[:80]!r}")
            if self.speed_unit is not None:
                left, right = (round(v / self.speed_unit) * self.speed_unit for v in (left, right))
            self._remotes[index].action = (left, right)
            return True
        return False

    def close(self) -> None:
        """Close every connection and the listening socket."""
        for program in list(self._programs.values()):
            program.connection.close()
        self._programs.clear()
        self._listener.close()
        self._selector.close()
