"""RES-CLF: CARE residual, P_eps, c3 and the bound under the CARE feedback."""

from __future__ import annotations

import numpy as np
import pytest

from framework.clf import ResClf, ScalarClf, care_residual


@pytest.mark.parametrize("qdiag", [(1.0, 1.0), (10.0, 0.5), (3.0, 2.0, 1.0, 4.0)])
def test_care_residual_and_definitions(qdiag: tuple[float, ...]) -> None:
    q = np.diag(qdiag)
    clf = ResClf.build(q, eps=0.1)
    assert care_residual(clf.p, q, clf.f, clf.g) < 1e-9
    assert np.min(np.linalg.eigvalsh(clf.p)) > 0
    n = clf.n_outputs
    s = np.diag(np.concatenate([np.full(n, 10.0), np.ones(n)]))
    np.testing.assert_allclose(clf.p_eps, s @ clf.p @ s, rtol=1e-12)
    assert clf.c3 == pytest.approx(min(qdiag) / np.max(np.linalg.eigvalsh(clf.p)))


def test_double_integrator_closed_form() -> None:
    clf = ResClf.build(np.eye(2), eps=0.5)
    np.testing.assert_allclose(clf.p, [[np.sqrt(3), 1.0], [1.0, np.sqrt(3)]], atol=1e-12)
    kp, kd = clf.pd_gains()
    assert kp[0, 0] == pytest.approx(1.0 / 0.25)
    assert kd[0, 0] == pytest.approx(np.sqrt(3) / 0.5)


def test_care_feedback_satisfies_the_bound() -> None:
    rng = np.random.default_rng(3)
    for eps in (0.05, 0.1, 0.3):
        clf = ResClf.build(np.diag([2.0, 1.0]), eps=eps)
        kp, kd = clf.pd_gains()
        for _ in range(50):
            xi = rng.normal(size=2)
            nu = -(kp @ xi[:1] + kd @ xi[1:])
            assert clf.vdot(xi, nu) <= clf.bound(xi) + 1e-9
            # a zero input does not satisfy it in general
        xi = np.array([1.0, 0.0])
        assert clf.vdot(xi, np.zeros(1)) > clf.bound(xi)


def test_scalar_terms_match_matrix_terms() -> None:
    clf = ResClf.build(np.diag([4.0, 1.0]), eps=0.2, gamma=1.5)
    sc = ScalarClf.of(clf)
    rng = np.random.default_rng(1)
    for _ in range(20):
        xi = rng.normal(size=2)
        v, lf, lg = sc.terms(float(xi[0]), float(xi[1]))
        assert v == pytest.approx(clf.v(xi), rel=1e-12)
        assert lf == pytest.approx(clf.lf_v(xi), rel=1e-12, abs=1e-12)
        assert lg == pytest.approx(float(clf.lg_v(xi)[0]), rel=1e-12, abs=1e-12)
    assert sc.rate == pytest.approx(1.5 / 0.2)


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="positive definite"):
        ResClf.build(np.diag([1.0, -1.0]), eps=0.1)
    with pytest.raises(ValueError, match="eps"):
        ResClf.build(np.eye(2), eps=1.5)
