"""The bipedal human (``sim.human.type: biped``, issue 15 item 3).

The human side of the paper's amputee-prosthesis biped simulated as a body: floating torso
(head-arms-trunk), intact hip / knee / ankle and foot, residual thigh. Segments are the
:class:`framework.gaitopt.body.PlanarTree` of the subject and device (Winter's table) with the
prosthesis subtree (socket, shank, foot) removed: those are the plant's. The residual thigh's
distal end (the ``socket`` frame of the tree) is tied to the prosthesis socket by the liner
spring-damper of :class:`hal.sim.human.InterfaceParams` (the scripted human's): the socket
wrench ``out`` is that coupling force, and its reaction acts on the thigh.

The body is integrated inside :meth:`BipedHuman.wrench` with the plant's scheme (semi-implicit
Euler, Pinocchio ``aba``): the call at ``t`` first advances the body from the previous call
with the previous coupling wrench (the one the plant used over that step), then computes the
new one from the prosthesis state handed in. The impulse on the prosthesis and on the body are
therefore equal and opposite over every step.

The intact foot touches the world's terrain through a few sole points (heel to toe) with the
terrain's contact law from :class:`hal.sim.human.HumanContext` (shoe in series with the
ground, Hunt-Crossley damping) and a bristle friction per point, like the prosthesis cells.

The controller (:class:`BipedController`) is SIMBICON-style (Yin, Loken & van de Panne 2007)
over the optimised gait: per-domain PD targets = the gait report's human joints at the
human's own phase (the gait's phase variable, its hip over the stance ankle, from its own
body state), the report's joint torques as feedforward,
torso pitch held in the world frame by the stance hip, the swing hip's target moved by the
hip's position and velocity error over the stance foot. It knows its own body state, the
terrain it sees, the socket load it feels and the prosthesis' ground load (which every human
gets); never the prosthesis controller. Gains by the criterion in docs/decisions/biped.md.

Second step (each a switch of :class:`BipedControllerConfig`, off since biped3): while the
intact foot carries load its leg's torques come from a whole-body QP (hal/sim/biped_wbc.py:
torso pitch, hip height and speed, sole held, friction cone, torque limits); both swing feet
are placed at the capture point (the gait's offset plus the extrapolated-CoM error); the
human waits (phase held, speed target 0) while the swinging prosthesis knee lags the gait's.

Third step (biped3, the default now, chosen by the re-comparison of every switch on the
fixed foot friction, docs/decisions/biped.md "Third step"): the PDs without the gait's torques
as feedforward, and the weight transferred onto the prosthesis before the trailing intact
leg starts its swing (``weight_transfer_fraction``). Rejected there and kept as switches:
the torso law only through a loaded leg, a stance-leg speed feedback, a push-off, a phase
held while the stance foot is in the air.

Fourth step (biped4, the default now; biped.md "Fourth step", judged on seeds 1-3 and 4-6):
the weight transfer ends only after the prosthesis has held half the weight through the
loading response (``weight_acceptance_fraction``), the released trailing leg has swing-side
gains (``preswing_gains``), and the gait's push-off torque acts on the trailing ankle
(``push_off``), and the residual hip extends against a prosthesis knee flexed beyond the
gait's (``hip_extension_nm_per_rad``, the scripted human's adaptation; adopted on a held-out
seed set). Rejected there and kept as switches: a speed push in the transfer, a time
floor on the phase, the prosthesis step bounded by the pendulum's orbital energy.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pinocchio as pin
from pydantic import Field

from framework.config.base import StrictModel
from framework.gaitopt.body import COORDINATES, IDX, NQ, PlanarTree, biped_segments
from framework.gaitopt.dynamics import pinocchio_tree
from framework.signals import FloatArray
from hal.sim.human import (
    GRAVITY,
    Human,
    HumanConfigError,
    HumanContext,
    InterfaceParams,
    spring_damper,
)

PROJECT_ROOT = Path(__file__).resolve().parents[2]

#: The human body's coordinates (the first seven of framework.gaitopt.body.COORDINATES).
HUMAN_COORDINATES: tuple[str, ...] = (
    "base_x", "base_z", "torso_pitch", "human_hip", "human_knee", "human_ankle", "residual_hip")
NH = len(HUMAN_COORDINATES)
#: Bodies and frames of the tree that belong to the prosthesis (the plant's), not the human.
PROSTHESIS_BODIES = frozenset({"socket", "prosthesis_shank", "prosthesis_foot"})
PROSTHESIS_JOINTS = frozenset({"prosthesis_knee", "prosthesis_ankle"})
#: Human (ground) contact: a foot strike / lift-off at these loads, as the world's prosthesis
#: contact (hal.sim.world CONTACT_ON_N / CONTACT_OFF_N).
CONTACT_ON_N = 30.0
CONTACT_OFF_N = 10.0
# Joint indices in the body's q (and v).
_HIP, _KNEE, _ANKLE, _RES = 3, 4, 5, 6


def human_tree(tree: PlanarTree) -> PlanarTree:
    """``tree`` without the prosthesis subtree: its joints, bodies and frames removed."""
    keep = [j for j in tree.joints if j.name not in PROSTHESIS_JOINTS]
    if [j.name for j in keep] != list(HUMAN_COORDINATES[3:]):
        raise ValueError(f"unexpected tree joints {[j.name for j in tree.joints]}")
    bodies = tuple((j, b) for j, b in tree.bodies if b.name not in PROSTHESIS_BODIES and j <= len(keep))
    frames = tuple(f for f in tree.frames if f.joint <= len(keep))
    return dataclasses.replace(tree, joints=tuple(keep), bodies=bodies, frames=frames)


def build_human_model(tree: PlanarTree, contact_x_m: FloatArray, sole_z_m: float,
                      gravity: float = GRAVITY) -> pin.Model:
    """The human tree as a pin.Model, built as framework.gaitopt.dynamics builds the whole
    biped (:func:`~framework.gaitopt.dynamics.pinocchio_tree`), plus one frame per foot
    contact point ``contact_i``."""
    model, ids = pinocchio_tree(tree, "biped_human", gravity)
    foot = tree.frame("human_sole").joint
    for k, x in enumerate(contact_x_m):
        placement = pin.SE3(np.eye(3), np.array([float(x), 0.0, sole_z_m]))
        model.addFrame(pin.Frame(f"contact_{k}", ids[foot], placement, pin.FrameType.OP_FRAME))
    if model.nq != NH:
        raise AssertionError(f"human model has nq={model.nq}; expected {NH}")
    return model


# ---------------------------------------------------------------------------- gait report
@dataclasses.dataclass(frozen=True)
class GaitDomain:
    """One domain of the optimised gait: samples over its own phase s in [0, 1]."""

    stance_foot: str
    s: FloatArray          # (n,)
    q: FloatArray          # (9, n)
    qd: FloatArray         # (9, n)
    torque: FloatArray     # (6, n): actuated order of the report
    duration_s: float
    #: (leg, point) held on the ground in this domain (a four-domain report's ``contacts``;
    #: empty for a two-domain report, whose stance foot is flat)
    contacts: tuple[tuple[str, str], ...] = ()
    #: both legs on the ground (a four-domain report's ``ph`` and ``pt``)
    double_support: bool = False

    def at(self, s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        s = min(max(s, 0.0), 1.0)
        g = self.s
        i = min(int(np.searchsorted(g, s, side="right")) - 1, g.size - 2)
        i = max(i, 0)
        w = (s - g[i]) / (g[i + 1] - g[i])
        return (self.q[:, i] * (1 - w) + self.q[:, i + 1] * w, self.qd[:, i] * (1 - w) + self.qd[:, i + 1] * w,
                self.torque[:, i] * (1 - w) + self.torque[:, i + 1] * w)


#: The four-domain (multi-contact) report's cycle (docs/decisions/gaitopt.md "Multi-contact
#: gait"): each domain's contacts as the optimiser holds them, and the leg whose ankle the
#: domain's phase is measured over (the leg that carries the body into the next single
#: support: the prosthesis from its heel strike, the human from its heel strike).
FOUR_DOMAINS: dict[str, tuple[tuple[tuple[str, str], ...], str]] = {
    "ph": ((("prosthesis", "heel"), ("human", "toe")), "prosthesis"),
    "ps": ((("prosthesis", "flat"),), "prosthesis"),
    "pt": ((("prosthesis", "toe"), ("human", "heel")), "human"),
    "hs": ((("human", "flat"),), "human"),
}
#: the four-domain cycle order (each domain ends in the next one)
FOUR_NEXT = {"ph": "ps", "ps": "pt", "pt": "hs", "hs": "ph"}


def load_gait_report(name: str) -> tuple[dict[str, GaitDomain], dict[str, Any]]:
    """The ``trajectory`` of a gait report (``configs/gaits/<name>.report.json`` or a path):
    its two domains ``ps`` (prosthesis stance) and ``hs`` (human stance), or the multi-contact
    report's four (``ph``, ``ps``, ``pt``, ``hs``: :data:`FOUR_DOMAINS`), and the report."""
    path = Path(name)
    if not path.is_file():
        path = PROJECT_ROOT / "configs" / "gaits" / f"{name}.report.json"
    if not path.is_file():
        raise HumanConfigError(f"sim.human.params.gait_report: no gait report '{name}' (looked at {path})")
    report = json.loads(path.read_text())
    traj = report.get("trajectory")
    keys = set(traj.get("domains", {})) if isinstance(traj, dict) and isinstance(traj.get("domains"), dict) else None
    if keys not in ({"ps", "hs"}, set(FOUR_DOMAINS)):
        raise HumanConfigError(f"gait report {path}: no 'trajectory' with domains ps and hs "
                               f"(or ph, ps, pt and hs); found {sorted(keys) if keys else None}")
    assert isinstance(traj, dict)
    if list(traj.get("coordinates", [])) != list(COORDINATES):
        raise HumanConfigError(f"gait report {path}: trajectory coordinates {traj.get('coordinates')} are not "
                               f"the biped's {list(COORDINATES)}")
    domains = {}
    four = keys == set(FOUR_DOMAINS)
    for key, d in traj["domains"].items():
        domains[key] = _gait_domain4(path, key, d) if four else _gait_domain(path, key, d)
    return domains, report


