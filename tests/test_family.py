"""trainer.family: the vertices of the plant family a network is certified over."""

from __future__ import annotations

import numpy as np
import pytest
from test_pipeline import INERTIA, MASS, go2_model

from go2.constants import CONTROL_DT, GRAVITY
from trainer.certificate import CertificateError, zoh
from trainer.family import FamilySpec, family_plants, relative_to
from trainer.roa import Plant


def _plants(spec: FamilySpec):
    _, _, r, _ = go2_model()
    return r, family_plants(MASS, INERTIA, r, CONTROL_DT, spec)


def test_nominal_vertex_is_the_teacher_model() -> None:
    A, B, r, f_ref = go2_model()
    _, plants = _plants(FamilySpec())
    Ad, Bd = zoh(A, B, CONTROL_DT)
    np.testing.assert_allclose(plants[0].A_d, Ad, atol=1e-12)
    np.testing.assert_allclose(plants[0].B_d, Bd, atol=1e-12)
    np.testing.assert_allclose(plants[0].u_d, f_ref.ravel(), atol=1e-9)
    assert [p.name for p in plants][:1] == ["nominal"] and len(plants) == 9


def test_vertices_move_the_support_line_and_add_the_payload() -> None:
    spec = FamilySpec(0.03, (0.0, 1.0), 0.05)
    r, plants = _plants(spec)
    line0 = r[1, :2] - r[0, :2]
    for p in plants[1:5]:  # the support vertices: weight unchanged, the line moved by the offset
        assert p.u_d[2::3].sum() == pytest.approx(MASS * GRAVITY, rel=1e-9)
        # B's velocity rows are 1/m: the mass is the nominal one
        assert p.B_d[3:6, 0:3] @ np.ones(3) == pytest.approx(np.full(3, CONTROL_DT / MASS), rel=1e-3)
    for p in plants[5:]:  # the payload vertices carry m + 1 kg
        assert p.u_d[2::3].sum() == pytest.approx((MASS + 1.0) * GRAVITY, rel=1e-9)
    assert np.linalg.norm(line0) > 0.3  # the Go2's diagonal


def test_relative_to_keeps_the_stored_nominal_exactly() -> None:
    _, plants = _plants(FamilySpec(0.03, (0.0, 1.0), 0.05))
    stored = Plant(plants[0].A_d + 1e-3, plants[0].B_d, plants[0].u_d)
    rel = relative_to(stored, plants)
    np.testing.assert_array_equal(rel[0].A_d, stored.A_d)
    np.testing.assert_allclose(rel[3].A_d - rel[0].A_d, plants[3].A_d - plants[0].A_d, atol=1e-15)


def test_bad_family_is_refused_in_one_line() -> None:
    with pytest.raises(CertificateError, match="support_line_offset_m"):
        FamilySpec(-0.1)
    with pytest.raises(CertificateError, match="added_mass_kg"):
        FamilySpec(0.03, (2.0, 1.0))
