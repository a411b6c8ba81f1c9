"""Gait: Bezier desired trajectories per domain, phase variable, contact guard,
and the gait library file format (``configs/gaits/*.yaml``).

A gait file holds, per domain (``stance``, ``non_stance``) and joint (``knee``,
``ankle``), the Bezier coefficients of the desired joint angle as a function of
the phase ``tau`` in [0, 1], plus what the phase needs: the travel of the phase coordinate (the forward hip
position, or the socket's in old files) over the stance foot (``p0`` -> ``p1``),
the residual thigh length and the nominal domain durations. The HZD
optimisation the paper uses would write the same file (see ``framework.gaitfit``
for the normative-data fit).
"""

from __future__ import annotations

import bisect
import itertools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import Discriminator, Field, Tag, ValidationError, model_validator

from framework.config.base import StrictModel
from framework.config.device import DeviceSpec
from framework.config.errors import ConfigError
from framework.config.loader import issues_from_validation, read_yaml
from framework.config.subject import SubjectSpec
from framework.signals import JOINT_NAMES, Domain, FloatArray

DOMAIN_KEYS: dict[Domain, str] = {Domain.STANCE: "stance", Domain.NON_STANCE: "non_stance"}


class Bezier:
    """Bezier polynomial of any degree on [0, 1].

    Evaluation of value and derivatives goes through the equivalent power basis
    (Horner in plain floats: the per-tick path stays in a few hundred ns).
    """

    def __init__(self, coeffs: FloatArray | list[float]) -> None:
        alpha = np.asarray(coeffs, dtype=float)
        if alpha.ndim != 1 or alpha.size < 2:
            raise ValueError(f"Bezier needs at least 2 coefficients, got shape {alpha.shape}")
        if not np.all(np.isfinite(alpha)):
            raise ValueError("Bezier coefficients must be finite")
        self.alpha = alpha
        self.degree = alpha.size - 1
        power = bernstein_to_power(self.degree) @ alpha  # c_j, value = sum c_j t^j
        self._c0 = [float(c) for c in power[::-1]]
        d1 = np.array([j * power[j] for j in range(1, power.size)])
        self._c1 = [float(c) for c in d1[::-1]]
        d2 = np.array([j * d1[j] for j in range(1, d1.size)]) if d1.size > 1 else np.zeros(1)
        self._c2 = [float(c) for c in d2[::-1]]

    @staticmethod
    def _horner(coeffs: list[float], t: float) -> float:
        acc = 0.0
        for c in coeffs:
            acc = acc * t + c
        return acc

    def value(self, tau: float) -> float:
        return self._horner(self._c0, tau)

    def d1(self, tau: float) -> float:
        """d/dtau."""
        return self._horner(self._c1, tau)

    def d2(self, tau: float) -> float:
        """d^2/dtau^2."""
        return self._horner(self._c2, tau)

    def evaluate(self, tau: float) -> tuple[float, float, float]:
        return self._horner(self._c0, tau), self._horner(self._c1, tau), self._horner(self._c2, tau)

    def values(self, tau: FloatArray) -> FloatArray:
        """Vectorised value through the Bernstein basis (for plots and fits)."""
        return np.asarray(bernstein_basis(self.degree, np.asarray(tau, dtype=float)) @ self.alpha)


