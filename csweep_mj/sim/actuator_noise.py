"""Seeded actuator noise of the house robot's drives, as the paper's Gazebo actions had.

The paper's Gazebo actions "are noisy; the same action can take varying amounts of time to
execute, and actions sometimes fail, causing the robot to stop midway". Two independent effects
model this, each drawn afresh for every drive:

* **Wheel-speed noise.** Each wheel turns at its commanded speed times ``1 + e``, with ``e`` a
  first-order Gauss-Markov (Ornstein-Uhlenbeck) process per wheel: stationary standard deviation
  ``wheel_speed_noise``, correlation time ``correlation_s``, updated every control period and
  drawn from its stationary law at the start of each drive. This is the actuator-error model of
  robotics simulators (a slowly wandering bias, not white noise): white noise at 10 Hz would be
  filtered out by the robot's inertia and leave every drive's duration the same, while a bias
  correlated over seconds makes the robot run slow or fast and veer (the wheels err
  independently), so the closed-loop controller corrects and the drive's duration varies. An
  infinite correlation time gives one constant factor per wheel and drive (a miscalibrated
  drive). Factors are clipped at 0: a wheel never turns against its command.
* **Stopping midway.** With probability ``stop_prob`` a drive is doomed: a fraction ``f`` of the
  path is drawn uniformly in [0, 1) and the robot stops once it has covered that fraction (once
  its remaining path is at most ``(1 - f)`` of the path's length).

The generator is the caller's (the house derives it from its reset seed). Noise that is off draws
nothing.
"""

from __future__ import annotations

import math

import numpy as np


class ActuatorNoise:
    """Draws the noise of each drive from a seeded generator.

    Args:
        rng: the generator of every draw.
        wheel_speed_noise: stationary relative standard deviation of each wheel's speed (>= 0).
        correlation_s: correlation time of the wheel-speed error (> 0; ``inf``: constant per
            drive).
        control_period_s: seconds between two wheel commands.
        stop_prob: chance that a drive stops midway (in [0, 1]).
    """

    def __init__(
        self,
        rng: np.random.Generator,
        *,
        wheel_speed_noise: float,
        correlation_s: float,
        control_period_s: float,
        stop_prob: float,
    ) -> None:
        self._rng = rng
        self._sigma = float(wheel_speed_noise)
        self._stop_prob = float(stop_prob)
        self._decay = math.exp(-control_period_s / correlation_s)
        self._innovation = self._sigma * math.sqrt(1.0 - self._decay * self._decay)
        self._error = np.zeros(2)

    def start_drive(self, path_length_m: float) -> float | None:
        """Draws a new drive's noise.

        Args:
            path_length_m: length of the path the drive follows.

        Returns:
            The remaining path length in metres at which the drive stops, or None when it does
            not stop midway.
        """
        stop_remaining_m = None
        if self._stop_prob > 0 and self._rng.random() < self._stop_prob:
            covered = self._rng.random()  # the fraction of the path covered when it stops
            stop_remaining_m = (1.0 - covered) * path_length_m
        if self._sigma > 0:
            self._error = self._sigma * self._rng.standard_normal(2)
        return stop_remaining_m

    def drive_error(self) -> float:
        """The drive's mean wheel-speed error in units of its spread, ``N(0, 1)`` as drawn by
        ``start_drive`` (0 without wheel noise): ``(e_left + e_right) / (sigma * sqrt(2))``."""
        if self._sigma == 0:
            return 0.0
        return float(self._error.sum() / (self._sigma * math.sqrt(2.0)))

    def wheel_factors(self) -> tuple[float, float]:
        """The factors on the (left, right) commanded wheel speeds for the next control period."""
        if self._sigma == 0:
            return 1.0, 1.0
        factors = np.maximum(1.0 + self._error, 0.0)
        if self._innovation > 0:
            shock = self._rng.standard_normal(2)
            self._error = self._decay * self._error + self._innovation * shock
        return float(factors[0]), float(factors[1])