def _gait_domain(path: Path, key: str, d: Any, expected_foot: str | None = None) -> GaitDomain:
    """One checked domain of a report: a wrong or hand-edited file names what is wrong instead
    of failing later with an index error or NaN deep inside the walk."""
    where = f"gait report {path}, domain {key}"
    expected_foot = expected_foot or {"ps": "prosthesis", "hs": "human"}[key]
    try:
        t = np.asarray(d["t_s"], dtype=float)
        q, qd = np.asarray(d["q"], dtype=float), np.asarray(d["qd"], dtype=float)
        torque = np.asarray(d["torque_nm"], dtype=float)
        foot = d["stance_foot"]
    except (KeyError, TypeError, ValueError) as exc:
        raise HumanConfigError(f"{where}: missing or malformed field ({exc})") from exc
    n = t.size
    if foot != expected_foot:
        raise HumanConfigError(f"{where}: stance_foot is {foot!r}, expected {expected_foot!r}")
    if t.ndim != 1 or n < 2 or not np.all(np.diff(t) > 0.0):
        raise HumanConfigError(f"{where}: t_s must be at least 2 strictly increasing times")
    for name, arr, rows in (("q", q, NQ), ("qd", qd, NQ), ("torque_nm", torque, NQ - 3)):
        if arr.shape != (rows, n):
            raise HumanConfigError(f"{where}: {name} has shape {arr.shape}, expected ({rows}, {n})")
        if not np.all(np.isfinite(arr)):
            raise HumanConfigError(f"{where}: {name} holds non-finite values")
    duration = float(t[-1] - t[0])
    return GaitDomain(foot, (t - t[0]) / duration, q, qd, torque, duration)


def _gait_domain4(path: Path, key: str, d: Any) -> GaitDomain:
    """One checked domain of a four-domain report: its contacts must be the cycle's
    (:data:`FOUR_DOMAINS`); the stance foot (the phase's leg) follows from them."""
    contacts, foot = FOUR_DOMAINS[key]
    try:
        found = tuple(tuple(c) for c in d["contacts"])
    except (KeyError, TypeError) as exc:
        raise HumanConfigError(f"gait report {path}, domain {key}: missing or malformed field ({exc})") from exc
    if found != contacts:
        raise HumanConfigError(f"gait report {path}, domain {key}: contacts are {[list(c) for c in found]}, "
                               f"expected {[list(c) for c in contacts]}")
    dom = _gait_domain(path, key, {**d, "stance_foot": foot}, foot)
    return dataclasses.replace(dom, contacts=contacts, double_support=len(contacts) == 2)


# ---------------------------------------------------------------------------- config
class BipedControllerConfig(StrictModel):
    """The human's controller (docs/decisions/biped.md states the criterion behind each)."""

    enabled: bool = True
    #: Stand still: every joint held at the pose of the first step by its stance-domain PD
    #: (no feedforward, no phase); for standing checks.
    hold_pose: bool = False
    #: PD bandwidth of every joint, on the inertia it drives (criterion in biped.md).
    bandwidth_hz: float = Field(2.0, gt=0.0, le=10.0)
    damping_ratio: float = Field(1.0, gt=0.0, le=3.0)
    #: Stiffness floor: the weight moment of what a joint carries deflects it by at most this
    #: (~2 sd of stride-to-stride joint angles, Winter 1991) [verify].
    theta_tol_rad: float = Field(0.1, gt=0.0, le=1.0)
    #: Torso pitch (world frame) by the stance hip: the same criterion on the torso's
    #: inertia about the hip.
    torso_bandwidth_hz: float = Field(2.0, gt=0.0, le=10.0)
    #: SIMBICON balance feedback on the swing hip target (Yin et al. 2007, walking:
    #: c_d 0.5 rad/m, c_v 0.2 rad/(m/s)) [verify], on the error from the gait's values.
    c_d: float = Field(0.5, ge=0.0, le=3.0)
    c_v: float = Field(0.2, ge=0.0, le=3.0)
    #: The gait report's joint torques as feedforward (0: PD only; the default since biped3's
    #: re-comparison on the fixed contact, biped.md "Third step").
    feedforward: float = Field(0.0, ge=0.0, le=1.0)
    #: Torque limits: the gait report's (its options' N m/kg) times this factor; healthy
    #: isometric strength is about twice the walking demand (biped.md) [verify].
    torque_limit_factor: float = Field(2.0, ge=0.5, le=5.0)
    #: A switch to the other domain no earlier than this share of the domain.
    min_domain_fraction: float = Field(0.7, ge=0.0, le=1.0)
    #: The human's phase in a domain: "state" = the gait's phase variable (hip x over the
    #: stance ankle), "time" = time since the domain began over its duration.
    phase: Literal["state", "time"] = "state"
    #: State phase measured from where the step really began (s = 0 at each switch).
    normalise_step: bool = False
    #: Extra swing-foot clearance at mid-swing (biped.md): the liner compression and the
    #: prosthesis' stance sag (~1.5 cm measured) on top of the gait's 1.5 cm toe clearance.
    swing_clearance_m: float = Field(0.03, ge=0.0, le=0.1)
    #: Swing knee feedback on the foot clearance the person sees (lowest sole point over the
    #: ground vs the gait's plus the margin above).
    clearance_feedback: bool = False
    #: Trailing human leg loaded in early prosthesis stance: knee held at its toe-off angle.
    push_off_hold: bool = False
    #: The stance ankle tracks the gait's ankle angle with stance gains (else light PD + torque).
    stance_ankle_tracking: bool = True
    #: Intact swing leg (unloaded, prosthesis stance): hip and knee targets by inverse
    #: kinematics of the gait's ankle, forward of the hip as in the gait and at the gait's
    #: height above the terrain (biped.md, "Swing-foot placement").
    swing_ik: bool = False
    #: Vaulting: the intact stance ankle rises on the forefoot by about this much while the
    #: prosthesis swings (biped.md, "Vaulting"; Drevelle et al. 2014) [verify].
    vaulting_m: float = Field(0.0, ge=0.0, le=0.05)
    #: Foot placement (biped.md, "Capture-point foot placement"): "capture" places each swing
    #: ankle (the intact one by its hip and knee, the prosthesis one by the residual hip) at
    #: the gait's landing offset plus the error of the extrapolated centre of mass
    #: x + v / omega (Hof et al. 2005; Pratt et al. 2006, capture point; omega = sqrt(g / z)),
    #: ramped in over the swing; it replaces the SIMBICON thigh feedback (c_d, c_v unused).
    foot_placement: Literal["gait", "capture"] = "gait"
    #: Gain on the extrapolated-CoM error (1: the capture point itself).
    capture_gain: float = Field(1.0, ge=0.0, le=2.0)
    #: Hip-extension moment on the residual hip in prosthesis stance when the prosthesis knee
    #: is flexed beyond the gait's by more than the tolerance: the scripted human's adaptation
    #: (hal.sim.walker AdaptationConfig: 400 N m/rad, at most 1.0 N m/kg, tolerance 0.12 rad;
    #: Seroussi et al. 1996) [verify]. 0: off. The default since biped4's held-out check
    #: (biped.md, "A held-out check of hip extension").
    hip_extension_nm_per_rad: float = Field(400.0, ge=0.0, le=2000.0)
    hip_extension_max_nm_per_kg: float = Field(1.0, ge=0.0, le=3.0)
    #: Speed held by the residual hip in prosthesis single support (biped.md, "Sixth step"):
    #: the horizontal virtual force m w (v_gait - v) of ``stance_speed_feedback`` on the hip,
    #: through the prosthesis leg as a strut (moment = force x the gait's hip height); with
    #: the knee-keyed hip extension at most ``hip_extension_max_nm_per_kg`` either way. It
    #: reads the body's speed, not the prosthesis knee, so it is the same for any partner.
    prosthesis_speed_feedback: bool = False
    #: Where the speed law's reaction on the pelvis goes (biped.md, "Fourth candidate"):
    #: "torso" (as the sixth step ran it: the residual hip alone, the torso takes it) or
    #: "swing_hip": the intact swing hip applies the opposite moment, so the two hip moments
    #: on the pelvis cancel and the torso law is left as it is (a stance-hip push paired with a
    #: swing-hip pull, the scissor of the legs in walking).
    prosthesis_speed_reaction: Literal["torso", "swing_hip"] = "torso"
    #: The torso law's target (biped.md, "Fifth candidate"): "gait", the gait's torso pitch at
    #: the phase (its 0.27 rad swing per stride), or "mean": the gait's stride-mean pitch, held
    #: fixed in the world frame as SIMBICON holds the torso (Yin et al. 2007; the human trunk's
    #: sagittal pitch moves a few degrees over a stride, Thorstensson et al. 1984) [verify].
    torso_target: Literal["gait", "mean"] = "gait"
    knee_tolerance_rad: float = Field(0.12, ge=0.0, le=1.0)
    #: Wait for the prosthesis (biped.md, "Waiting for the knee"): in human stance, while the
    #: swinging prosthesis knee is flexed beyond the gait's at this phase by more than the
    #: tolerance, the human's phase is held (its stance targets stop; the step is longer in
    #: time, the weight stays on the intact leg), as the scripted human waits for its foot
    #: (hal.sim.walker AdaptationConfig.rephase_late_contact).
    wait_for_knee: bool = False
    #: Wait only while the hip is still behind the stance ankle: past it the body cannot be
    #: braked (the centre of pressure would have to be ahead of the foot), biped.md.
    wait_behind_foot_only: bool = False
    #: Whole-body QP for the intact leg while its foot carries load (hal/sim/biped_wbc.py;
    #: biped.md, "Whole-body QP"): torso pitch, hip height and forward speed to the gait's
    #: (speed 0 while ``wait_for_knee`` holds the phase), sole held, friction cone, torque
    #: limits; the residual hip keeps its PD (swinging prosthesis) or the gait's torque.
    #: Off since biped3 (the re-comparison on the fixed contact, biped.md "Third step").
    wbc: bool = False
    #: The SIMBICON torso law (stance hip = torso moment - swing hip) only while the support
    #: leg carries load; an unloaded stance hip keeps its own PD (biped.md, "Causes of the
    #: falls": on an unloaded leg the law scissored the legs).
    torso_needs_load: bool = False
    #: Weight transfer before toe-off: in prosthesis stance, while the intact foot is loaded and
    #: the prosthesis carries less than this share of the body's weight, the intact leg keeps
    #: its stance gains and the joint angles it had at the switch (0: off) [verify]. The
    #: default since biped3's second re-comparison (biped.md, "Results of the re-comparison").
    weight_transfer_fraction: float = Field(0.5, ge=0.0, le=1.0)
    #: Weight acceptance over the loading response (biped.md, "The weight transfer ended by
    #: the landing's impact"): the transfer ends only once the prosthesis has carried that
    #: share of the weight without a break for this many gait strides (0.1: the loading
    #: response, 0-10 % of the gait cycle, Perry & Burnfield 2010) [verify]; 0: at the first
    #: tick it does (an impact spike counts). The default since biped4 (with ``preswing_gains``).
    weight_acceptance_fraction: float = Field(0.1, ge=0.0, le=0.5)
    #: Push-off by the trailing intact leg while the weight transfer holds it (biped.md, "Push-off
    #: by the trailing leg in the weight transfer"; Kuo 2002): the virtual force on the hip
    #: m w (v_gait - v) of ``stance_speed_feedback``, through that leg's joints.
    transfer_speed_feedback: bool = False
    #: Pre-swing (biped.md, "Pre-swing gains for the trailing leg"): in prosthesis stance a
    #: loaded intact leg has the stance gains only while the weight transfer holds it, then the
    #: swing-side gains (the weight is on the prosthesis; its knee flexes passively in
    #: pre-swing, Perry & Burnfield 2010) [verify]. The default since biped4 (biped.md "Fourth step").
    preswing_gains: bool = True
    #: A four-domain report's double support: the loaded trailing intact leg keeps the stance
    #: gains on the gait's pose (its toe carries load in the optimum's ``ph``) instead of the
    #: pre-swing release (biped.md, "Second candidate"); no effect on a two-domain report.
    double_support_stance_gains: bool = False
    #: A time floor on the state phase (biped.md, "The swing at its own pace"): in the domains
    #: named, the phase is the later of the state phase and the time in the domain over the
    #: gait's duration (swing time changes little with speed, Grieve & Gear 1966 [verify];
    #: SIMBICON's timed swing state).
    swing_time_floor: Literal["none", "prosthesis_stance", "both"] = "none"
    #: The prosthesis step bounded by the speed it lands with (biped.md, "The prosthesis step
    #: bounded by the speed it lands with"): the swinging prosthesis' ankle lands no further
    #: ahead of the hip than sqrt(v^2 - v_min^2) / omega (linear inverted pendulum's orbital
    #: energy, Kajita et al. 2001: the body then passes over the foot at v_min or faster).
    prosthesis_step_bound: bool = False
    #: Foot placement from the prosthesis's own landing point (biped.md, "Seventh step"): in
    #: human stance, once a landing may end it (``min_domain_fraction`` of the domain) and while
    #: the prosthesis swings, the residual hip's thigh target is kept at or behind the pitch that
    #: puts the prosthesis ankle, at the knee angle the person sees, no further ahead of the hip
    #: than v / omega - b: the extrapolated centre of mass (Hof et al. 2005) less the gait's own
    #: margin b at its prosthesis strike (foot placement at a constant offset from it, Hof 2008)
    #: [verify]. It reads the body's speed and the knee as worn, not the prosthesis controller.
    prosthesis_landing_placement: bool = False
    #: The person's sense of which foot carries them (biped.md, "Seventh step"): a foot is felt
    #: loaded at once (leg muscles are active before contact) and unloaded only once it has
    #: carried nothing for this long, the latency of the automatic postural responses of leg
    #: muscles (90-100 ms; Nashner 1977, Horak & Nashner 1986) [verify]; every load rule of the
    #: controller (gains, torso support, push-off, the weight transfer) reads it; the domain
    #: switches keep the plant-rate strikes. 0: the plant-rate load, as before.
    load_release_s: float = Field(0.0, ge=0.0, le=0.5)
    #: Which feet the release applies to: "both", or "stance": only the foot the person expects
    #: to carry them (the domain's stance foot); the other foot's lift (a planned toe-off) and
    #: load are felt at once (biped.md, "Third candidate").
    load_release_feet: Literal["both", "stance"] = "both"
    #: Speed held by the intact stance leg in human single support (biped.md, "Speed in human
    #: stance"): a horizontal virtual force on the hip, m w (v_gait - v) with w the PD bandwidth
    #: (the stance QP's speed task), by the leg's joints through the Jacobian of the hip over
    #: the planted foot (Pratt et al. 2001, virtual model control).
    stance_speed_feedback: bool = False
    #: Push-off of the trailing intact leg (biped.md, "Push-off"; Kuo 2002): the gait's ankle
    #: torque as feedforward on the stance ankle over the second half of human stance and,
    #: during the weight transfer, the gait's torque at the end of human stance. The default
    #: since biped4 (biped.md, "Earlier switches on this step's default").
    push_off: bool = True
    #: The state phase advances only while the domain's stance foot carries load (biped.md,
    #: "A phase only on a planted stance foot").
    phase_needs_contact: bool = False


