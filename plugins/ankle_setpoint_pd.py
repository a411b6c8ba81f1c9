"""``ankle_setpoint_pd``: the paper's ankle controller, a PD whose set-point
varies with domain and phase.

The set-point is the gait file's ankle curve for the current domain at the
current phase (plus a per-domain offset); no velocity feed-forward (a set-point
controller, not a trajectory tracker), per-domain gains.

Swing gains default to a critically damped second-order response of the ankle's
own inertia (reflected rotor inertia plus the foot about the ankle axis, from the
device file) at a bandwidth: kp = J w^2, kd = 2 J w. The previous fixed swing
gains (kp 40, kd 1.5 on J = 0.38 kg m^2) were damped at zeta 0.19: the foot
overshot to 68 deg toe-down in swing and the toe scuffed at mid-swing.

In stance the foot is on the ground and the ankle carries the body, so the
foot's inertia says nothing about the stance gains, and a set-point equal to the
gait's angle cannot produce the late-stance plantarflexor moment at that angle
(the load pushed the ankle 0.12 rad past it, into the joint limit, every
stride). The default stance law ``quasi_stiffness`` is the human ankle's own
impedance where it was measured (docs/decisions/walking.md, "Consistent limits",
second and sixth pass): from foot flat (the onset of controlled dorsiflexion, the
stance curve's minimum after heel strike) the published per-kg human stiffness and
damping times the subject's mass about that angle, the spring's angle of zero
moment, so the ankle sits at theta_0 + M / K under the moment M the walk puts on
it; from heel strike to foot flat (loading response, where the published values
were not measured) the bandwidth gains on the gait's angle (``loading_gains``).
``stance_law: bandwidth`` keeps the previous law: the foot-inertia gains on the
gait's angle throughout stance.

The swing curve's first part is the human's pre-swing push-off (plantarflexion to
-0.23 rad, done with the toe on the ground, rolling over the MTP joint). The rigid
plate foot has left the ground at the detected lift-off; plantarflexing it in the air
turns its toe into the ground. ``swing_setpoint: rigid_foot`` (default) holds the angle
the foot left the ground at until the curve, past its minimum, dorsiflexes back up to it
(walking.md, "Consistent limits, fifth pass"); ``gait`` follows the curve throughout.
``ground_bound`` (default on) keeps the stance torque to what the measured ground load
can react with the foot in equilibrium (the load's normal force at the sole's heel or
toe edge): no push-off moment against a foot the load has left. The insole is an
optional input: ``needs`` lists only what the law cannot run without, so a dead insole
(the estimate's ground load not finite) turns the bound off rather than sending the ankle
to its fallback.

Together these are the defaults since the sixth pass: the ankle stays inside its soft
limit and the safety layer takes no action in normal walking on the four terrains.
"""

from __future__ import annotations

import math
from typing import ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from framework.config.base import StrictModel, bounded
from framework.config.device import DeviceSpec
from framework.controller import ControlInputs, Controller, ControllerContext
from framework.gait import Gait
from framework.limits import JointLimits
from framework.model import ANKLE_INDEX
from framework.signals import ControllerOutput, Domain, EstimatedState
from plugins.trajectory_pd import gait_from_context

#: Human ankle stance stiffness and damping per kg of body mass, the largest means measured by
#: perturbation in walking ("Estimation of the two degrees-of-freedom time-varying impedance of
#: the human ankle", ASME J. Med. Devices 12(1) 011010: 5.43 N m/rad/kg at 31 % and 0.080
#: N m s/rad/kg at 38 % of stance, on the combined plantarflexion-inversion axis; authors
#: Ficanha, Rastgaar et al. and year 2018 [verify]).
HUMAN_ANKLE_STIFFNESS_NM_RAD_KG = 5.43
HUMAN_ANKLE_DAMPING_NM_S_RAD_KG = 0.080


