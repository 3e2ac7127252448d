"""Schedules of Algorithm 1: the dynamic occlusion threshold R(T) and the exponential lr decay.

Both are pure functions of the training position, so a resumed run recomputes exactly the values
it would have had (nothing to restore but the step counter).
"""
from __future__ import annotations

import math
import statistics


class ScheduleError(ValueError):
    """A schedule parameter that cannot be used."""


def occlusion_threshold(t: float, t_max: float, tau: float = 0.7, tk_fraction: float = 0.2) -> float:
    """``R(T) = 1 - tau * min(T / T_k, 1)`` with ``T_k = tk_fraction * T_max`` (paper: 0.7, 0.2).

    R starts at 1 (no pixel dropped) and falls linearly to ``1 - tau`` at ``T_k``, then stays.
    ``t`` and ``t_max`` share one unit (epochs, as in the paper, or steps).
    """
    if t_max <= 0:
        raise ScheduleError(f"T_max must be positive, got {t_max}")
    if not 0.0 <= tau <= 1.0:
        raise ScheduleError(f"tau must lie in [0, 1], got {tau}")
    if not 0.0 < tk_fraction <= 1.0:
        raise ScheduleError(f"tk_fraction must lie in (0, 1], got {tk_fraction}")
    t_k = tk_fraction * t_max
    return 1.0 - tau * min(max(t, 0.0) / t_k, 1.0)


def learning_rate(step: int, total_steps: int, lr: float = 1e-4, final_ratio: float = 0.1) -> float:
    """Exponential decay ``lr * final_ratio ** (step / total_steps)``: ``lr`` at 0, ``lr * final_ratio`` at the end.

    Equivalent to a per-step factor ``gamma = final_ratio ** (1 / total_steps)`` (torch's
    ExponentialLR), but stated by where it ends so one setting fits any training length.
    """
    if total_steps <= 0:
        raise ScheduleError(f"total_steps must be positive, got {total_steps}")
    if not 0.0 < final_ratio <= 1.0:
        raise ScheduleError(f"lr final_ratio must lie in (0, 1], got {final_ratio}")
    return lr * math.exp(math.log(final_ratio) * min(step, total_steps) / total_steps)


def measured_step_seconds(step_seconds: list[float]) -> float:
    """Seconds per step from timed steps: the median of those after the first (a warm-up), or the
    one step there is."""
    if not step_seconds:
        raise ScheduleError("measuring the step time needs the duration of at least one step")
    return float(statistics.median(step_seconds[1:] if len(step_seconds) > 1 else step_seconds))


def replanned_steps(step: int, total_steps: int, step_seconds: list[float], seconds_left: float,
                    tolerance: float, max_steps: int | None = None) -> int | None:
    """The run's new length when the steps run at another speed than its plan assumed, else None.

    ``step_seconds``: the durations of this run's steps so far; :func:`measured_step_seconds`
    of them decides how many more fit in 95 % of ``seconds_left``.
    A new length within ``tolerance`` (a share of ``total_steps``) of the old is not worth the
    schedule's jump (R(T) and the lr are functions of step / total), so None; it is never below
    ``step + 1`` nor above ``max_steps``.
    """
    if tolerance < 0:
        raise ScheduleError(f"the re-planning tolerance must be >= 0, got {tolerance}")
    per_step = max(measured_step_seconds(step_seconds), 1e-9)
    steps = step + int(0.95 * max(seconds_left, 0.0) / per_step)
    if max_steps is not None:
        steps = min(steps, int(max_steps))
    steps = max(steps, step + 1)
    return None if abs(steps - total_steps) <= tolerance * total_steps else steps