class PiecewiseBezier:
    """A curve on [0, 1] made of Bezier pieces between breakpoints, with :class:`Bezier`'s API
    (value, d1, d2, evaluate, values), so controllers and the estimator read it unchanged.

    Piece ``i`` covers ``[b_i, b_{i+1}]`` (``b_0 = 0``, the interior ``breaks``, ``b_n = 1``)
    in its own local phase ``s = (tau - b_i) / (b_{i+1} - b_i)``. The value is continuous at a
    break (checked); the velocity may jump there (an impact inside a domain: the multi-contact
    optimum's foot flat and human heel strike). At a break the right-hand piece answers.
    It has no single Horner form, so a compiled path that needs one must test
    ``isinstance(curve, Bezier)`` (plugins/id_clf_qp.py does) and take the Python path.
    """

    #: value mismatch allowed at a break (the coefficients are stored to 12 decimals)
    CONTINUITY_TOL = 1e-9

    def __init__(self, breaks: list[float] | FloatArray, pieces: list[list[float]] | list[FloatArray]) -> None:
        b = [float(x) for x in breaks]
        if len(pieces) != len(b) + 1:
            raise ValueError(f"piecewise curve: {len(b)} breaks need {len(b) + 1} pieces, got {len(pieces)}")
        edges = [0.0, *b, 1.0]
        if not all(math.isfinite(x) for x in b) or any(hi <= lo for lo, hi in itertools.pairwise(edges)):
            raise ValueError(f"piecewise curve: breaks must increase strictly inside (0, 1), got {b}")
        self.pieces = [Bezier(c) for c in pieces]
        for i in range(len(b)):
            left, right = self.pieces[i].value(1.0), self.pieces[i + 1].value(0.0)
            if abs(left - right) > self.CONTINUITY_TOL:
                raise ValueError(f"piecewise curve: value jumps at break {i} (tau {b[i]}): "
                                 f"{left} -> {right}")
        self.breaks = b
        self._lo = edges[:-1]
        self._inv = [1.0 / (hi - lo) for lo, hi in itertools.pairwise(edges)]
        self.degree = max(p.degree for p in self.pieces)

    def _piece(self, tau: float) -> tuple[Bezier, float, float]:
        i = bisect.bisect_right(self.breaks, tau)
        inv = self._inv[i]
        return self.pieces[i], (tau - self._lo[i]) * inv, inv

    def value(self, tau: float) -> float:
        piece, s, _ = self._piece(tau)
        return piece.value(s)

    def d1(self, tau: float) -> float:
        """d/dtau."""
        piece, s, inv = self._piece(tau)
        return piece.d1(s) * inv

    def d2(self, tau: float) -> float:
        """d^2/dtau^2."""
        piece, s, inv = self._piece(tau)
        return piece.d2(s) * inv * inv

    def evaluate(self, tau: float) -> tuple[float, float, float]:
        piece, s, inv = self._piece(tau)
        v, d1, d2 = piece.evaluate(s)
        return v, d1 * inv, d2 * inv * inv

    def values(self, tau: FloatArray) -> FloatArray:
        """Vectorised value (for plots and fits)."""
        t = np.atleast_1d(np.asarray(tau, dtype=float))
        idx = np.searchsorted(np.asarray(self.breaks), t, side="right")
        out = np.empty(t.shape)
        for i, piece in enumerate(self.pieces):
            m = idx == i
            if m.any():
                out[m] = piece.values((t[m] - self._lo[i]) * self._inv[i])
        return out

    # Bezier's Horner-form attributes, for code typed against Bezier: a piecewise curve has
    # no single one, so reading them is an error, never a silent wrong curve.
    @property
    def _c0(self) -> list[float]:
        raise TypeError("a PiecewiseBezier has no single Horner form (test isinstance(curve, Bezier))")

    @property
    def _c1(self) -> list[float]:
        raise TypeError("a PiecewiseBezier has no single Horner form (test isinstance(curve, Bezier))")

    @property
    def _c2(self) -> list[float]:
        raise TypeError("a PiecewiseBezier has no single Horner form (test isinstance(curve, Bezier))")


#: A gait curve: one Bezier over the domain, or Bezier pieces between breakpoints.
Curve = Bezier | PiecewiseBezier


def bernstein_basis(degree: int, tau: FloatArray) -> FloatArray:
    """Matrix (len(tau), degree+1) of Bernstein polynomials."""
    t = np.atleast_1d(tau)[:, None]
    k = np.arange(degree + 1)[None, :]
    binom = np.array([math.comb(degree, i) for i in range(degree + 1)])[None, :]
    return np.asarray(binom * t**k * (1.0 - t) ** (degree - k))


