"""The Khepera IV: geometry, limits and differential-drive kinematics in one place.

Defaults come from ``khepera_lab/model/data/khepera_iv.toml`` (K-Team user manual, ARGoS and Webots models;
sources in ``khepera_lab/model/data/README.md``).

Sign convention: counter-clockwise positive, so ``omega = (v_right - v_left) / L``. The paper writes
``omega = (v_L - v_R) / L``; that is the same law with the opposite sign of omega.
"""

from __future__ import annotations

import math
import tomllib
from functools import lru_cache
from importlib import resources

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

HARDWARE_MAX_WHEEL_SPEED = 0.813
"""Closed-loop wheel speed limit of the real robot in m/s (K-Team manual); no configuration may exceed it."""


@lru_cache(maxsize=1)
def calibration() -> dict:
    """The Khepera IV facts shipped with the package, as parsed TOML."""
    text = resources.files("khepera_lab.model.data").joinpath("khepera_iv.toml").read_text()
    return tomllib.loads(text)


def _default(section: str, key: str):
    return calibration()[section][key]


def _rim_acceleration() -> float:
    """Webots' wheel motor acceleration (rad/s²) times the wheel radius: m/s² at the rim."""
    return _default("wheels", "max_acceleration_rad_s2") * _default("wheels", "radius_m")


class KheperaIV(BaseModel):
    """Geometry and limits of one Khepera IV, validated.

    ``max_wheel_speed`` is the lab's saturation limit, which defaults to the paper's slow regime
    (0.1 m/s, twice Villela's V_max so that a turn at full linear speed still fits); the hardware's
    0.813 m/s is the ceiling.
    """

    # Chipmunk aborts the whole process on an infinite mass: every number is finite and physically sane.
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    body_radius: float = Field(default_factory=lambda: _default("body", "radius_m"), gt=0, le=0.5)
    body_height: float = Field(default_factory=lambda: _default("body", "height_m"), gt=0, le=1.0)
    mass: float = Field(default_factory=lambda: _default("body", "mass_kg"), ge=0.01, le=100.0, description="kg")
    wheel_radius: float = Field(default_factory=lambda: _default("wheels", "radius_m"), gt=0, le=0.5)
    axle_length: float = Field(default_factory=lambda: _default("wheels", "axle_length_m"), ge=1e-3)
    max_wheel_speed: float = Field(default=0.1, gt=0, le=HARDWARE_MAX_WHEEL_SPEED)
    ir_angles_deg: tuple[float, ...] = Field(default_factory=lambda: tuple(_default("ir", "angles_deg")))
    ir_mount_radius: float = Field(default_factory=lambda: _default("ir", "mount_radius_m"), gt=0)
    ir_range: float = Field(default_factory=lambda: _default("ir", "range_m"), gt=0, le=2.0)
    ir_max_reading: int = Field(default_factory=lambda: _default("ir", "max_reading"), gt=0, le=1_000_000)
    limit_acceleration: bool = False
    """Ramp each wheel towards its command at ``wheel_acceleration`` (off: wheels take a command at once,
    the ideal the paper and the shipped policies assume)."""
    wheel_acceleration: float = Field(
        default_factory=lambda: _rim_acceleration(),
        gt=0,
        le=100.0,
        description="the most a wheel's rim speed changes per second (m/s²); Webots' motor model by default",
    )

    @field_validator("ir_angles_deg")
    @classmethod
    def _eight_sensors(cls, angles: tuple[float, ...]) -> tuple[float, ...]:
        if len(angles) != 8:
            raise ValueError(f"a Khepera IV has 8 IR sensors, got {len(angles)} angles")
        return angles

    @model_validator(mode="after")
    def _geometry(self) -> KheperaIV:
        if self.axle_length >= 2 * self.body_radius:
            raise ValueError("axle_length must be smaller than the body diameter")
        if self.ir_mount_radius > self.body_radius:
            raise ValueError("ir_mount_radius must lie within the body")
        return self

    @property
    def moment(self) -> float:
        """Moment of inertia of a uniform disc of the body's mass and radius (kg·m²)."""
        return 0.5 * self.mass * self.body_radius**2

    @property
    def ir_angles_rad(self) -> tuple[float, ...]:
        return tuple(math.radians(a) for a in self.ir_angles_deg)


def wheels_to_unicycle(v_left: float, v_right: float, axle_length: float) -> tuple[float, float]:
    """Wheel speeds (m/s) to linear speed v (m/s) and angular speed omega (rad/s, CCW positive)."""
    return 0.5 * (v_left + v_right), (v_right - v_left) / axle_length


def unicycle_to_wheels(v: float, omega: float, axle_length: float) -> tuple[float, float]:
    """Linear and angular speed to (v_left, v_right): v ∓ omega·L/2 (paper §2.2 with CCW omega)."""
    half = 0.5 * omega * axle_length
    return v - half, v + half


def saturate_wheels(v_left: float, v_right: float, limit: float) -> tuple[float, float]:
    """Clip each wheel to [-limit, limit], independently, as the motor controller does."""
    return (
        limit if v_left > limit else (-limit if v_left < -limit else v_left),
        limit if v_right > limit else (-limit if v_right < -limit else v_right),
    )


def wrap_angle(angle: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    wrapped = math.remainder(angle, math.tau)
    return math.pi if wrapped == -math.pi else wrapped


def unicycle_step(
    x: float, y: float, theta: float, v: float, omega: float, dt: float
) -> tuple[float, float, float]:
    """Exact unicycle motion for constant (v, omega) over dt: an arc, or a line when omega is 0."""
    if abs(omega) < 1e-12:
        return x + v * dt * math.cos(theta), y + v * dt * math.sin(theta), theta + omega * dt
    theta_end = theta + omega * dt
    radius = v / omega
    return (
        x + radius * (math.sin(theta_end) - math.sin(theta)),
        y - radius * (math.cos(theta_end) - math.cos(theta)),
        theta_end,
    )


def chord_velocity(theta: float, v: float, omega: float, dt: float) -> tuple[float, float]:
    """The constant velocity that moves a body along the chord of the exact unicycle arc over dt.

    A body that moves at this velocity while turning at omega ends exactly where the unicycle does.
    """
    half_turn = 0.5 * omega * dt
    scale = v if abs(half_turn) < 1e-9 else v * math.sin(half_turn) / half_turn
    heading = theta + half_turn
    return scale * math.cos(heading), scale * math.sin(heading)