class AnkleSetpointPDConfig(StrictModel):
    stance_law: Literal["quasi_stiffness", "bandwidth"] = Field(
        "quasi_stiffness", description="stance gains and set-point: human ankle impedance about the angle at "
        "the onset of controlled dorsiflexion (quasi_stiffness), or the gait's angle with foot-inertia "
        "bandwidth gains (bandwidth, the previous law)")
    stance_stiffness_nm_rad_kg: float = bounded(HUMAN_ANKLE_STIFFNESS_NM_RAD_KG, ge=0.0, le=20.0,
                                                description="quasi_stiffness: stance stiffness per kg body mass")
    stance_damping_nm_s_rad_kg: float = bounded(HUMAN_ANKLE_DAMPING_NM_S_RAD_KG, ge=0.0, le=1.0,
                                                description="quasi_stiffness: stance damping per kg body mass")
    loading_gains: Literal["bandwidth", "stance_law"] = Field(
        "bandwidth", description="quasi_stiffness: gains from heel strike to foot flat (the onset of "
        "controlled dorsiflexion). bandwidth: the bandwidth law's (the published impedance was measured "
        "in controlled dorsiflexion, not in loading response); stance_law: the quasi-stiffness gains "
        "from heel strike on")
    swing_setpoint: Literal["rigid_foot", "gait"] = Field(
        "rigid_foot", description="rigid_foot: after lift-off hold the angle the foot left the ground at "
        "until the swing curve, past its minimum, dorsiflexes back to it (no pre-swing plantarflexion "
        "in the air); gait: the swing curve throughout")
    ground_bound: bool = Field(
        True, description="stance torque within [-Fz toe_x, -Fz heel_x] (the measured insole normal force "
        "at the sole's toe / heel contact point, device file): the moment the ground can react")
    bandwidth_stance_rad_s: float = bounded(25.0, ge=1.0, le=200.0,
                                            description="bandwidth law: stance gains critically damped at this rate")
    bandwidth_swing_rad_s: float = bounded(20.0, ge=1.0, le=200.0,
                                           description="default swing gains: critically damped at this rate")
    kp_stance_nm_rad: float | None = Field(None, ge=0.0, le=3000.0,
                                           description="None: the stance law's (K per kg x mass, or J w^2)")
    kd_stance_nm_s_rad: float | None = Field(None, ge=0.0, le=200.0,
                                             description="None: the stance law's (B per kg x mass, or 2 J w)")
    kp_swing_nm_rad: float | None = Field(None, ge=0.0, le=3000.0, description="None: J w^2")
    kd_swing_nm_s_rad: float | None = Field(None, ge=0.0, le=200.0, description="None: 2 J w")
    offset_stance_rad: float = bounded(0.0, ge=-0.3, le=0.3)
    offset_swing_rad: float = bounded(0.0, ge=-0.3, le=0.3)
    plan_within_limits: bool = Field(True, description=(
        "saturate the command to this tick's window of the safety layer's limits (peak, and the slew "
        "from the torque written last tick; framework/limits.py), as an actuator-limited PD does"))

    @model_validator(mode="after")
    def _law_fields_match_the_law(self) -> AnkleSetpointPDConfig:
        # a setting of the law not in use would be silently ignored: say so instead
        other = (({"bandwidth_stance_rad_s"} if self.loading_gains == "stance_law" else set())
                 if self.stance_law == "quasi_stiffness" else
                 {"stance_stiffness_nm_rad_kg", "stance_damping_nm_s_rad_kg", "loading_gains"})
        ignored = sorted(other & self.model_fields_set)
        if ignored:
            raise ValueError(f"{', '.join(ignored)} has no effect with stance_law '{self.stance_law}'")
        return self


