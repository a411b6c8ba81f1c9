"""The piecewise stance curve of the gait format (framework/gait.py ``PiecewiseBezier``):
continuity and derivatives against finite differences, the loader's refusals, every older gait
file evaluating bit for bit as before the format existed, and plugins/id_clf_qp.py taking its
Python output path for a piecewise gait (docs/decisions/gaitopt.md, "exact stance curves")."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from framework.config.device import DeviceSpec
from framework.config.errors import ConfigError
from framework.config.loader import load_data_file
from framework.controller import ControllerContext
from framework.gait import Bezier, PiecewiseBezier, load_gait
from framework.model import DeviceModel
from framework.signals import Domain
from plugins.id_clf_qp import IdClfQp
from tests.control.knee_qp import SUBJECT, knee_inputs
from tests.control.states import stance_state

ROOT = Path(__file__).resolve().parents[2]
GAITS = ROOT / "configs" / "gaits"

#: three degree-6 pieces, continuous at the breaks, the velocity jumping there
PIECES = [[0.10, 0.19, 0.19, 0.12, 0.29, 0.17, 0.28],
          [0.28, 0.20, 0.42, -0.13, 0.24, 0.25, 0.14],
          [0.14, 0.30, 0.04, 0.60, 0.17, 0.74, 0.82]]
BREAKS = [0.29, 0.82]


def test_piecewise_value_is_continuous_and_each_piece_is_its_bezier() -> None:
    c = PiecewiseBezier(BREAKS, PIECES)
    for b, left, right in zip(BREAKS, PIECES, PIECES[1:], strict=False):
        assert abs(c.value(b - 1e-12) - left[-1]) < 1e-9
        assert c.value(b) == Bezier(right).value(0.0)  # the right-hand piece answers at a break
        assert abs(c.value(b + 1e-12) - right[0]) < 1e-9
    edges = [0.0, *BREAKS, 1.0]
    for lo, hi, coeffs in zip(edges[:-1], edges[1:], PIECES, strict=True):
        piece = Bezier(coeffs)
        for s in (0.1, 0.5, 0.9):
            tau = lo + s * (hi - lo)
            assert c.value(tau) == pytest.approx(piece.value(s), abs=1e-14)
    assert c.value(0.0) == PIECES[0][0] and c.value(1.0) == pytest.approx(PIECES[-1][-1], abs=1e-14)


def test_piecewise_derivatives_match_finite_differences() -> None:
    c = PiecewiseBezier(BREAKS, PIECES)
    h = 1e-6
    for tau in np.linspace(0.01, 0.99, 97):
        t = float(tau)
        if min(abs(t - b) for b in BREAKS) < 10 * h:
            continue
        v, d1, d2 = c.evaluate(t)
        assert v == c.value(t) and d1 == c.d1(t) and d2 == c.d2(t)
        assert d1 == pytest.approx((c.value(t + h) - c.value(t - h)) / (2 * h), rel=1e-6, abs=1e-6)
        assert d2 == pytest.approx((c.d1(t + h) - c.d1(t - h)) / (2 * h), rel=1e-5, abs=1e-4)
    # the velocity jumps at the breaks (one-sided differences on either side)
    for b in BREAKS:
        left = (c.value(b - 1e-9) - c.value(b - 1e-6)) / (1e-6 - 1e-9)
        right = (c.value(b + 1e-6) - c.value(b)) / 1e-6
        assert abs(right - left) > 1.0
        assert c.d1(b - 1e-12) == pytest.approx(left, rel=1e-4)
        assert c.d1(b) == pytest.approx(right, rel=1e-4)


def test_piecewise_values_agrees_with_value() -> None:
    c = PiecewiseBezier(BREAKS, PIECES)
    tau = np.linspace(0.0, 1.0, 2001)
    scalar = np.array([c.value(float(t)) for t in tau])
    assert np.max(np.abs(c.values(tau) - scalar)) < 1e-13


def test_piecewise_refuses_a_jump_bad_breaks_and_wrong_piece_count() -> None:
    jump = [list(p) for p in PIECES]
    jump[1][0] += 1e-6
    with pytest.raises(ValueError, match="value jumps at break 0"):
        PiecewiseBezier(BREAKS, jump)
    with pytest.raises(ValueError, match="breaks must increase strictly inside"):
        PiecewiseBezier([0.82, 0.29], PIECES)
    with pytest.raises(ValueError, match="breaks must increase strictly inside"):
        PiecewiseBezier([0.0, 0.5], PIECES)
    with pytest.raises(ValueError, match="2 breaks need 3 pieces, got 2"):
        PiecewiseBezier(BREAKS, PIECES[:2])
    with pytest.raises(TypeError, match="no single Horner form"):
        _ = PiecewiseBezier(BREAKS, PIECES)._c0


def test_gait_file_with_a_jump_names_the_field(tmp_path: Path) -> None:
    data = yaml.safe_load((GAITS / "optimized_subject1_exact_multicontact.yaml").read_text())
    data["stance"]["knee"]["pieces"][1][0] += 0.01
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"stance\.knee.*value jumps at break 0") as err:
        load_gait(f)
    assert "valid list" not in str(err.value)  # only the pieces branch speaks for a mapping
    data["stance"]["knee"] = [0.1]  # a one-coefficient list: only the list branch speaks
    f.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError, match=r"stance\.knee\.bezier: List should have at least 2 items") as err:
        load_gait(f)
    assert "PiecewiseCurve" not in str(err.value) and "dictionary" not in str(err.value)


#: sha256 of every (domain, joint) curve's ``evaluate`` at 2001 taus and of the validated spec,
#: computed with the code before the piecewise format (main 7533d03): the older files must load
#: and evaluate bit for bit as they did
OLD_FILES = ("normative.yaml", "optimized_subject1.yaml", "optimized_subject1_second_pass.yaml",
             "optimized_subject2.yaml", "optimized_subject2_second_pass.yaml")
PINNED = Path(__file__).with_name("gait_hashes_before_piecewise.json")


def _digest(path: Path) -> str:
    g = load_gait(path)
    h = hashlib.sha256()  # evaluate is plain-float Horner: the same bits on any machine
    for (domain, joint), curve in sorted(g.curves.items(), key=lambda kv: (int(kv[0][0]), kv[0][1])):
        h.update(f"{int(domain)}{joint}".encode())
        for t in np.linspace(0.0, 1.0, 2001):
            h.update(np.array(curve.evaluate(float(t))).tobytes())
    h.update(json.dumps(g.spec.model_dump(), sort_keys=True).encode())
    return h.hexdigest()


@pytest.mark.parametrize("name", sorted(OLD_FILES))
def test_older_gait_files_evaluate_bit_identically(name: str) -> None:
    pinned = json.loads(PINNED.read_text())
    g = load_gait(GAITS / name)
    assert all(isinstance(c, Bezier) for c in g.curves.values())
    assert _digest(GAITS / name) == pinned[name]


def test_id_clf_qp_takes_its_python_path_for_a_piecewise_gait() -> None:
    """Read-only check of plugins/id_clf_qp.py: with a piecewise stance its compiled output is
    off (``isinstance(c, Bezier)`` fails) and the set-point it tracks is the piecewise curve's
    on both sides of the foot-flat break."""
    device = load_data_file("devices", "ampro3", DeviceSpec, ROOT / "configs")
    path = str(GAITS / "optimized_subject1_exact_multicontact.yaml")
    gait = load_gait(path)
    stance = gait.curve(Domain.STANCE, "knee")
    assert isinstance(stance, PiecewiseBezier)
    ctrl = IdClfQp.from_params({}, "knee")
    assert isinstance(ctrl, IdClfQp)
    ctrl.configure(ControllerContext("knee", 166.0, device, SUBJECT, path))
    assert ctrl._fused and not ctrl._fused_output
    single = IdClfQp.from_params({}, "knee")
    assert isinstance(single, IdClfQp)
    single.configure(ControllerContext("knee", 166.0, device, SUBJECT, str(GAITS / "optimized_subject1.yaml")))
    assert single._fused_output  # a one-curve gait keeps the compiled output
    rng = np.random.default_rng(3)
    model = DeviceModel(device)
    b = stance.breaks[0]
    checked = 0
    for tau in (0.1, b - 0.01, b + 0.01, 0.5, 0.9):
        st = stance_state(model, gait, tau, rng, noise=0.02)
        out = ctrl.update(knee_inputs(st, 0.0))
        yd = stance.value(st.phase)
        assert math.isfinite(out.torque_nm["knee"])
        assert out.desired_rad["knee"] == pytest.approx(yd, abs=1e-12)
        checked += 1
    assert checked == 5