class BipedConfig(StrictModel):
    interface: InterfaceParams = Field(default_factory=InterfaceParams)
    gait_report: str = Field("optimized_subject1", description="configs/gaits/<name>.report.json or a path")
    start_phase: float = Field(0.3, ge=0.0, lt=1.0, description="start in the prosthesis-stance domain here")
    contact_points: int = Field(4, ge=2, le=16, description="foot sole points heel -> toe")
    bristle_ratio: float = Field(0.5, gt=0.0, le=2.0, description="tangential / normal contact stiffness")
    substeps: int = Field(1, ge=1, le=16, description="body steps per plant step; the coupling "
                          "wrench is held over them, so more than 1 is not symplectic (biped.md)")
    controller: BipedControllerConfig = Field(default_factory=BipedControllerConfig)
    #: Fall: torso pitched beyond this (a person this far over cannot recover) or the hip
    #: below this share of its height in the gait (a collapse) [verify].
    fall_torso_rad: float = Field(0.7, gt=0.0, le=1.5)
    fall_hip_fraction: float = Field(0.7, gt=0.0, lt=1.0)


# ---------------------------------------------------------------------------- the body
class BipedBody:
    """Body state, contact and one semi-implicit Euler step."""

    def __init__(self, ctx: HumanContext, config: BipedConfig) -> None:
        seg = biped_segments(ctx.subject, ctx.device)
        self.tree = human_tree(seg.tree)
        heel, toe = self.tree.foot_heel_x["human"], self.tree.foot_toe_x["human"]
        self.contact_x = np.linspace(heel, toe, config.contact_points)
        self.model = build_human_model(self.tree, self.contact_x, -seg.ankle_height_m)
        self.data = self.model.createData()
        self.mass_kg = float(sum(b.mass_kg for _, b in self.tree.bodies))
        self.socket_frame = self.model.getFrameId("socket")
        self.ankle_joint = self.model.getJointId("human_ankle")
        self.sole_frame = self.model.getFrameId("human_sole")
        self.contact_frames = [self.model.getFrameId(f"contact_{k}") for k in range(config.contact_points)]
        self.q = np.zeros(NH)
        self.v = np.zeros(NH)
        # contact
        self.ground = ctx.ground
        self.law = ctx.law
        self.area = ctx.cell_area_total_m2 / config.contact_points
        self.k_b = config.bristle_ratio * ctx.law.linear_stiffness * self.area
        foot_mass = next(b.mass_kg for _, b in self.tree.bodies if b.name == "human_foot")
        self.c_b = 2.0 * math.sqrt(self.k_b * foot_mass / config.contact_points)
        self.anchor = np.full(config.contact_points, math.nan)   # tangential anchors (world x)
        self.fz = 0.0             # total ground normal force on the foot (last step)
        self.forces = np.zeros((config.contact_points, 2))
        self.sin_a = math.sin(ctx.ground.slope_rad)
        self.cos_a = math.cos(ctx.ground.slope_rad)

    # -- kinematics ---------------------------------------------------------
    def update(self) -> None:
        """Kinematics, joint Jacobians and frame placements at (q, v)."""
        pin.forwardKinematics(self.model, self.data, self.q, self.v)
        pin.computeJointJacobians(self.model, self.data, self.q)
        pin.updateFramePlacements(self.model, self.data)

    def frame_state(self, frame: int) -> tuple[float, float, float, float, float, float]:
        """(x, z, pitch, xd, zd, pitch rate) of a frame, after :meth:`update`."""
        m = self.data.oMf[frame]
        r, t = m.rotation, m.translation
        vel = pin.getFrameVelocity(self.model, self.data, frame, pin.LOCAL_WORLD_ALIGNED)
        lin, ang = vel.linear, vel.angular
        return (float(t[0]), float(t[2]), math.atan2(r[0, 2], r[0, 0]), float(lin[0]), float(lin[2]),
                float(ang[1]))

    def jacobian(self, frame: int) -> FloatArray:
        """Rows (x, z, pitch) of the frame's world-aligned Jacobian, after :meth:`update`."""
        j = pin.getFrameJacobian(self.model, self.data, frame, pin.LOCAL_WORLD_ALIGNED)
        return np.asarray(j[[0, 2, 4], :])

    def socket_state(self) -> tuple[float, float, float, float, float, float]:
        """(x, z, pitch, xd, zd, pitch rate) of the residual thigh's distal end (the socket
        frame), pitch as torso - residual hip (no angle wrap), after :meth:`update`."""
        x, z, _, xd, zd, _ = self.frame_state(self.socket_frame)
        return (x, z, float(self.q[2] - self.q[_RES]), xd, zd, float(self.v[2] - self.v[_RES]))

    def ankle_x(self) -> tuple[float, float]:
        """(x, xd) of the intact ankle joint, after :meth:`update`."""
        j = self.ankle_joint
        return (float(self.data.oMi[j].translation[0]),
                float((self.data.oMi[j].rotation @ self.data.v[j].linear)[0]))

    # -- contact -----------------------------------------------------------
    def contact_force(self) -> FloatArray:
        """Generalised force of the ground on the foot; sets :attr:`fz`, :attr:`forces`."""
        tau = np.zeros(NH)
        fz_total = 0.0
        for k, frame in enumerate(self.contact_frames):
            x, z, _, xd, zd, _ = self.frame_state(frame)
            h = float(self.ground.height(np.array([x]))[0])
            # normal / tangent of the terrain plane (slope a, uphill along +x)
            depth = (h - z) * self.cos_a
            if depth <= 0.0:
                self.anchor[k] = math.nan
                self.forces[k] = 0.0
                continue
            v_n = -(-self.sin_a * xd + self.cos_a * zd)      # penetration rate
            v_t = self.cos_a * xd + self.sin_a * zd
            s_t = self.cos_a * x + self.sin_a * z
            p = float(np.interp(depth, self.law.load_d, self.law.load_p))
            fn = max(0.0, p * self.area * (1.0 + self.law.damping_s_m * v_n))
            if math.isnan(self.anchor[k]):
                self.anchor[k] = s_t
            ft = -self.k_b * (s_t - self.anchor[k]) - self.c_b * v_t
            limit = self.law.friction * fn
            if abs(ft) > limit:
                ft = math.copysign(limit, ft)
                # slide: the anchor follows so the spring alone holds the friction limit (as the
                # plant's cells do); the old rule left the spring at -ft - c v, the wrong sign
                self.anchor[k] = s_t + ft / self.k_b if fn > 0.0 else math.nan
            fx = self.cos_a * ft - self.sin_a * fn
            fz = self.sin_a * ft + self.cos_a * fn
            self.forces[k] = (fx, fz)
            fz_total += fz
            j = pin.getFrameJacobian(self.model, self.data, frame, pin.LOCAL_WORLD_ALIGNED)
            tau += j[0, :] * fx + j[2, :] * fz
        self.fz = fz_total
        return tau

    def kinetic_potential(self) -> tuple[float, float]:
        mass = pin.crba(self.model, self.data, self.q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        return 0.5 * float(self.v @ mass @ self.v), float(pin.computePotentialEnergy(self.model, self.data, self.q))


# ---------------------------------------------------------------------------- controller
def _actuated_rows(report: dict[str, Any]) -> list[int]:
    names = list(report["trajectory"]["actuated"])
    return [names.index(n) for n in HUMAN_COORDINATES[3:]]


class BipedController:
    """SIMBICON-style tracking of the optimised gait's human joints (module docstring)."""

    def __init__(self, body: BipedBody, domains: dict[str, GaitDomain], report: dict[str, Any],
                 config: BipedControllerConfig, ctx: HumanContext) -> None:
        self.body = body
        subject_mass_kg = ctx.subject.mass_kg
        links = ctx.device.links
        self.prosthesis_mass = ctx.prosthesis_mass_kg
        self.prosthesis_inertia = ctx.prosthesis_pitch_inertia_kgm2
        self.residual_length = -body.tree.frame("socket").point_m[1]
        self.prosthesis_com_below_socket = links.socket.length_m + 0.5 * links.shank.length_m
        self.shank_length = -body.tree.joints[2].origin_m[1]
        self.thigh_length = -body.tree.joints[1].origin_m[1]
        self.socket_length = links.socket.length_m
        self.prosthesis_shank_length = links.shank.length_m
        self.toe_length = body.tree.foot_toe_x["human"]
        self.domains = domains
        self.subject_mass_kg = subject_mass_kg
        self.total_mass = body.mass_kg + ctx.prosthesis_mass_kg
        # the gait's intact-ankle torque at the end of human stance (push-off)
        self.push_off_nm = float(domains["hs"].torque[_actuated_rows(report)[2], -1])
        # the linear inverted pendulum's rate at the gait's mean hip height (capture point)
        hip_z = float(np.mean(np.concatenate([d.q[1] for d in domains.values()])))
        self.omega = math.sqrt(GRAVITY / hip_z)
        # the gait's lowest forward hip speed in prosthesis stance, the prosthesis leg extended
        self.v_min_ps = float(np.min(domains["ps"].qd[0]))
        # the gait's torso pitch averaged over the stride in time (torso_target: mean)
        self.torso_mean = float(sum(np.trapezoid(d.q[2], d.s) * d.duration_s for d in domains.values())
                                / sum(d.duration_s for d in domains.values()))
        self.prosthesis_leg = self.residual_length + links.socket.length_m + links.shank.length_m
        self.config = config
        self.rows = _actuated_rows(report)
        opts = report.get("options", {})
        per_kg = {"hip": float(opts.get("hip_moment_nm_kg", 1.2)), "knee": float(opts.get("knee_moment_nm_kg", 1.0)),
                  "ankle": float(opts.get("ankle_moment_nm_kg", 1.6))}
        m = subject_mass_kg * config.torque_limit_factor
        self.limit = np.array([per_kg["hip"], per_kg["knee"], per_kg["ankle"], per_kg["hip"]]) * m
        self.gains = self._gains()
        self.implicit_damping = np.zeros(NH - 3)
        self.held = False             # the human's phase is held (wait_for_knee): targets stop
        self.transfer_q = np.zeros(3)  # intact leg's angles at the switch (weight transfer)
        self._hold_q: FloatArray | None = None

    def _gains(self) -> dict[str, tuple[FloatArray, FloatArray]]:
        """Per domain (kp, kd) of (hip, knee, ankle, residual hip), and the torso's (biped.md):

        - kp = max(I w^2, W / theta_tol), kd = 2 zeta sqrt(kp I): critically damped at the
          bandwidth on the inertia I the joint drives, but at least stiff enough that the
          weight moment W of what it carries deflects it by no more than ``theta_tol``
          without feedforward.
        - Swing-side joints: I = the joint-space diagonal of the mass matrix at the gait's
          mid-domain pose (the rest held), W = its distal segments' weight at their full
          lever arm; the residual hip carries the prosthesis too (its mass at the socket plus
          half the shank, from what the person knows: the prosthesis mass and inertia).
        - Stance-side joints: I = the diagonal of the mass matrix with the stance end held
          (the body above it), W = 0 (the torso term and feedforward hold the weight).
        - Torso (stance hip, world frame): I = the torso's inertia about the hip."""
        c = self.config
        w = 2.0 * math.pi * c.bandwidth_hz
        body = self.body
        model, data = body.model, body.data
        joints = [model.getJointId(n) for n in HUMAN_COORDINATES[3:]]
        out: dict[str, tuple[FloatArray, FloatArray]] = {}
        for key, dom in self.domains.items():
            q = dom.at(0.5)[0][:NH]
            body.q[:] = q
            body.v[:] = 0.0
            body.update()
            mass = pin.crba(model, data, q)
            mass = np.triu(mass) + np.triu(mass, 1).T
            pin.centerOfMass(model, data, q, True)
            lever = np.array([data.mass[j] * float(np.linalg.norm(data.com[j] - data.oMi[j].translation))
                              for j in joints])
            held = body.sole_frame if dom.stance_foot == "human" else body.socket_frame
            jac = body.jacobian(held)
            # joint velocities -> base velocities with the stance end fixed: J_b vb + J_j vj = 0
            t = np.vstack([-np.linalg.solve(jac[:, :3], jac[:, 3:]), np.eye(NH - 3)])
            constrained = np.diag(t.T @ mass @ t)
            inertia = np.diag(mass)[3:].copy()
            weight = lever * GRAVITY
            r = self.residual_length + self.prosthesis_com_below_socket
            inertia[3] += self.prosthesis_mass * r * r + self.prosthesis_inertia
            weight[3] += self.prosthesis_mass * GRAVITY * r
            stance_side = [0, 1, 2] if dom.stance_foot == "human" else [3]
            inertia[stance_side] = constrained[stance_side]
            weight[stance_side] = 0.0
            # ... and no stiffer than its limit over theta_tol: the PD stays linear (unsaturated)
            # for tracking errors up to theta_tol
            kp = np.minimum(np.maximum(inertia * w * w, weight / c.theta_tol_rad), self.limit / c.theta_tol_rad)
            out[key] = (kp, 2.0 * c.damping_ratio * np.sqrt(kp * inertia))
        torso = next(b for j, b in body.tree.bodies if b.name == "torso")
        i_t = torso.inertia_kgm2 + torso.mass_kg * (torso.com_m[0] ** 2 + torso.com_m[1] ** 2)
        wt = 2.0 * math.pi * c.torso_bandwidth_hz
        out["torso"] = (np.array([i_t * wt * wt]), np.array([2.0 * c.damping_ratio * i_t * wt]))
        return out

    def torques(self, key: str, s: float, loaded: dict[str, bool], ankles: dict[str, tuple[float, float]],
                dt_step: float, prosthesis_knee: float = 0.0, transferring: bool = False) -> FloatArray:
        """Joint torques (hip, knee, ankle, residual hip) in domain ``key`` at phase ``s``.

        ``loaded``: whether each leg ("human", "prosthesis") carries load now; ``ankles``:
        (x, xd) of each ankle (the intact one from the body; the prosthesis one as the person
        sees it and feels it through the socket); ``transferring``: the weight is still
        going onto the prosthesis (``weight_transfer_fraction``), the intact leg held at
        :attr:`transfer_q`. The leg that holds the torso is the
        domain's stance leg when it is loaded, else the other one if that is loaded (a foot
        that bounced off, or a late strike); its joints use the stance gains only when it is
        the domain's stance leg and loaded."""
        body, c = self.body, self.config
        q, v = body.q, body.v
        dom = self.domains[key]
        qr, qdr, tau_r = dom.at(s)
        tau_r = tau_r[self.rows]
        d_ref, v_ref = self.hip_over_ankle(key, s)
        ankle = ankles[dom.stance_foot]
        d = float(q[0]) - ankle[0]
        vel = float(v[0]) - ankle[1]
        if c.phase == "state":
            # the targets move at the body's pace: their rates scaled by its progression rate
            qdr = qdr * min(max(vel / v_ref, 0.0), 2.0) if v_ref > 1e-3 and not self.held else qdr * 0.0
        kp_s, kd_s = self.gains["ps"]
        kp_h, kd_h = self.gains["hs"]
        # a loaded human leg is a stance leg (also the trailing one pushing off in early
        # prosthesis stance); an unloaded one a swing leg
        human_stance = loaded["human"]
        # pre-swing: the weight is on the prosthesis, the loaded trailing leg gets swing gains
        leg_stance = human_stance and not (c.preswing_gains and dom.stance_foot == "prosthesis"
                                           and not transferring
                                           and not (dom.double_support and c.double_support_stance_gains))
        # the stance ankle tracks its angle only with c.stance_ankle_tracking; else its foot on
        # the ground sets the angle and the ankle applies the gait's torque (the CoP) with
        # the light swing-side PD
        ankle_stance = leg_stance and c.stance_ankle_tracking
        mask = [leg_stance, leg_stance, ankle_stance, not human_stance]
        kp = np.where(mask, kp_h, kp_s)
        kd = np.where(mask, kd_h, kd_s)
        support = dom.stance_foot
        other = "human" if support == "prosthesis" else "prosthesis"
        if not loaded[support] and loaded[other]:
            support = other
        stance = _HIP if support == "human" else _RES
        swing = _RES if stance == _HIP else _HIP
        u = c.feedforward * tau_r
        # a four-domain report's double support: the gait itself is the weight transfer and
        # the trailing leg's roll (dynamically consistent with both contacts), so the
        # two-domain patches for a missing double support (push-off hold, the held transfer
        # pose) stay off, and the swing-only shaping (clearance, IK, vaulting, step bound)
        # waits for the single support; the loaded intact ankle applies the gait's torque
        single = not dom.double_support
        if dom.double_support and c.push_off and loaded["human"] and c.feedforward < 1.0:
            u[_ANKLE - 3] = float(tau_r[_ANKLE - 3])
        elif c.push_off and loaded["human"] and c.feedforward < 1.0:
            if dom.stance_foot == "human" and s >= 0.5:
                u[_ANKLE - 3] = float(tau_r[_ANKLE - 3])
            elif transferring and dom.stance_foot == "prosthesis":
                u[_ANKLE - 3] = self.push_off_nm
        if single and dom.stance_foot == "prosthesis" and loaded["human"] and c.push_off_hold:
            # trailing leg still on the ground: the knee stays at its toe-off angle (the gait
            # flexes it at once, which with the foot planted buckled the leg under the body)
            # while the ankle pushes off; swing flexion starts when the foot unloads
            qr = qr.copy()
            qr[_KNEE] = dom.q[_KNEE, 0]
            qdr = qdr.copy()
            qdr[_KNEE] = 0.0
        transfer = transferring and dom.stance_foot == "prosthesis" and loaded["human"]
        if transfer:
            # weight acceptance before toe-off: the trailing intact leg stays a stance leg at
            # the angles it had at the switch until the prosthesis has taken the weight
            qr = qr.copy()
            qr[_HIP:_ANKLE + 1] = self.transfer_q
            qdr = qdr.copy()
            qdr[_HIP:_ANKLE + 1] = 0.0
        if single and dom.stance_foot == "prosthesis" and c.swing_clearance_m > 0.0 and not transfer:
            # swing foot lifted by about swing_clearance_m at mid-swing, knee and ankle each
            # half of it (biped.md: the body walks lower than the gait, whose toe clearance is
            # the optimisation's bound)
            bump = math.sin(math.pi * min(max(s, 0.0), 1.0))
            qr = qr.copy()
            qr[_KNEE] += 0.5 * c.swing_clearance_m / self.shank_length * bump
            qr[_ANKLE] += 0.5 * c.swing_clearance_m / self.toe_length * bump
            if c.clearance_feedback and not loaded["human"] and 0.05 < s < 0.95:
                qr[_KNEE] += self._clearance_knee(s, c.swing_clearance_m * bump)
        if single and dom.stance_foot == "human" and c.vaulting_m > 0.0 and not loaded["prosthesis"]:
            window = min(max((s - 0.2) / 0.6, 0.0), 1.0)
            qr = qr.copy()
            qr[_ANKLE] -= c.vaulting_m / self.toe_length * math.sin(math.pi * window)
        capture = c.foot_placement == "capture"
        # capture point: the swing ankle's offset from the hip moved by the error of the
        # extrapolated CoM over the stance ankle (the hip stands for the CoM: the torso is
        # held upright), ramped in over the swing so it is whole at the landing
        shift = c.capture_gain * ((d - d_ref) + (vel - v_ref) / self.omega) * min(max(s, 0.0), 1.0) \
            if capture else 0.0
        place = (c.swing_ik or capture) and single
        swing_ik = dom.stance_foot == "prosthesis" and place and not loaded["human"] and not transfer
        prosthesis_ik = dom.stance_foot == "human" and place and not loaded["prosthesis"]
        if prosthesis_ik:
            qr = qr.copy()
            qr[_RES] = self.prosthesis_swing_ik(s, prosthesis_knee, shift)
            swing_ik = True
        elif swing_ik:
            margin = c.swing_clearance_m * math.sin(math.pi * min(max(s, 0.0), 1.0))
            qr = qr.copy()
            qr[_HIP], qr[_KNEE], qr[_ANKLE] = self.swing_ik(s, margin, shift)
        err = qr[3:NH] - q[3:NH]
        derr = qdr[3:NH] - v[3:NH]
        # SIMBICON: the swing hip's target in the world frame (thigh pitch = torso - hip),
        # moved by the hip's forward position and velocity error over the stance ankle:
        # ahead or fast -> the swing thigh further forward (more negative pitch).
        # (the IK hip target is already relative to the body's own torso)
        torso_ref = q[2] if swing_ik else qr[2]
        c_d, c_v = (0.0, 0.0) if capture else (c.c_d, c.c_v)
        thigh_ref = torso_ref - qr[swing] - c_d * (d - d_ref) - c_v * (vel - v_ref)
        if c.prosthesis_step_bound and single and swing == _RES and dom.stance_foot == "human" \
                and not loaded["prosthesis"]:
            # the thigh no further forward than the extended prosthesis landing d_max ahead
            thigh_ref = max(thigh_ref, -math.asin(min(self.step_bound(float(v[0])) / self.prosthesis_leg, 1.0)))
        if c.prosthesis_landing_placement and single and swing == _RES and dom.stance_foot == "human" \
                and not loaded["prosthesis"] and s >= c.min_domain_fraction:
            # the prosthesis ankle, at the knee it has now, no further ahead than v / omega - b
            thigh_ref = max(thigh_ref, self.prosthesis_thigh_for(self.landing_reach(float(v[0])), prosthesis_knee))
        thigh_dot_ref = qdr[2] - qdr[swing]
        err[swing - 3] = q[2] - thigh_ref - q[swing]      # hip target = torso - thigh target
        derr[swing - 3] = v[2] - thigh_dot_ref - v[swing]
        u += kp * err + kd * derr
        if c.stance_speed_feedback and dom.stance_foot == "human" and loaded["human"] and not loaded["prosthesis"]:
            u[:3] += self.speed_torques(v_ref - vel)
        if c.transfer_speed_feedback and transfer:
            # the trailing leg pushes the body onto the prosthesis at the gait's speed
            # (double support; v, v_ref over the prosthesis ankle, the domain's stance foot)
            u[:3] += self.speed_torques(v_ref - vel)
        # Torso pitch in the world frame by the stance hip: the torso feels +u of each hip
        # (both turn about -y), so stance hip = torso torque - swing hip (Yin et al. 2007).
        torso_law = loaded[support] or not c.torso_needs_load
        kt, dt = self.gains["torso"]
        if c.torso_target == "mean":
            tau_torso = float(kt[0] * (self.torso_mean - q[2]) - dt[0] * v[2])
        else:
            tau_torso = float(kt[0] * (qr[2] - q[2]) + dt[0] * (qdr[2] - v[2]))
        if torso_law:
            u[stance - 3] = tau_torso + c.feedforward * (tau_r[0] + tau_r[3]) - u[swing - 3]
        extension = 0.0
        speed_law = False
        if c.hip_extension_nm_per_rad > 0.0 and dom.stance_foot == "prosthesis" and loaded["prosthesis"]:
            # a flexing prosthesis knee under load: the residual hip extends (pushes the thigh
            # back, which with the foot planted extends the knee); a positive hip angle is
            # flexion (hip = torso - thigh pitch), so extension is -u (Seroussi et al. 1996)
            excess = prosthesis_knee - float(qr[IDX["prosthesis_knee"]]) - c.knee_tolerance_rad
            if excess > 0.0:
                extension = c.hip_extension_nm_per_rad * excess
        if c.prosthesis_speed_feedback and dom.stance_foot == "prosthesis" and loaded["prosthesis"] \
                and not loaded["human"]:
            # the residual hip pushes the body over the planted prosthesis foot at the gait's
            # speed (extension pushes the foot back, the ground the hip forward): F times the
            # strut's height (the gait's hip height); negative (flexion) brakes a body faster
            # than the gait
            knee_part = extension
            extension += self.speed_force(v_ref - vel) * float(qr[1])
            speed_law = True
        if extension != 0.0:
            cap = c.hip_extension_max_nm_per_kg * self.subject_mass_kg
            applied = min(max(extension, -cap), cap)
            u[_RES - 3] -= applied
            if speed_law and c.prosthesis_speed_reaction == "swing_hip":
                # the speed law's share of the moment, its reaction taken by the swing hip
                u[_HIP - 3] += applied - min(knee_part, cap)
        # d(-u)/d(v) of each joint's own PD for the linearly implicit step (0 for the stance
        # hip, whose torque is the torso's and not its own); the limits are applied in the step
        self.implicit_damping[:] = kd + kp * dt_step
        if torso_law:
            self.implicit_damping[stance - 3] = 0.0
        return np.asarray(u)

    def step_bound(self, speed: float) -> float:
        """How far ahead of the hip a foot may land for a body at ``speed`` to pass over it at
        the gait's lowest prosthesis-stance speed or faster: sqrt(v^2 - v_min^2) / omega."""
        return math.sqrt(max(speed * speed - self.v_min_ps ** 2, 0.0)) / self.omega

    def landing_reach(self, speed: float) -> float:
        """How far ahead of the hip the landing prosthesis ankle may be for a body at ``speed``
        (``prosthesis_landing_placement``): the extrapolated centre of mass v / omega less the
        gait's own margin at its prosthesis strike (the gait's landing at the gait's speed)."""
        return speed / self.omega - self.landing_margin

    def prosthesis_thigh_for(self, dx: float, knee: float) -> float:
        """The residual thigh's world pitch that puts the prosthesis ankle ``dx`` ahead of the hip
        at prosthesis knee angle ``knee``: -L1 sin(phi) - L2 sin(phi + knee) = dx (L1 hip -> knee,
        L2 the shank; the reach clipped to the leg's)."""
        l1, l2 = self.residual_length + self.socket_length, self.prosthesis_shank_length
        a, b = l1 + l2 * math.cos(knee), l2 * math.sin(knee)
        r = math.hypot(a, b)
        return math.asin(min(max(-dx / r, -1.0), 1.0)) - math.atan2(b, a)

    def speed_force(self, dv: float) -> float:
        """The speed task's horizontal force on the hip [N]: m w dv, w the PD bandwidth."""
        return self.total_mass * 2.0 * math.pi * self.config.bandwidth_hz * dv

    def speed_torques(self, dv: float) -> FloatArray:
        """(hip, knee, ankle) torques pushing the hip forward with m w dv, the foot planted:
        tau = T_x^T F, T = d(base)/d(joints) with the sole fixed (virtual model control)."""
        body = self.body
        jac = body.jacobian(body.sole_frame)
        t = -np.linalg.solve(jac[:, :3], jac[:, 3:])
        return np.asarray(t[0, :3] * self.speed_force(dv))

    def hold(self, dt_step: float) -> FloatArray:
        """Joint torques holding the pose of the first call (``hold_pose``)."""
        q, v = self.body.q, self.body.v
        if self._hold_q is None:
            self._hold_q = q[3:NH].copy()
        kp, kd = self.gains["hs"]
        u = kp * (self._hold_q - q[3:NH]) - kd * v[3:NH]
        self.implicit_damping[:] = kd + kp * dt_step
        return np.asarray(u)

    def _clearance_knee(self, s: float, margin: float) -> float:
        """Extra swing knee flexion for the foot clearance the person sees it lacks: the lowest
        sole point's height over the ground against the gait's at this phase plus ``margin``,
        the deficit mapped to the knee through that point's vertical Jacobian (at most
        0.5 rad)."""
        body = self.body
        lowest, frame = math.inf, body.contact_frames[0]
        for f in body.contact_frames:
            p = body.data.oMf[f].translation
            h = float(p[2]) - float(body.ground.height(np.array([float(p[0])]))[0])
            if h < lowest:
                lowest, frame = h, f
        g, clear = self._gait_clearance
        deficit = float(np.interp(s, g, clear)) + margin - lowest
        if deficit <= 0.0:
            return 0.0
        jz = float(body.jacobian(frame)[1, _KNEE])
        return min(deficit / jz, 0.5) if jz > 0.05 else 0.0

    def swing_ik(self, s: float, margin: float, shift: float = 0.0) -> tuple[float, float, float]:
        """(hip, knee, ankle) targets of the intact swing leg placing its ankle where the gait
        has it at phase ``s`` (forward of the hip; height over the terrain + ``margin``), the
        foot pitched as in the gait; 2-link IK with the knee flexed (the only human branch)."""
        q = self.body.q
        g, table = self._gait_ankle
        dx = float(np.interp(s, g, table[:, 0])) + shift
        h = float(np.interp(s, g, table[:, 1])) + margin
        foot = float(np.interp(s, g, table[:, 2]))
        x_t = float(q[0]) + dx
        z_t = float(self.body.ground.height(np.array([x_t]))[0]) + h
        rx, rz = x_t - float(q[0]), z_t - float(q[1])
        l1, l2 = self.thigh_length, self.shank_length
        reach = min(max(math.hypot(rx, rz), abs(l1 - l2) + 1e-3), l1 + l2 - 1e-4)
        knee = math.pi - math.acos((l1 * l1 + l2 * l2 - reach * reach) / (2.0 * l1 * l2))
        # pitch of the hip -> ankle line (about +y, 0 = straight down), thigh forward of it
        line = math.atan2(-rx, -rz)
        thigh = line - math.acos(min(1.0, (l1 * l1 + reach * reach - l2 * l2) / (2.0 * l1 * reach)))
        hip = float(q[2]) - thigh
        return hip, knee, thigh + knee - foot

    def prosthesis_swing_ik(self, s: float, knee: float, shift: float = 0.0) -> float:
        """Residual hip target placing the prosthesis ankle forward of the hip as in the gait
        at phase ``s`` of human stance, for the prosthesis knee angle the person sees: the
        thigh pitch phi with -L1 sin(phi) - L2 sin(phi + knee) = dx (L1 hip -> knee, L2 the
        shank)."""
        g, table = self._gait_prosthesis_dx
        dx = float(np.interp(s, g, table)) + shift
        return float(self.body.q[2]) - self.prosthesis_thigh_for(dx, knee)

    def state_phase(self, key: str, d: float) -> float:
        """Phase of domain ``key`` from the hip's forward position over the stance ankle (the
        gait's own phase variable: hip x over the stance foot, monotone in both domains)."""
        g, table, _ = self._hip_table[key]
        return float(np.interp(d, table, g))

    def hip_over_ankle(self, key: str, s: float) -> tuple[float, float]:
        """The gait's hip x and xd over the stance ankle at phase ``s`` (tabulated)."""
        g, d, v = self._hip_table[key]
        return float(np.interp(s, g, d)), float(np.interp(s, g, v))

    def tabulate(self, prosthesis_ankle: Any) -> None:
        """Tabulate :meth:`hip_over_ankle` from the gait (``prosthesis_ankle(q9, qd9)`` gives
        the prosthesis ankle's (x, xd) in the gait)."""
        body = self.body
        self._hip_table: dict[str, tuple[FloatArray, FloatArray, FloatArray]] = {}
        for key, dom in self.domains.items():
            ds, vs = [], []
            for i in range(dom.s.size):
                q9, qd9 = dom.q[:, i], dom.qd[:, i]
                if dom.stance_foot == "human":
                    body.q[:], body.v[:] = q9[:NH], qd9[:NH]
                    body.update()
                    ax, axd = body.ankle_x()
                else:
                    ax, axd = prosthesis_ankle(q9, qd9)
                ds.append(float(q9[0]) - ax)
                vs.append(float(qd9[0]) - axd)
            self._hip_table[key] = (dom.s, np.array(ds), np.array(vs))
        # the gait's swing-foot clearance (lowest sole point) and swing ankle (forward of the
        # hip, height over the ground, foot pitch) over prosthesis stance
        dom = self.domains["ps"]
        clear, ankle = [], []
        for i in range(dom.s.size):
            q9 = dom.q[:, i]
            body.q[:], body.v[:] = q9[:NH], 0.0
            body.update()
            clear.append(min(float(body.data.oMf[f].translation[2]) for f in body.contact_frames))
            a = body.data.oMi[body.ankle_joint].translation
            foot = float(q9[2] - q9[_HIP] + q9[_KNEE] - q9[_ANKLE])
            ankle.append((float(a[0] - q9[0]), float(a[2]), foot))
        self._gait_clearance = (dom.s, np.array(clear))
        self._gait_ankle = (dom.s, np.array(ankle))
        # the gait's prosthesis ankle forward of the hip over human stance
        dom = self.domains["hs"]
        self._gait_prosthesis_dx = (dom.s, np.array([prosthesis_ankle(dom.q[:, i], dom.qd[:, i])[0] - dom.q[0, i]
                                                     for i in range(dom.s.size)]))
        # the gait's margin at its prosthesis strike: extrapolated hip x + v / omega over the
        # landing ankle (prosthesis_landing_placement; ~0.04 m on the second-pass gait)
        d0, v0 = self.hip_over_ankle("ps", 0.0)
        self.landing_margin = d0 + v0 / self.omega


# ---------------------------------------------------------------------------- the human
class BipedHuman(Human):
    """The human body on the prosthesis (module docstring)."""

    Config = BipedConfig

    def __init__(self, config: BipedConfig, ctx: HumanContext) -> None:
        super().__init__(config, ctx)
        self.domains, self.report = load_gait_report(config.gait_report)
        #: a four-domain (multi-contact) report: switches on its guards (:meth:`_domain_switch4`)
        self.four_domain = set(self.domains) == set(FOUR_DOMAINS)
        # the prosthesis stance domains' start and length (in_stance: its stance fraction)
        stance = ("ph", "ps", "pt") if self.four_domain else ("ps",)
        total = sum(self.domains[k].duration_s for k in stance)
        self._stance_span = {k: (sum(self.domains[j].duration_s for j in stance[:i]) / total,
                                 self.domains[k].duration_s / total) for i, k in enumerate(stance)}
        self.body = BipedBody(ctx, config)
        links = ctx.device.links
        self._ls, self._lk = links.socket.length_m, links.shank.length_m
        self.controller = BipedController(self.body, self.domains, self.report, config.controller, ctx)
        self.controller.tabulate(self._gait_prosthesis_ankle)
        i = config.interface
        self.k = np.array([i.k_x_n_m, i.k_z_n_m, i.k_pitch_nm_rad])
        mass = np.array([ctx.prosthesis_mass_kg, ctx.prosthesis_mass_kg, ctx.prosthesis_pitch_inertia_kgm2])
        self.c = spring_damper(self.k, i.damping_ratio, mass)
        self.coupling = np.zeros(3)        # last wrench on the prosthesis (fx, fz, my)
        self.coupling_tau = np.zeros(NH)   # its reaction as a generalised force on the body
        self.torque = np.zeros(4)          # last joint torques (hip, knee, ankle, residual hip)
        self._t: float | None = None
        self.domain = "ps"
        self.t_domain = 0.0
        self.strides = 0
        self.stride_t: list[float] = []   # when each stride ended (human stance -> prosthesis stance)
        self.human_strikes = 0
        self._human_loaded = False
        self.fallen_reason = ""
        self._hip_ref = float(np.mean(np.concatenate([d.q[1] for d in self.domains.values()])))
        self._socket_nominal = 0.0
        self._weight_n = (self.body.mass_kg + ctx.prosthesis_mass_kg) * GRAVITY
        self._transferring = False   # prosthesis stance begun, the weight not yet on it
        self._accepting_since: float | None = None   # the prosthesis has held the share since
        self._stride_s = sum(d.duration_s for d in self.domains.values())
        self._prosthesis_fz = 0.0
        self._last_loaded = {"human": -math.inf, "prosthesis": -math.inf}   # load_release_s
        self._prosthesis_ankle = (0.0, 0.0)
        self._prosthesis_knee = 0.0
        self._s = 0.0
        self._d_offset: float | None = 0.0   # the step's phase offset (normalise_step)
        self.wbc = None
        self.wbc_failure_t: list[float] = []   # when the QP had no solution (the PDs acted)
        if config.controller.wbc:
            from hal.sim.biped_wbc import HumanStanceQP  # imports this module's NH

            self.wbc = HumanStanceQP(self.body.model, self.body.contact_frames, ctx.law.friction,
                                     self.controller.limit, config.controller.bandwidth_hz)

    def _ankle_from_socket(self, x: float, p: float, knee: float, xd: float, pd: float,
                           kd: float) -> tuple[float, float]:
        """(x, xd) of the prosthesis ankle from the socket pose, knee and their rates (the
        geometry of the device the person wears)."""
        ls, lk = self._ls, self._lk
        return (x - math.sin(p) * ls - math.sin(p + knee) * lk,
                xd - math.cos(p) * ls * pd - math.cos(p + knee) * lk * (pd + kd))

    def _gait_prosthesis_ankle(self, q9: FloatArray, qd9: FloatArray) -> tuple[float, float]:
        body = self.body
        body.q[:], body.v[:] = q9[:NH], qd9[:NH]
        body.update()
        x, _, p, xd, _, pd = body.socket_state()
        k = IDX["prosthesis_knee"]
        return self._ankle_from_socket(x, p, float(q9[k]), xd, pd, float(qd9[k]))

    # -- set-up ---------------------------------------------------------------
    def initial_state(self) -> tuple[FloatArray, FloatArray]:
        """The gait at ``start_phase`` of the prosthesis-stance domain, lowered by the static
        sinkage of the whole weight on the prosthesis sole; the body further by the liner's
        static compression under the body's weight; the prosthesis state is the tree's."""
        dom = self.domains["ps"]
        ctx = self.ctx
        body = self.body
        weight = (body.mass_kg + ctx.prosthesis_mass_kg) * GRAVITY
        sink = ctx.law.static_depth(weight / ctx.cell_area_total_m2)
        heights = []
        for s in np.linspace(0.0, 1.0, 41):
            body.q[:] = dom.at(float(s))[0][:NH]
            body.update()
            heights.append(float(body.data.oMf[body.socket_frame].translation[2]))
        # standing socket height (the world's socket-drop check): the highest in stance
        self._socket_nominal = max(heights) - sink
        q, qd, _ = dom.at(self.config.start_phase)
        body.q[:] = q[:NH]
        body.q[1] -= sink
        body.v[:] = qd[:NH]
        body.update()
        x, z, pitch, xd, zd, pd = body.socket_state()
        body.q[1] -= body.mass_kg * GRAVITY / self.k[1]
        body.update()
        self.t_domain = -self.config.start_phase * dom.duration_s
        self._s = self.config.start_phase
        k, a = IDX["prosthesis_knee"], IDX["prosthesis_ankle"]
        return (np.array([x, z, pitch, q[k], q[a]]), np.array([xd, zd, pd, qd[k], qd[a]]))

    def nominal_socket_height_m(self) -> float:
        return self._socket_nominal

    # -- the world's hooks ------------------------------------------------------
    def in_stance(self, t: float) -> float:
        if self.four_domain:
            # the prosthesis' stance is ph, ps and pt: the fraction over their durations
            if self.domain not in self._stance_span:
                return -1.0
            start, span = self._stance_span[self.domain]
            return min(max(start + span * min(max(self.phase(t), 0.0), 1.0), 0.0), 0.999)
        if self.domain != "ps":
            return -1.0
        return min(max(self.phase(t), 0.0), 0.999)

    def steps(self) -> int:
        return self.strides

    def fall_reason(self, t: float) -> str:
        return self.fallen_reason

    def phase(self, t: float) -> float:
        """The human's own phase in its current domain: the gait's phase variable from its
        body state (never back within a domain), or time since the switch over the duration."""
        if self.config.controller.phase == "time":
            return (t - self.t_domain) / self.domains[self.domain].duration_s
        return self._s

    def _update_phase(self) -> None:
        if self.config.controller.phase == "time":
            return
        stance = self.domains[self.domain].stance_foot
        if self.config.controller.phase_needs_contact:
            load = self.body.fz if stance == "human" else self._prosthesis_fz
            if load <= CONTACT_OFF_N:
                return   # the stance foot is in the air: its ankle says nothing of the phase
        ankle = self.body.ankle_x()[0] if stance == "human" else self._prosthesis_ankle[0]
        d = float(self.body.q[0]) - ankle
        if self._d_offset is None:
            # the phase variable normalised to the step actually taken (as an HZD controller
            # measures x_start at impact): s = 0 at the switch, the gait's own by s = 1
            self._d_offset = d - self.controller.hip_over_ankle(self.domain, 0.0)[0]
        s = self.controller.state_phase(self.domain, d - self._d_offset)
        for _ in range(2):
            s = self.controller.state_phase(self.domain, d - self._d_offset * (1.0 - s))
        c = self.config.controller
        can_brake = d < 0.0 or not c.wait_behind_foot_only
        if c.wait_for_knee and can_brake and self.domain == "hs" and self._prosthesis_fz <= CONTACT_OFF_N \
                and s > self._s:
            gait_knee = float(self.domains["hs"].at(s)[0][IDX["prosthesis_knee"]])
            if self._prosthesis_knee - gait_knee > c.knee_tolerance_rad:
                self.controller.held = True
                return
        self.controller.held = False
        self._s = min(max(self._s, s), 1.0)

    def _phase_floor(self, t: float) -> None:
        """``swing_time_floor``: the swing goes on at the gait's pace when the body is slower."""
        floor = self.config.controller.swing_time_floor
        if floor == "none" or self.config.controller.phase == "time" or (floor == "prosthesis_stance"
                                                                       and self.domain != "ps"):
            return
        timed = (t - self.t_domain) / self.domains[self.domain].duration_s
        self._s = min(max(self._s, timed), 1.0)

    # -- dynamics ---------------------------------------------------------------
    def wrench(self, t: float, q: FloatArray, qd: FloatArray, ground_fz_n: float,
               out: FloatArray) -> None:
        if self._t is not None and t > self._t:
            dt = (t - self._t) / self.config.substeps
            for k in range(self.config.substeps):
                self._step(self._t + k * dt, dt)
        self._t = t
        self._prosthesis_fz = ground_fz_n
        x, _, p, knee = q.tolist()[:4]
        xd, _, pd, kd = qd.tolist()[:4]
        self._prosthesis_ankle = self._ankle_from_socket(x, p, knee, xd, pd, kd)
        self._prosthesis_knee = knee
        body = self.body
        body.update()
        xs, zs, ps, xds, zds, pds = body.socket_state()
        e = np.array([xs - q[0], zs - q[1], ps - q[2]])
        ed = np.array([xds - qd[0], zds - qd[1], pds - qd[2]])
        self.coupling[:] = self.k * e + self.c * ed
        self.coupling_tau[:] = -(body.jacobian(body.socket_frame).T @ self.coupling)
        out[:] = self.coupling

    def _step(self, t: float, dt: float) -> None:
        """One semi-implicit Euler step of the body under the last coupling wrench's reaction,
        the ground and its own joint torques."""
        body = self.body
        body.update()
        tau = self.coupling_tau.copy()
        tau += body.contact_force()
        self._update_phase()
        self._phase_floor(t)
        self._domain_switch(t)
        if self.config.controller.enabled and not self.fallen_reason:
            a = self._actuated_acceleration(tau, self._control(t, dt), dt)
        else:
            self.torque[:] = 0.0
            body.model.armature[3:] = 0.0
            a = pin.aba(body.model, body.data, body.q, body.v, tau)
        v_new = body.v + dt * a
        q_new = body.q + dt * v_new
        if not (np.all(np.isfinite(q_new)) and np.all(np.isfinite(v_new))):
            # a person whose body model diverged has fallen: the world records it as a fall
            # (raising here would stop the loop as a stage failure every tick after); the body
            # is held at its last state, finite, so the socket wrench stays finite
            np.nan_to_num(body.q, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
            np.nan_to_num(body.v, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
            self.coupling[:] = 0.0
            self.coupling_tau[:] = 0.0
            if not self.fallen_reason:
                self.fallen_reason = f"biped human state diverged (non-finite at {t:.3f} s)"
            return
        body.v[:] = v_new
        body.q[:] = q_new
        self._check_fall(t)

    def _actuated_acceleration(self, tau: FloatArray, u: FloatArray, dt: float) -> FloatArray:
        """Accelerations under the joint torques ``u`` (unclipped) with each joint's PD
        integrated linearly implicitly (as the plant's joint stops: the velocity derivative
        D = kd + kp dt enters the armature for the step, so a stiff stance gain stays stable on
        a light foot), and the torque limits as an active set: a joint whose torque over the
        step would pass its limit is held at the limit with no implicit term, and the step is
        solved again (at most once per joint). ``self.torque`` is what was applied."""
        body, ctrl = self.body, self.controller
        limit = ctrl.limit
        damping = ctrl.implicit_damping
        active = np.zeros(limit.size, dtype=bool)
        clipped = np.clip(u, -limit, limit)
        for _ in range(NH - 2):
            d_eff = np.where(active, 0.0, damping)
            explicit = np.where(active, clipped, u)
            body.model.armature[3:] = d_eff * dt
            full = tau.copy()
            full[3:] += explicit
            a = np.array(pin.aba(body.model, body.data, body.q, body.v, full))
            applied = explicit - d_eff * dt * a[3:]
            over = ~active & (np.abs(applied) > limit)
            if not over.any():
                break
            active |= over
            clipped = np.clip(applied, -limit, limit)
        self.torque[:] = np.where(active, clipped, applied)
        return a

    def _control(self, t: float, dt: float) -> FloatArray:
        if self.config.controller.hold_pose:
            return self.controller.hold(dt)
        loaded = self._sensed_load({"human": self.body.fz > CONTACT_OFF_N,
                                    "prosthesis": self._prosthesis_fz > CONTACT_OFF_N}, t)
        ankles = {"human": self.body.ankle_x(), "prosthesis": self._prosthesis_ankle}
        s = self.phase(t)
        c = self.config.controller
        if self._transferring:
            # the weight is on the prosthesis once it has held the share for the acceptance
            # time without a break (0: at once), or the trailing foot is off
            if self._prosthesis_fz < c.weight_transfer_fraction * self._weight_n:
                self._accepting_since = None
            elif self._accepting_since is None:
                self._accepting_since = t
            accepted = self._accepting_since is not None and \
                t - self._accepting_since >= c.weight_acceptance_fraction * self._stride_s
            if not loaded["human"] or accepted:
                self._transferring = False
        u = self.controller.torques(self.domain, s, loaded, ankles, dt, self._prosthesis_knee,
                                    self._transferring)
        if self.wbc is not None and loaded["human"]:
            u = self._wbc_torques(s, u, loaded["prosthesis"])
        return u

    def _sensed_load(self, raw: dict[str, bool], t: float) -> dict[str, bool]:
        """Each foot's load as the person senses it (``load_release_s``): on at once, off once the
        foot has carried nothing for the release time."""
        c = self.config.controller
        if c.load_release_s <= 0.0:
            return raw
        expected = self.domains[self.domain].stance_foot
        sensed = {}
        for foot, on in raw.items():
            if on:
                self._last_loaded[foot] = t
            held = c.load_release_feet == "both" or foot == expected
            sensed[foot] = on or (held and t - self._last_loaded[foot] < c.load_release_s)
        return sensed

    def _wbc_torques(self, s: float, u_pd: FloatArray, prosthesis_loaded: bool) -> FloatArray:
        """The intact leg's torques from the whole-body QP (the residual hip: its PD's torque
        while the prosthesis swings, the gait's feedforward while it is loaded); the PD's
        torques when the QP has no solution."""
        assert self.wbc is not None
        body, ctrl = self.body, self.controller
        qr, qdr, tau_r = self.domains[self.domain].at(s)
        ground = self.ctx.ground.nominal_height(float(body.q[0]))
        held = ctrl.held
        targets = {"torso": float(qr[2]), "torso_rate": 0.0 if held else float(qdr[2]),
                   "height": float(qr[1]) + ground, "height_rate": 0.0 if held else float(qdr[1]),
                   "speed": 0.0 if held else float(qdr[0])}
        residual = float(tau_r[ctrl.rows][3]) if prosthesis_loaded else float(u_pd[3])
        in_contact = np.abs(body.forces[:, 1]) > 0.0
        posture_rate = np.zeros(3) if held else qdr[3:6]
        tau = self.wbc.solve(body.data, body.q, body.v, self.coupling_tau, in_contact, targets,
                             qr[3:6], posture_rate, residual)
        if tau is None:
            self.wbc_failure_t.append(self._t or 0.0)
            return u_pd
        # explicit torques (the QP's feedback is at the 2 Hz task rate, not a stiff PD); the
        # residual hip keeps its PD's implicit term only while it is the PD's
        ctrl.implicit_damping[:3] = 0.0
        if prosthesis_loaded:
            ctrl.implicit_damping[3] = 0.0
        return tau

    def _enter(self, key: str, t: float) -> None:
        self.domain, self.t_domain, self._s = key, t, 0.0
        self._d_offset = None if self.config.controller.normalise_step else 0.0

    def _domain_switch4(self, t: float) -> None:
        """A four-domain report's switches, on the contact events its guards define
        (gaitopt.md "Multi-contact gait"): ph -> ps when the human toe's load is gone (its
        toe-off), ps -> pt at the human heel strike, pt -> hs when the prosthesis toe's load is
        gone, hs -> ph at the prosthesis heel strike (a stride). A strike ends a single support
        no earlier than ``min_domain_fraction`` of it, as in the two-domain switches; a toe-off
        ends a double support at once (its guard is the load reaching zero)."""
        fz = self.body.fz
        s = self.phase(t)
        min_s = self.config.controller.min_domain_fraction
        strike = False
        if not self._human_loaded and fz > CONTACT_ON_N:
            self._human_loaded = True
            self.human_strikes += 1
            strike = True
        elif self._human_loaded and fz < CONTACT_OFF_N:
            self._human_loaded = False
        key = self.domain
        if key == "ph" and not self._human_loaded:
            self._enter("ps", t)
        elif key == "ps" and strike and s >= min_s:
            self._enter("pt", t)
        elif key == "pt" and self._prosthesis_fz < CONTACT_OFF_N:
            self._enter("hs", t)
        elif key == "hs" and s >= min_s and self._prosthesis_fz > CONTACT_ON_N:
            self._enter("ph", t)
            self.strides += 1
            self.stride_t.append(t)

    def _domain_switch(self, t: float) -> None:
        """Human stance starts when its foot takes load late in its swing; prosthesis stance
        when the prosthesis foot does (the load the human feels through the socket)."""
        if self.four_domain:
            self._domain_switch4(t)
            return
        fz = self.body.fz
        s = self.phase(t)
        min_s = self.config.controller.min_domain_fraction
        if not self._human_loaded and fz > CONTACT_ON_N:
            self._human_loaded = True
            self.human_strikes += 1
            if self.domain == "ps" and s >= min_s:
                self.domain, self.t_domain, self._s = "hs", t, 0.0
                self._d_offset = None if self.config.controller.normalise_step else 0.0
                return
        elif self._human_loaded and fz < CONTACT_OFF_N:
            self._human_loaded = False
        if self.domain == "hs" and s >= min_s and self._prosthesis_fz > CONTACT_ON_N:
            self.controller.transfer_q[:] = self.body.q[_HIP:_ANKLE + 1]
            self._transferring = self.config.controller.weight_transfer_fraction > 0.0
            self._accepting_since = None
            self.domain, self.t_domain, self._s = "ps", t, 0.0
            self._d_offset = None if self.config.controller.normalise_step else 0.0
            self.strides += 1
            self.stride_t.append(t)

    def _check_fall(self, t: float) -> None:
        if self.fallen_reason:
            return
        q = self.body.q
        cfg = self.config
        hip = float(q[1]) - self.ctx.ground.nominal_height(float(q[0]))
        if abs(float(q[2])) > cfg.fall_torso_rad:
            self.fallen_reason = (f"biped human torso pitched {float(q[2]):.2f} rad "
                                  f"(limit {cfg.fall_torso_rad} rad)")
        elif hip < cfg.fall_hip_fraction * self._hip_ref:
            self.fallen_reason = (f"biped human hip at {hip:.3f} m, below "
                                  f"{cfg.fall_hip_fraction} of its walking height {self._hip_ref:.3f} m")