class AnkleSetpointPD(Controller[AnkleSetpointPDConfig]):
    Config: ClassVar[type[StrictModel]] = AnkleSetpointPDConfig
    # the insole feeds ground_bound only and is optional (module docstring)
    needs: ClassVar[frozenset[str]] = frozenset({"joints"})

    def __init__(self, config: AnkleSetpointPDConfig, slot: str) -> None:
        super().__init__(config, slot)
        self.gait: Gait | None = None
        self.gains_stance = (0.0, 0.0)
        #: gains from heel strike to ``hold_from_tau`` (the stance gains unless loading_gains: bandwidth)
        self.gains_loading = (0.0, 0.0)
        self.gains_swing = (0.0, 0.0)
        #: quasi_stiffness: the stance set-point is held at ``hold_rad`` from ``hold_from_tau``
        #: (onset of controlled dorsiflexion) to ``peak_tau`` (peak dorsiflexion, ``peak_rad``)
        self.hold_from_tau = math.inf
        self.hold_rad = 0.0
        self.peak_tau = 1.0
        self.peak_rad = 0.0
        #: rigid_foot swing: the swing curve sampled from its minimum on (the pre-swing
        #: plantarflexion ends there), its peak after it, and the hold of the current swing
        self._rejoin_taus = np.zeros(0)
        self._rejoin_values = np.zeros(0)
        self.swing_peak_rad = math.inf
        self.swing_hold_rad = -math.inf
        self.swing_rejoin_tau = -math.inf
        self._last_domain: Domain | None = None
        self.limits: JointLimits | None = None
        self.heel_x_m, self.toe_x_m = 0.0, 0.0

    def commanded_joints(self) -> tuple[str, ...]:
        return ("ankle",)

    def configure(self, context: ControllerContext) -> None:
        self.gait = gait_from_context(context, "ankle_setpoint_pd")
        self.limits = context.limits.get("ankle") if self.config.plan_within_limits else None
        j = ankle_inertia(context.device)
        p = self.config
        if p.stance_law == "quasi_stiffness":
            mass = context.subject.mass_kg
            self.gains_stance = (p.stance_stiffness_nm_rad_kg * mass if p.kp_stance_nm_rad is None
                                 else p.kp_stance_nm_rad,
                                 p.stance_damping_nm_s_rad_kg * mass if p.kd_stance_nm_s_rad is None
                                 else p.kd_stance_nm_s_rad)
            self.hold_from_tau, self.hold_rad = controlled_dorsiflexion_onset(self.gait)
            self.peak_tau, self.peak_rad = peak_dorsiflexion(self.gait, self.hold_from_tau)
        else:
            self.gains_stance = _gains(j, p.bandwidth_stance_rad_s, p.kp_stance_nm_rad, p.kd_stance_nm_s_rad)
            self.hold_from_tau = math.inf
        self.gains_loading = (_gains(j, p.bandwidth_stance_rad_s, None, None)
                              if p.stance_law == "quasi_stiffness" and p.loading_gains == "bandwidth"
                              else self.gains_stance)
        self.gains_swing = _gains(j, p.bandwidth_swing_rad_s, p.kp_swing_nm_rad, p.kd_swing_nm_s_rad)
        self.heel_x_m, self.toe_x_m = context.device.foot.heel_x_m, context.device.foot.toe_x_m
        swing = self.gait.curve(Domain.NON_STANCE, "ankle")
        taus = np.linspace(0.0, 1.0, 2001)
        values = np.array([swing.value(float(t)) for t in taus])
        i_min = int(np.argmin(values))
        self._rejoin_taus, self._rejoin_values = taus[i_min:], values[i_min:]
        self.swing_peak_rad = float(values[i_min:].max())
        self._release_swing_hold()

    def activate(self, state: EstimatedState) -> None:
        # taking over mid-swing: no lift-off seen, so no angle to hold
        self._release_swing_hold()
        self._last_domain = state.domain

    def _release_swing_hold(self) -> None:
        self.swing_hold_rad, self.swing_rejoin_tau = -math.inf, -math.inf

    def lift_off(self, ankle_rad: float) -> None:
        """The foot left the ground at ``ankle_rad``: hold it (no more dorsiflexed than the
        swing curve's peak after its minimum, so the curve is always rejoined) until the curve,
        past its minimum, dorsiflexes back up to it."""
        hold = min(ankle_rad, self.swing_peak_rad)
        reached = np.nonzero(self._rejoin_values >= hold)[0]
        self.swing_hold_rad = hold
        self.swing_rejoin_tau = float(self._rejoin_taus[reached[0]]) if len(reached) else -math.inf

    def setpoint(self, domain: Domain, tau: float) -> float:
        assert self.gait is not None
        p = self.config
        curve = self.gait.curve(domain, "ankle")
        if domain != Domain.STANCE:
            value = curve.value(tau)
            if tau < self.swing_rejoin_tau:
                value = max(value, self.swing_hold_rad)
            return value + p.offset_swing_rad
        if tau < self.hold_from_tau:
            return curve.value(tau) + p.offset_stance_rad
        if tau < self.peak_tau:  # controlled dorsiflexion: the spring's angle of zero moment
            return self.hold_rad + p.offset_stance_rad
        # push-off: the modelled moment K (peak - hold) falls linearly to zero at lift-off,
        # so the set-point returns to the gait's angle there (the swing curve's first value)
        s = (tau - self.peak_tau) / (1.0 - self.peak_tau) if self.peak_tau < 1.0 else 1.0
        return curve.value(tau) - (1.0 - min(s, 1.0)) * (self.peak_rad - self.hold_rad) + p.offset_stance_rad

    def update(self, inputs: ControlInputs) -> ControllerOutput:
        st = inputs.state
        if self.gait is None or not st.valid:
            # the domain sequence is unknown across the gap: no lift-off is inferred after it
            self._last_domain = None
            return ControllerOutput({"ankle": math.nan}, ok=False,
                                    reason="not configured" if self.gait is None else st.reason)
        if (st.domain != Domain.STANCE and self._last_domain == Domain.STANCE
                and self.config.swing_setpoint == "rigid_foot"):
            self.lift_off(float(st.q[ANKLE_INDEX]))
        elif st.domain == Domain.STANCE:
            self._release_swing_hold()
        self._last_domain = st.domain
        if st.domain != Domain.STANCE:
            kp, kd = self.gains_swing
        else:
            kp, kd = self.gains_loading if st.phase < self.hold_from_tau else self.gains_stance
        target = self.setpoint(st.domain, st.phase)
        # damping on the joint velocity, not the set-point's rate: following the swing curve's
        # rate (-3 rad/s after lift-off) plantarflexed the foot into toe scuffs (walking.md)
        tau = kp * (target - float(st.q[ANKLE_INDEX])) - kd * float(st.qd[ANKLE_INDEX])
        if self.config.ground_bound and st.domain == Domain.STANCE:
            tau = self.ground_reaction_bound(tau, float(st.ground[1]))
        if self.limits is not None:
            tau = self.limits.shape(tau, inputs.applied_nm.get("ankle"))
        return ControllerOutput({"ankle": tau}, desired_rad={"ankle": target},
                                desired_vel_rad_s={"ankle": 0.0})


    def ground_reaction_bound(self, tau: float, fz: float) -> float:
        """``tau`` kept to the ankle moments the ground load ``fz`` can react, the foot in
        equilibrium with the load's centre of pressure between heel and toe: -fz x_cop for x_cop
        in [heel_x, toe_x]. Not finite (no insole): unbounded."""
        if not math.isfinite(fz):
            return tau
        load = max(fz, 0.0)
        return min(max(tau, -load * self.toe_x_m), -load * self.heel_x_m)


