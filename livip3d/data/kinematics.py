"""Agent motion of the synthetic scenes: a kinematic bicycle model for vehicles, a noisy walk
for pedestrians, both with per-class speed, acceleration and yaw-rate limits.

Every agent is a point (the box centre) moving along its heading; its state is
``(x, y, yaw, speed)`` in a global frame (metres, radians, m/s). Vehicles (car, truck, bus,
trailer, motorcycle, bicycle) steer: the yaw rate is ``speed * tan(steer) / wheelbase``,
clipped to the class's yaw-rate limit and to a lateral acceleration of 3 m/s^2, while the
steering angle follows piecewise-constant targets (straight stretches, turns, small lane
corrections) at a bounded steering rate. Pedestrians have no steering: their yaw rate is a
piecewise-constant target plus white heading noise. Every agent tracks a piecewise-constant
target speed (cruising, stopping) through bounded acceleration and deceleration; parked
agents never move. Speeds are never negative (nobody reverses).

Simplifications: no collision avoidance or interaction between agents, no road network
(headings are drawn road-aligned by the scene builder, motion is free), the box centre stands
in for the rear axle of the bicycle model.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CLASS_NAMES", "Kinematics", "CLASS_KINEMATICS", "simulate"]

# The class order of docs/design.md §12.4: the label of a class is its index here.
CLASS_NAMES = ("car", "truck", "bus", "trailer", "motorcycle", "bicycle", "pedestrian")
PEDESTRIAN = CLASS_NAMES.index("pedestrian")

_MAX_LATERAL_ACCEL = 3.0  # m/s^2, comfortable cornering
_STEER_RATE = 0.5  # rad/s
_SPEED_TIME_CONSTANT = 1.5  # s, how fast a speed target is approached (before accel limits)
_HEADING_NOISE = 0.3  # rad/s, std of the pedestrian yaw-rate noise per step


@dataclass(frozen=True)
class Kinematics:
    """Motion limits and box size of one class.

    Attributes:
        max_speed: m/s, never exceeded.
        cruise_speed: (low, high) m/s, range of the speed targets of a moving agent.
        max_accel: m/s^2, largest speed increase rate.
        max_decel: m/s^2, largest speed decrease rate.
        max_yaw_rate: rad/s, never exceeded (per simulation step).
        wheelbase: m, of the bicycle model; 0 for pedestrians (no steering).
        max_steer: rad, largest steering angle (vehicles).
        parked_prob: share of agents of this class that stay still the whole scene.
        size: mean box size (w, l, h) in metres (nuScenes class means); agents vary by +-10 %.
    """

    max_speed: float
    cruise_speed: tuple[float, float]
    max_accel: float
    max_decel: float
    max_yaw_rate: float
    wheelbase: float
    max_steer: float
    parked_prob: float
    size: tuple[float, float, float]


CLASS_KINEMATICS: dict[str, Kinematics] = {
    "car": Kinematics(15.0, (4.0, 13.0), 3.0, 5.0, 0.8, 2.7, 0.55, 0.3, (1.95, 4.6, 1.73)),
    "truck": Kinematics(12.0, (3.0, 10.0), 1.5, 4.0, 0.5, 4.5, 0.5, 0.4, (2.5, 6.9, 2.8)),
    "bus": Kinematics(12.0, (3.0, 10.0), 1.2, 3.5, 0.45, 6.0, 0.5, 0.3, (2.9, 11.0, 3.5)),
    "trailer": Kinematics(10.0, (2.0, 8.0), 1.0, 3.0, 0.4, 7.0, 0.45, 0.6, (2.9, 12.3, 3.9)),
    "motorcycle": Kinematics(16.0, (4.0, 14.0), 4.0, 6.0, 1.0, 1.45, 0.6, 0.3, (0.77, 2.1, 1.47)),
    "bicycle": Kinematics(7.0, (2.5, 6.0), 1.5, 3.0, 1.2, 1.1, 0.7, 0.3, (0.6, 1.7, 1.3)),
    "pedestrian": Kinematics(2.0, (0.8, 1.8), 1.0, 2.0, 1.5, 0.0, 0.0, 0.2, (0.67, 0.73, 1.77)),
}


def _table(field: str) -> np.ndarray:
    return np.array([getattr(CLASS_KINEMATICS[name], field) for name in CLASS_NAMES], dtype=np.float64)


def simulate(
    rng: np.random.Generator,
    labels: np.ndarray,
    initial: np.ndarray,
    parked: np.ndarray,
    num_steps: int,
    dt: float,
) -> np.ndarray:
    """Roll the agents forward with their class's kinematics.

    Args:
        rng: random generator driving the manoeuvre changes and the heading noise.
        labels: (A,) int class indices into `CLASS_NAMES`.
        initial: (A, 3) float64 initial x, y (m) and yaw (rad).
        parked: (A,) bool, agents that stay still.
        num_steps: number of states S >= 1 to return (the first is `initial`).
        dt: step in seconds (the scenes use the LiDAR sweep interval, 0.05 s).

    Returns:
        (A, S, 4) float64 states x, y (m), yaw (rad, unwrapped), speed (m/s >= 0) at times
        ``0, dt, ..., (S - 1) dt``.
    """
    labels = np.asarray(labels, dtype=np.int64)
    count = len(labels)
    max_speed, max_accel, max_decel = _table("max_speed")[labels], _table("max_accel")[labels], _table("max_decel")[labels]
    max_yaw_rate, wheelbase, max_steer = _table("max_yaw_rate")[labels], _table("wheelbase")[labels], _table("max_steer")[labels]
    cruise = np.array([CLASS_KINEMATICS[name].cruise_speed for name in CLASS_NAMES])[labels]
    walker = labels == PEDESTRIAN
    moving = ~np.asarray(parked, dtype=bool)

    x, y, yaw = (np.array(initial[:, i], dtype=np.float64) for i in range(3))
    target_speed = np.where(moving, rng.uniform(cruise[:, 0], cruise[:, 1]), 0.0)
    speed = target_speed.copy()
    steer = np.zeros(count)
    target_turn = np.zeros(count)  # steering angle (vehicles) or yaw rate (pedestrians)
    turning = np.zeros(count, dtype=bool)
    next_change = rng.uniform(0.5, 4.0, size=count)  # s

    states = np.empty((count, num_steps, 4))
    for step in range(num_steps):
        states[:, step] = np.stack([x, y, yaw, speed], axis=1)
        t = step * dt
        change = np.flatnonzero((t >= next_change) & moving)
        if change.size:
            # A turn is always followed by a straight stretch, so agents do not circle.
            turn = ~turning[change] & (rng.random(change.size) < 0.35)
            side = rng.choice([-1.0, 1.0], size=change.size)
            strength = rng.uniform(0.4, 1.0, size=change.size)
            turn_size = np.where(walker[change], max_yaw_rate[change] * 0.6, max_steer[change])
            correction = rng.normal(0.0, 0.03, size=change.size) * np.where(walker[change], 3.0, 1.0)
            target_turn[change] = np.where(turn, side * strength * turn_size, correction)
            turning[change] = turn
            stop = rng.random(change.size) < 0.1
            cruise_speed = rng.uniform(cruise[change, 0], cruise[change, 1])
            target_speed[change] = np.where(stop & ~turn, 0.0, cruise_speed)
            next_change[change] = t + np.where(turn, rng.uniform(1.5, 3.5, change.size), rng.uniform(2.0, 5.0, change.size))
        noise = rng.normal(0.0, _HEADING_NOISE, size=count)
        if step == num_steps - 1:
            break

        accel = np.clip((target_speed - speed) / _SPEED_TIME_CONSTANT, -max_decel, max_accel)
        new_speed = np.clip(speed + accel * dt, 0.0, max_speed)
        steer += np.clip(target_turn - steer, -_STEER_RATE * dt, _STEER_RATE * dt)
        bicycle_rate = new_speed * np.tan(steer) / np.where(walker, 1.0, wheelbase)
        yaw_rate = np.where(walker, (target_turn + noise) * (new_speed > 0), bicycle_rate)
        limit = np.minimum(max_yaw_rate, np.where(walker, np.inf, _MAX_LATERAL_ACCEL / np.maximum(new_speed, 1e-3)))
        yaw_rate = np.clip(yaw_rate, -limit, limit)
        mid_yaw = yaw + 0.5 * yaw_rate * dt
        mean_speed = 0.5 * (speed + new_speed)
        x = x + mean_speed * np.cos(mid_yaw) * dt
        y = y + mean_speed * np.sin(mid_yaw) * dt
        yaw = yaw + yaw_rate * dt
        speed = new_speed
    return states