def bernstein_derivative_rows(degree: int) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Rows giving (B(0), B(1), B'(0), B'(1)) as linear maps of the coefficients."""
    n = degree
    v0 = np.zeros(n + 1)
    v1 = np.zeros(n + 1)
    v0[0] = 1.0
    v1[n] = 1.0
    d0 = np.zeros(n + 1)
    d1 = np.zeros(n + 1)
    d0[0], d0[1] = -n, n
    d1[n - 1], d1[n] = -n, n
    return v0, v1, d0, d1


def bernstein_to_power(degree: int) -> FloatArray:
    """M with power coefficients c = M @ alpha (c_j multiplies t^j)."""
    n = degree
    m = np.zeros((n + 1, n + 1))
    for i in range(n + 1):
        for j in range(i, n + 1):
            m[j, i] = math.comb(n, j) * math.comb(j, i) * (-1.0) ** (j - i)
    return m


# --------------------------------------------------------------------------- file format

class PiecewiseCurve(StrictModel):
    """A joint's curve in pieces: interior ``breaks`` in tau (increasing, inside (0, 1)) and
    one Bezier coefficient list per piece (len(breaks) + 1), continuous in value at the breaks."""

    breaks: list[float] = Field(min_length=1)
    pieces: list[list[float]] = Field(min_length=2)

    @model_validator(mode="after")
    def _valid(self) -> PiecewiseCurve:
        if any(len(p) < 2 for p in self.pieces):
            raise ValueError("every piece needs at least 2 Bezier coefficients")
        PiecewiseBezier(self.breaks, self.pieces)  # breaks, piece count, finiteness, continuity
        return self


#: A joint's curve in a gait file: one Bezier coefficient list (every file before the
#: piecewise format), or pieces.
def _curve_kind(value: Any) -> str:
    # a mapping is pieces, anything else one coefficient list: only that branch's error is reported
    return "pieces" if isinstance(value, dict | PiecewiseCurve) else "bezier"


CurveSpec = Annotated[Annotated[Annotated[list[float], Field(min_length=2)], Tag("bezier")]
                      | Annotated[PiecewiseCurve, Tag("pieces")], Discriminator(_curve_kind)]


class JointCurves(StrictModel):
    knee: CurveSpec
    ankle: CurveSpec


PhaseVariable = Literal["hip_x", "socket_x"]
#: The old spelling of the socket-x phase range (files written before ``variable`` existed).
_OLD_RANGE = {"stance_socket_x_start_m": "stance_x_start_m", "stance_socket_x_end_m": "stance_x_end_m"}


class PhaseSpec(StrictModel):
    """What the phase variable needs (see ``docs/conventions.md``, "Phase and domains").

    ``variable`` is the stance phase coordinate, measured from the stance ``sole`` point:
    ``hip_x`` (the paper's forward hip position: the socket plus ``hip_to_socket_m`` along
    the thigh direction given by the socket pitch) or ``socket_x`` (the socket alone). Files
    with the old ``stance_socket_x_*`` names read as ``socket_x``.
    """

    variable: PhaseVariable = Field("hip_x", description="stance phase coordinate: hip_x (paper) or socket_x")
    stance_x_start_m: float = Field(description="phase coordinate over the sole point at foot strike")
    stance_x_end_m: float = Field(description="phase coordinate over the sole point at lift-off")
    hip_to_socket_m: float = Field(0.0, ge=0.0, le=1.0, description=(
        "residual thigh, hip joint centre to the socket origin along the thigh (hip_x): from the "
        "subject's segment model when the gait is fitted (framework.gait.residual_thigh_length)"))
    stance_duration_s: float = Field(gt=0.0)
    non_stance_duration_s: float = Field(gt=0.0)

    @model_validator(mode="before")
    @classmethod
    def _old_names(cls, data: Any) -> Any:
        if not isinstance(data, dict) or not any(k in data for k in _OLD_RANGE):
            return data
        data = dict(data)
        if data.setdefault("variable", "socket_x") != "socket_x":
            raise ValueError("stance_socket_x_start_m / _end_m describe a socket_x phase; "
                             f"a {data['variable']} phase uses stance_x_start_m / stance_x_end_m")
        for old, new in _OLD_RANGE.items():
            if old in data:
                if new in data:
                    raise ValueError(f"give {old} or {new}, not both")
                data[new] = data.pop(old)
        return data

    @model_validator(mode="after")
    def _consistent(self) -> PhaseSpec:
        if self.stance_x_end_m <= self.stance_x_start_m:
            raise ValueError("stance_x_end_m (stance_socket_x_end_m in old files) must exceed stance_x_start_m")
        if self.variable == "hip_x" and self.hip_to_socket_m <= 0.0:
            raise ValueError("a hip_x phase needs hip_to_socket_m > 0 (the residual thigh length)")
        if self.variable == "socket_x" and self.hip_to_socket_m != 0.0:
            raise ValueError("hip_to_socket_m is for a hip_x phase; a socket_x phase has none")
        return self

    @property
    def span_m(self) -> float:
        return self.stance_x_end_m - self.stance_x_start_m


class GaitFile(StrictModel):
    name: str
    description: str = ""
    source: str = ""
    subject: str = ""
    device: str = ""
    phase: PhaseSpec
    stance: JointCurves
    non_stance: JointCurves


@dataclass(frozen=True)
class Gait:
    """Loaded gait: curves (Bezier or piecewise Bezier) per (domain, joint) and the phase data."""

    spec: GaitFile
    curves: dict[tuple[Domain, str], Curve]

    @classmethod
    def from_spec(cls, spec: GaitFile) -> Gait:
        curves: dict[tuple[Domain, str], Curve] = {}
        for domain, key in DOMAIN_KEYS.items():
            joints: JointCurves = getattr(spec, key)
            for joint in JOINT_NAMES:
                curves[(domain, joint)] = make_curve(getattr(joints, joint))
        return cls(spec, curves)

    @property
    def phase(self) -> PhaseSpec:
        return self.spec.phase

    def curve(self, domain: Domain, joint: str) -> Curve:
        return self.curves[(domain, joint)]

    def desired(self, domain: Domain, joint: str, tau: float) -> tuple[float, float, float]:
        """(y_d, dy_d/dtau, d2y_d/dtau2) of ``joint`` at ``tau``."""
        return self.curves[(domain, joint)].evaluate(tau)


def make_curve(spec: CurveSpec) -> Curve:
    """The curve of a file entry: a coefficient list is a :class:`Bezier` (as before the
    piecewise format), pieces a :class:`PiecewiseBezier`."""
    if isinstance(spec, PiecewiseCurve):
        return PiecewiseBezier(spec.breaks, spec.pieces)
    return Bezier(spec)


def load_gait(path: str | Path) -> Gait:
    """Read and validate a gait file; errors name the file and the field."""
    p = Path(path)
    data, lines = read_yaml(p)
    try:
        spec = GaitFile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(issues_from_validation(exc, str(p), lines)) from exc
    return Gait.from_spec(spec)


def write_gait(spec: GaitFile, path: str | Path, header: str = "") -> None:
    text = yaml.safe_dump(spec.model_dump(), sort_keys=False, default_flow_style=None, width=100)
    prefix = "".join(f"# {line}\n" for line in header.splitlines())
    Path(path).write_text(prefix + text)


# --------------------------------------------------------------------------- phase and guard

def residual_thigh_length(subject: SubjectSpec, device: DeviceSpec) -> float:
    """Hip joint centre to the socket origin: Winter's thigh length 0.245 H (REFERENCE_DATA
    section 2) minus the prosthesis socket link. The simulated human and the gait fit (and so
    the phase) use this one function."""
    return max(0.1, 0.245 * subject.height_m - device.links.socket.length_m)


class StancePhase:
    """The stance phase of a :class:`PhaseSpec` in plain floats (per-tick use).

    ``x = (x_socket - x_sole) + L sin(pitch)`` with ``L`` = ``hip_to_socket_m`` (0 for a
    socket_x phase): the hip lies ``L`` up the thigh from the socket, and a positive pitch
    turns the thigh's upper end forward (docs/conventions.md). ``tau = (x - x0) / span``.
    Estimator and controllers take the phase, its gradient and its drift from here.
    """

    __slots__ = ("span", "thigh", "x0")

    def __init__(self, phase: PhaseSpec) -> None:
        self.x0 = phase.stance_x_start_m
        self.span = phase.span_m
        self.thigh = phase.hip_to_socket_m if phase.variable == "hip_x" else 0.0

    def coordinate(self, socket_over_sole_m: float, pitch_rad: float) -> float:
        """Phase coordinate x over the sole point [m]."""
        return socket_over_sole_m + self.thigh * math.sin(pitch_rad)

    def tau(self, socket_over_sole_m: float, pitch_rad: float) -> float:
        """Clipped stance phase."""
        t = (socket_over_sole_m + self.thigh * math.sin(pitch_rad) - self.x0) / self.span
        return min(1.0, max(0.0, t))

    def pitch_terms(self, pitch_rad: float, rate_rad_s: float) -> tuple[float, float]:
        """(d x / d pitch, the pitch part of xddot at zero qdd): the hip's share of the output
        Jacobian and of its Jdot qd term (the socket and sole parts come from the model)."""
        if self.thigh == 0.0:
            return 0.0, 0.0
        return self.thigh * math.cos(pitch_rad), -self.thigh * math.sin(pitch_rad) * rate_rad_s * rate_rad_s


def stance_phase(x_over_sole_m: float, phase: PhaseSpec) -> float:
    """tau in stance from the phase coordinate (socket or hip x over the sole point), clipped."""
    tau = (x_over_sole_m - phase.stance_x_start_m) / phase.span_m
    return min(1.0, max(0.0, tau))


def non_stance_phase(time_since_lift_off_s: float, expected_duration_s: float) -> float:
    """tau in non-stance: time since lift-off over the expected duration, clipped."""
    return min(1.0, max(0.0, time_since_lift_off_s / expected_duration_s))


#: Duration over which an output's offset at a domain switch fades out (:class:`SwitchBlend`).
#: A design choice made before any run: a tenth of a stride at the subjects' cadence
#: (1.4 s), short against either domain (0.64 / 0.79 s) so the gait's own reference holds
#: for ~85 % of each, and 17 ticks at 166 Hz so the correction's acceleration stays small
#: (peak 5.8 c0 / T^2: 17 rad/s^2 for a 3 cm offset). docs/decisions/walking.md.
SWITCH_BLEND_S = 0.1


class SwitchBlend:
    """Keeps an output continuous through a switch of its reference (the paper's outputs
    are continuous through impact; the HZD gait is designed so, the walked state is not).

    A switch is a domain switch or the phase reaching or leaving its clip at 0 or 1 (the
    reference's velocity drops to zero there: with the knee moving at 3 rad/s that alone is a
    D-term step of tens of N m). At the first tick of a new segment the output error against
    the new reference,
    ``(e, e_dot)``, is compared with the last tick's (corrected) error; the difference
    ``(c0, c0_dot)`` is added to the reference and faded out with a quintic over
    ``duration_s`` (zero velocity and acceleration at both ends). The controller regulates
    ``e - c`` with ``e_dot - c_dot`` and feeds ``c_ddot`` forward, so its command does not
    step at the switch. The gait's own reference is what gets scored.

    Acceleration too (optional): a controller that passes ``edd`` (the error's acceleration
    under the new reference at its previous solution) and reports each tick's achieved
    corrected acceleration through :meth:`achieved` gets ``c_ddot(0)`` = the jump, faded with
    ``k(s) = s^2 (1 - s)^3 / 2``. Without it the reference's acceleration (and a restarted
    blend's running ``c_ddot``) still steps the feedforward at the switch:
    docs/decisions/walking.md, fourth pass.
    """

    __slots__ = ("_c0", "_cd0", "_cdd0", "_domain", "_e_prev", "_ed_prev", "_edd_prev", "_t0",
                 "duration_s")

    def __init__(self, duration_s: float = SWITCH_BLEND_S) -> None:
        if duration_s < 0.0:
            raise ValueError(f"switch blend duration must be >= 0, got {duration_s}")
        self.duration_s = duration_s
        self.reset()

    def reset(self) -> None:
        self._domain: int | None = None  # segment: domain and phase clip
        self._e_prev = self._ed_prev = self._edd_prev = math.nan
        self._c0 = self._cd0 = self._cdd0 = 0.0
        self._t0 = -math.inf

    def achieved(self, edd: float) -> None:
        """The corrected error's acceleration this tick's command produces (J_y qdd + b_y - c'')."""
        self._edd_prev = edd

    def correction(self, domain: Domain, tau: float, t: float, e: float, ed: float,
                   edd: float = math.nan) -> tuple[float, float, float]:
        """(c, c_dot, c_ddot) to subtract from the error ``(e, ed)`` at time ``t``; ``edd``
        (optional) is the error's acceleration at the previous solution (see the class)."""
        segment = 3 * int(domain) + (0 if tau <= 0.0 else 2 if tau >= 1.0 else 1)
        if segment != self._domain:
            if self._domain is not None and math.isfinite(self._e_prev) and self.duration_s > 0.0:
                self._c0, self._cd0, self._t0 = e - self._e_prev, ed - self._ed_prev, t
                jump = edd - self._edd_prev
                self._cdd0 = jump if math.isfinite(jump) else 0.0
            else:
                self._c0 = self._cd0 = self._cdd0 = 0.0
            self._domain = segment
        c = cd = cdd = 0.0
        big_t = self.duration_s
        s = (t - self._t0) / big_t if big_t > 0.0 else 1.0
        if 0.0 <= s < 1.0:
            s2 = s * s
            s3 = s2 * s
            # quintic Hermite: g(0) = 1, h'(0) = 1, every other end value and derivative 0
            g = 1.0 - 10.0 * s3 + 15.0 * s3 * s - 6.0 * s3 * s2
            g1 = -30.0 * s2 + 60.0 * s3 - 30.0 * s3 * s
            g2 = -60.0 * s + 180.0 * s2 - 120.0 * s3
            h = s - 6.0 * s3 + 8.0 * s3 * s - 3.0 * s3 * s2
            h1 = 1.0 - 18.0 * s2 + 32.0 * s3 - 15.0 * s3 * s
            h2 = -36.0 * s + 96.0 * s2 - 60.0 * s3
            c0, cd0 = self._c0, self._cd0
            c = c0 * g + cd0 * big_t * h
            cd = c0 * g1 / big_t + cd0 * h1
            cdd = c0 * g2 / (big_t * big_t) + cd0 * h2 / big_t
            cdd0 = self._cdd0
            if cdd0 != 0.0:  # k(s) = s^2 (1 - s)^3 / 2: k''(0) = 1, k, k', k'' = 0 at s = 1
                k = 0.5 * s2 - 1.5 * s3 + 1.5 * s3 * s - 0.5 * s3 * s2
                k1 = s - 4.5 * s2 + 6.0 * s3 - 2.5 * s3 * s
                k2 = 1.0 - 9.0 * s + 18.0 * s2 - 10.0 * s3
                c += cdd0 * big_t * big_t * k
                cd += cdd0 * big_t * k1
                cdd += cdd0 * k2
        self._e_prev, self._ed_prev = e - c, ed - cd
        return c, cd, cdd


