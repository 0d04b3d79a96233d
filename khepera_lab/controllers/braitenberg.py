"""Braitenberg obstacle avoidance: a layer after any position controller (paper §2.3, SPEC §3).

With closeness c_i = 1 - s_i/range (s_i the distance sensor i measures, ``range`` when it sees nothing):
when the front sensor sees something, the left wheel gets V·(5·c_FL + 3·c_F + 2·c_FR) added and the right
wheel the same subtracted; otherwise each side turns the robot away from what it sees, with weight 6 for
the side sensor and 4 for the diagonal one, each only where that sensor's distance exceeds
``min_side_distance`` (the authors' code, as data). With nothing in range the output equals the input.

Two modes (``BraitenbergConfig.mode``): ``add`` adds the turns to the position controller's speeds;
``override`` replaces them, while something is seen *ahead* (front-left, front or front-right sensor),
by ``speed_scale`` on both wheels plus the turns; with ``hold_time`` > 0 the robot keeps driving
straight at ``speed_scale`` that long after its last detection ahead. Something seen only beside the
robot (a neighbour driving alongside) gets the additive turn and starts no hold: it does not block the
way, and letting it re-trigger the hold kept a leader driving past its target for tens of seconds.
"""

from __future__ import annotations

from khepera_lab.model.scenario import BraitenbergConfig

# Sensor order of the firmware (khepera_iv.toml): back-left, left, front-left, front, front-right,
# right, back-right, back.
LEFT, FRONT_LEFT, FRONT, FRONT_RIGHT, RIGHT = 1, 2, 3, 4, 5


class BraitenbergLayer:
    """The avoidance layer of one simulation; remembers per robot when it last saw something."""

    def __init__(self, config: BraitenbergConfig, speed_scale: float) -> None:
        self.config = config
        self.speed_scale = speed_scale
        self.sensing_range = config.sensing_range
        self._last_seen: dict[int, float] = {}

    def closeness(self, distance: float) -> float:
        """0 at or beyond the sensing range, 1 at contact."""
        if distance >= self.sensing_range:
            return 0.0
        return 1.0 - max(distance, 0.0) / self.sensing_range

    def sees_anything(self, distances) -> bool:
        limit = self.sensing_range
        return any(distances[k] < limit for k in (LEFT, FRONT_LEFT, FRONT, FRONT_RIGHT, RIGHT))

    def sees_ahead(self, distances) -> bool:
        limit = self.sensing_range
        return any(distances[k] < limit for k in (FRONT_LEFT, FRONT, FRONT_RIGHT))

    def apply(
        self, v_left: float, v_right: float, distances, robot: int = 0, time: float = 0.0
    ) -> tuple[float, float]:
        """Wheel speeds after avoidance, from the 8 sensed distances of robot ``robot`` at ``time`` (s)."""
        cfg = self.config
        if not self.sees_anything(distances):
            last = self._last_seen.get(robot)
            if cfg.hold_time > 0 and last is not None and time - last < cfg.hold_time - 1e-9:
                return self.speed_scale, self.speed_scale
            return v_left, v_right
        if cfg.mode == "override" and self.sees_ahead(distances):
            self._last_seen[robot] = time
            v_left = v_right = self.speed_scale
        elif cfg.mode == "add":
            self._last_seen[robot] = time
        return self._turn_away(v_left, v_right, distances)

    def _turn_away(self, v_left: float, v_right: float, distances) -> tuple[float, float]:
        c = self.closeness
        scale = self.speed_scale
        cfg = self.config
        if distances[FRONT] < self.sensing_range:
            w_fl, w_f, w_fr = cfg.front_weights
            turn = scale * (
                w_fl * c(distances[FRONT_LEFT]) + w_f * c(distances[FRONT]) + w_fr * c(distances[FRONT_RIGHT])
            )
            return v_left + turn, v_right - turn
        floor = cfg.min_side_distance

        def term(index: int, weight: float) -> float:
            return weight * c(distances[index]) if distances[index] > floor else 0.0

        away_from_left = scale * (term(LEFT, cfg.side_weight) + term(FRONT_LEFT, cfg.diagonal_weight))
        away_from_right = scale * (term(RIGHT, cfg.side_weight) + term(FRONT_RIGHT, cfg.diagonal_weight))
        turn = away_from_left - away_from_right
        return v_left + turn, v_right - turn