def ankle_inertia(device: DeviceSpec) -> float:
    """Pitch inertia the ankle drive moves: reflected rotor inertia plus the foot about the axis."""
    foot = device.links.foot
    cx, cz = foot.com_m
    return device.joints.ankle.reflected_inertia_kgm2 + foot.inertia_kgm2 + foot.mass_kg * (cx * cx + cz * cz)


def controlled_dorsiflexion_onset(gait: Gait, search_to: float = 0.5) -> tuple[float, float]:
    """(tau, angle) of the stance ankle curve's minimum after heel strike: foot flat, where
    the controlled plantarflexion of loading ends and controlled dorsiflexion begins.

    Searched over the first half of stance only: push-off plantarflexion at the end of the
    domain is another minimum, not this one."""
    curve = gait.curve(Domain.STANCE, "ankle")
    taus = np.linspace(0.0, search_to, 2001)
    values = np.array([curve.value(float(t)) for t in taus])
    i = int(np.argmin(values))
    if i == len(taus) - 1:
        raise ValueError(f"the gait's stance ankle curve falls over the whole first {search_to:.0%} of stance: "
                         "no onset of controlled dorsiflexion to hold the set-point at (use stance_law: bandwidth)")
    if i == 0:
        # a flat-foot gait (the HZD optimiser's) rises from the strike: no loading response, so
        # the law would hold the strike angle through the whole stance (optgait: 0.25-0.37 rad
        # stance error against 0.08-0.12 with the bandwidth law)
        raise ValueError("the gait's stance ankle curve rises from heel strike: no loading-response "
                         "plantarflexion, so no onset of controlled dorsiflexion to hold the set-point at "
                         "(use stance_law: bandwidth)")
    return float(taus[i]), float(values[i])


def peak_dorsiflexion(gait: Gait, after_tau: float) -> tuple[float, float]:
    """(tau, angle) of the stance ankle curve's maximum after ``after_tau``: the end of
    controlled dorsiflexion, where push-off starts."""
    curve = gait.curve(Domain.STANCE, "ankle")
    taus = np.linspace(after_tau, 1.0, 2001)
    values = np.array([curve.value(float(t)) for t in taus])
    i = int(np.argmax(values))
    return float(taus[i]), float(values[i])


def _gains(j: float, w: float, kp: float | None, kd: float | None) -> tuple[float, float]:
    return (j * w * w if kp is None else kp), (2.0 * j * w if kd is None else kd)
