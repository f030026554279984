"""ModelParams: MODEL.md defaults, derived quantities, tension matrix, validation."""

from __future__ import annotations

import math
import re

import pytest

from torchrings import ModelParams


def test_defaults_are_model_md_values():
    p = ModelParams()
    expected = {"N": 500, "n": 10, "f": 0.3, "eps_P": 10.0, "l0": 1.0, "sigma": 1.0,
                "l_adh": 1.5, "l_Lambda": 1.5, "dt": 0.01, "phi": 0.895, "p0": 4.0,
                "D_R": 1.0, "mu": 1.0, "Lambda_bar": 1.0, "wall_form": "sigma",
                "Lambda_1M_ratio": 12.0, "Lambda_2M_ratio": 0.0}
    for key, value in expected.items():
        assert getattr(p, key) == value, key
    # energies follow eps_P through the paper's ratios (MODEL.md, "Units")
    assert p.eps_c == pytest.approx(p.eps_P, rel=1e-15)
    assert p.eps_A == pytest.approx(35.0 * p.eps_P, rel=1e-15)
    assert p.eps_adh == pytest.approx(5e-4 * p.eps_P, rel=1e-15)
    assert p.F_w == pytest.approx(p.eps_P / p.sigma, rel=1e-15)


def test_energies_follow_eps_p_and_explicit_values_win():
    p = ModelParams(eps_P=3.0)
    assert (p.eps_c, p.eps_A, p.eps_adh, p.F_w) == pytest.approx((3.0, 105.0, 1.5e-3, 3.0))
    q = ModelParams().replace(eps_P=20.0)
    assert (q.eps_c, q.eps_A, q.eps_adh, q.F_w) == pytest.approx((20.0, 700.0, 1e-2, 20.0))
    r = ModelParams(eps_P=3.0, eps_A=7.0, F_w=2.0)
    assert (r.eps_A, r.F_w, r.eps_c) == pytest.approx((7.0, 2.0, 3.0))


def test_derived_quantities():
    p = ModelParams()
    assert p.A0 == pytest.approx(6.25, rel=1e-15)
    assert round(p.A_r, 3) == 10.177
    assert p.A_r == pytest.approx(6.25 + 10 * math.pi / 8, rel=1e-15)
    for N, R0 in ((500, 42.54), (1000, 60.16), (10_000, 190.25)):
        assert round(ModelParams(N=N).R0, 2) == R0, N
    assert ModelParams(Pe=0.7).v0 == pytest.approx(0.7)
    assert ModelParams(N=500).N1 == 150
    assert ModelParams(N=61, f=0.3).N1 == 18


def test_tension_matrix():
    p = ModelParams(Lambda=10.0, Lambda_bar=1.0)
    flat = [v for row in p.tension_matrix() for v in row]
    assert flat == pytest.approx([1.0, 10.0, 12.0, 10.0, 1.0, 0.0, 12.0, 0.0, 0.0])
    q = ModelParams(Lambda=0.1, Lambda_bar=0.5)
    m = q.tension_matrix()
    assert m[0][0] == m[1][1] == pytest.approx(0.5)          # Lambda_11 = Lambda_22 = Lbar
    assert m[0][1] == m[1][0] == pytest.approx(0.05)         # Lambda_12 = Lambda * Lbar
    assert m[0][2] == m[2][0] == pytest.approx(6.0)          # Lambda_1M = 12 Lbar
    assert m[1][2] == m[2][1] == pytest.approx(0.0)          # Lambda_2M = 0


INVALID = [
    ("N", 1), ("N", 0), ("N", -5), ("N", 2.5), ("N", True),
    ("n", 2), ("n", 0), ("n", 3.0),
    ("f", 0.0), ("f", 1.0), ("f", -0.1), ("f", 1.5), ("f", float("nan")),
    ("Pe", -0.1), ("Lambda", -1.0), ("Lambda_bar", -1.0),
    ("eps_P", -1.0), ("eps_A", -1.0), ("eps_c", -1.0), ("eps_adh", -1e-3), ("F_w", -1.0),
    ("eps_P", float("inf")), ("eps_A", float("nan")),
    ("Lambda_1M_ratio", -12.0), ("Lambda_2M_ratio", -1.0),
    ("l0", 0.0), ("l0", -1.0), ("sigma", 0.0), ("sigma", -1.0),
    ("l_adh", 0.5), ("l_Lambda", 0.0), ("l_Lambda", -1.5),
    ("phi", 0.0), ("phi", 1.0), ("phi", 1.2), ("p0", 0.0),
    ("dt", 0.0), ("dt", -0.01), ("dt", float("nan")), ("dt", float("inf")),
    ("D_R", 0.0), ("D_R", -1.0), ("mu", 0.0),
    ("wall_form", "soft"), ("wall_form", "Sigma"),
]


@pytest.mark.parametrize(("name", "value"), INVALID, ids=[f"{k}={v!r}" for k, v in INVALID])
def test_invalid_value_raises_naming_parameter(name, value):
    with pytest.raises(ValueError) as info:
        ModelParams(**{name: value})
    msg = str(info.value)
    assert re.search(rf"\b{re.escape(name)}\b", msg), msg
    # a range violation states what is allowed; a type violation says what type
    assert "allowed" in msg or "integer" in msg, msg


NON_NUMERIC = [("f", "0.3"), ("dt", None), ("Lambda", "ten"), ("eps_P", [10.0])]


@pytest.mark.parametrize(("name", "value"), NON_NUMERIC,
                         ids=[f"{k}={v!r}" for k, v in NON_NUMERIC])
def test_non_numeric_value_raises_valueerror_naming_parameter(name, value):
    with pytest.raises(ValueError) as info:
        ModelParams(**{name: value})
    assert re.search(rf"\b{re.escape(name)}\b", str(info.value)), str(info.value)


def test_f_giving_no_type1_ring_rejected():
    with pytest.raises(ValueError, match=r"\bf\b"):
        ModelParams(N=4, f=0.1)  # round(0.4) = 0 type-1 rings


def test_replace_revalidates_and_from_dict_rejects_unknown():
    with pytest.raises(ValueError, match=r"\bdt\b"):
        ModelParams().replace(dt=-1.0)
    with pytest.raises(ValueError, match="bogus"):
        ModelParams.from_dict({"N": 10, "bogus": 1})
    p = ModelParams.from_dict(ModelParams(N=37, Lambda=0.1).to_dict())
    assert p == ModelParams(N=37, Lambda=0.1)


def test_boundary_values_accepted():
    ModelParams(N=2, f=0.5)
    ModelParams(n=3)
    ModelParams(Pe=0.0, Lambda=0.0, Lambda_bar=0.0, eps_adh=0.0)
    ModelParams(l_adh=1.0)
    ModelParams(wall_form="literal")
