"""Exponential control barrier rows on a joint's soft range, shared by the knee-and-ankle QP
(``knee_ankle_id_clf_qp``, where they were first built: docs/decisions/knee-ankle.md, "Third
session") and the knee QP family's ``position_barrier`` option (``id_clf_qp``,
docs/decisions/control.md, "Soft-range barrier on the knee QP"): one derivation of the gains."""

from __future__ import annotations

import math

import numpy as np

from framework.config.device import DeviceSpec
from framework.gait import Gait
from framework.limits import JointLimits
from framework.model import NQ, DeviceModel
from framework.signals import Domain


class JointBarrier:
    """Exponential control barrier rows on one joint's soft range (Nguyen and Sreenath 2016;
    the CBF-QP of Ames et al. 2017, 2019), for h = q - q_min and h = q_max - q; each bound is
    one row linear in the QP's qdd.

    Order 2: hdd + k1 hd + k0 h >= 0, critically damped (k1 = 2 w, k0 = w^2) at
    ``w = sqrt(rate / (inertia * speed))``: a row that starts to bind at zero acceleration
    asks for a jerk of w^2 v and the drive gives at most its slew over the joint's inertia.
    Order 3: the acceleration is the state the slew window moves, h^(3) + k2 hdd + k1 hd +
    k0 h >= 0 with the jerk over one tick from the previous tick's qdd, triple pole (k2 = 3 w,
    k1 = 3 w^2, k0 = w^3) at ``w = sqrt(rate / (3 inertia speed))`` (jerk k1 v at binding).
    ``speed`` is the gait's top desired speed of the joint (docs/decisions/knee-ankle.md,
    "Third session").
    """

    def __init__(self, q_min: float, q_max: float, rate_nm_s: float, inertia_kgm2: float, speed_rad_s: float,
                 order: int = 2, dt_s: float = 1.0 / 166.0) -> None:
        if not q_min < q_max:
            raise ValueError(f"soft range [{q_min}, {q_max}] rad is empty")
        if not (rate_nm_s > 0.0 and inertia_kgm2 > 0.0 and speed_rad_s > 0.0):
            raise ValueError(f"barrier bandwidth needs a positive slew ({rate_nm_s} N m/s), inertia "
                             f"({inertia_kgm2} kg m^2) and gait speed ({speed_rad_s} rad/s)")
        if order not in (2, 3) or not dt_s > 0.0:
            raise ValueError(f"barrier order must be 2 or 3 and the tick positive (got {order}, {dt_s} s)")
        self.q_min, self.q_max, self.order, self.dt_s = q_min, q_max, order, dt_s
        jerk = rate_nm_s / inertia_kgm2
        if order == 2:
            self.omega = math.sqrt(jerk / speed_rad_s)
            self.k2, self.k1, self.k0 = 0.0, 2.0 * self.omega, self.omega ** 2
        else:
            self.omega = math.sqrt(jerk / (3.0 * speed_rad_s))
            self.k2, self.k1, self.k0 = 3.0 * self.omega, 3.0 * self.omega ** 2, self.omega ** 3

    def qdd_bounds(self, q: float, qd: float, qdd_prev: float = 0.0) -> tuple[float, float]:
        """(lowest, highest) qdd the two rows allow at (q, qd) (order 3: and last tick's qdd)."""
        low = -self.k0 * (q - self.q_min) - self.k1 * qd
        high = self.k0 * (self.q_max - q) - self.k1 * qd
        if self.order == 3:
            inv = 1.0 / self.dt_s
            scale = 1.0 / (inv + self.k2)
            low, high = (low + qdd_prev * inv) * scale, (high + qdd_prev * inv) * scale
        return low, high


def gait_top_speed(gait: Gait, joint: str, samples: int = 2001) -> float:
    """The gait file's top desired speed of ``joint`` [rad/s] over both domains at their
    nominal durations (tau sampled on ``samples`` points)."""
    ph = gait.phase
    top = 0.0
    for domain, duration in ((Domain.STANCE, ph.stance_duration_s), (Domain.NON_STANCE, ph.non_stance_duration_s)):
        curve = gait.curve(domain, joint)
        top = max(top, max(abs(curve.evaluate(float(t))[1]) for t in np.linspace(0.0, 1.0, samples)) / duration)
    return top


def soft_range_barrier(device: DeviceSpec, include_armature: bool, limits: JointLimits, gait: Gait,
                       joint: str, index: int, order: int, rate_hz: float) -> JointBarrier:
    """The barrier on ``joint``'s soft range as both QPs build it: the safety layer's range and
    slew, the model's inertia of the joint (the controller's armature choice) at q = 0 and the
    gait file's top desired speed."""
    at_zero = DeviceModel(device, include_armature=include_armature)
    at_zero.compute(np.zeros(NQ), np.zeros(NQ))
    return JointBarrier(limits.position_min_rad, limits.position_max_rad, limits.rate_nm_s,
                        float(at_zero.D[index, index]), gait_top_speed(gait, joint), order, 1.0 / rate_hz)


__all__ = ["JointBarrier", "gait_top_speed", "soft_range_barrier"]