class ContactGuard:
    """Foot-strike / lift-off detection on the insole force with hysteresis and a
    minimum dwell time in each domain (so noise near a threshold cannot chatter)."""

    def __init__(self, on_n: float, off_n: float, min_dwell_s: float = 0.0) -> None:
        if not off_n < on_n:
            raise ValueError(f"contact_off_n ({off_n}) must be below contact_on_n ({on_n})")
        self.on_n = on_n
        self.off_n = off_n
        self.min_dwell_s = min_dwell_s
        self.reset()

    def reset(self, in_contact: bool = False, t_s: float = float("-inf")) -> None:
        self.in_contact = in_contact
        self.t_switch_s = t_s
        self.switches = 0

    def update(self, fz_n: float, t_s: float) -> bool:
        """Feed one force sample; returns True when the domain switched on this sample."""
        if t_s - self.t_switch_s < self.min_dwell_s:
            return False
        if self.in_contact and fz_n < self.off_n:
            self.in_contact = False
        elif not self.in_contact and fz_n > self.on_n:
            self.in_contact = True
        else:
            return False
        self.t_switch_s = t_s
        self.switches += 1
        return True

    @property
    def domain(self) -> Domain:
        return Domain.STANCE if self.in_contact else Domain.NON_STANCE


def resolve_gait_path(value: str, base_dir: str | Path = "") -> Path:
    """A gait reference (path, or bare name like ``normative``) to a file path."""
    from framework.config.loader import find_data_file

    # the config's own directory, then the project's configs/ (inside find_data_file)
    found = find_data_file("gaits", value, Path(base_dir) if base_dir else Path(__file__).resolve().parents[1])
    if found is not None:
        return found
    raise ConfigError.single(value, "gait", f"no gait file named '{value}' (looked for {value} "
                             f"and gaits/{Path(value).stem}.yaml)")
