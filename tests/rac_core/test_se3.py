"""Group axioms of SO(3) and SE(3) over random elements, plus agreement with SciPy's rotations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from rac_core.se3 import SE3, SO3, InvalidTransform

finite = st.floats(min_value=-3.0, max_value=3.0, allow_nan=False, allow_infinity=False)
rotvecs = st.lists(finite, min_size=3, max_size=3).map(np.array).filter(lambda w: np.linalg.norm(w) < np.pi - 1e-3)
translations = st.lists(finite, min_size=3, max_size=3).map(np.array)
rotations = rotvecs.map(SO3.exp)
transforms = st.builds(SE3, rotations, translations)

PROFILE = settings(max_examples=60, deadline=None)


@PROFILE
@given(rotations, rotations, rotations)
def test_so3_composition_is_associative(a: SO3, b: SO3, c: SO3) -> None:
    assert ((a @ b) @ c).allclose(a @ (b @ c), atol=1e-9)


@PROFILE
@given(rotations)
def test_so3_inverse_and_identity(a: SO3) -> None:
    assert (a @ a.inverse()).allclose(SO3.identity(), atol=1e-9)
    assert (SO3.identity() @ a).allclose(a, atol=1e-12)
    np.testing.assert_allclose(a.inverse().as_matrix(), a.as_matrix().T, atol=1e-12)


@PROFILE
@given(rotvecs)
def test_so3_exp_log_round_trip_and_matches_scipy(w: np.ndarray) -> None:
    r = SO3.exp(w)
    np.testing.assert_allclose(r.log(), w, atol=1e-9)
    np.testing.assert_allclose(r.as_matrix(), Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
    assert r.angle() == pytest.approx(np.linalg.norm(w), abs=1e-9)


@PROFILE
@given(rotations, rotations)
def test_so3_matrix_is_a_homomorphism(a: SO3, b: SO3) -> None:
    np.testing.assert_allclose((a @ b).as_matrix(), a.as_matrix() @ b.as_matrix(), atol=1e-12)
    assert SO3.from_matrix(a.as_matrix()).allclose(a, atol=1e-9)


@PROFILE
@given(rotations)
def test_so3_xyzw_order_matches_scipy(a: SO3) -> None:
    np.testing.assert_allclose(
        SO3.from_xyzw(Rotation.from_matrix(a.as_matrix()).as_quat()).as_matrix(), a.as_matrix(), atol=1e-9
    )


@PROFILE
@given(transforms, transforms, transforms)
def test_se3_composition_is_associative_and_matches_matrices(a: SE3, b: SE3, c: SE3) -> None:
    assert ((a @ b) @ c).allclose(a @ (b @ c), atol=1e-8)
    np.testing.assert_allclose((a @ b).as_matrix(), a.as_matrix() @ b.as_matrix(), atol=1e-9)


@PROFILE
@given(transforms, translations)
def test_se3_inverse_undoes_and_points_transform(a: SE3, x: np.ndarray) -> None:
    assert (a @ a.inverse()).allclose(SE3.identity(), atol=1e-9)
    assert (a.inverse() @ a).allclose(SE3.identity(), atol=1e-9)
    np.testing.assert_allclose(a.inverse() @ (a @ x), x, atol=1e-9)
    np.testing.assert_allclose(a @ x, a.as_matrix()[:3, :3] @ x + a.translation, atol=1e-12)


@PROFILE
@given(rotvecs, translations)
def test_se3_exp_log_round_trip(w: np.ndarray, rho: np.ndarray) -> None:
    twist = np.concatenate([rho, w])
    t = SE3.exp(twist)
    np.testing.assert_allclose(t.log(), twist, atol=1e-8)
    # exp of a pure translation twist is that translation
    np.testing.assert_allclose(SE3.exp(np.concatenate([rho, np.zeros(3)])).translation, rho, atol=1e-12)


@PROFILE
@given(transforms)
def test_pos_rotvec_layout_round_trip(a: SE3) -> None:
    assert SE3.from_pos_rotvec(a.as_pos_rotvec()).allclose(a, atol=1e-9)


def test_interpolation_ends() -> None:
    a, b = SO3.exp([0.1, 0.2, 0.3]), SO3.exp([-0.5, 0.4, 0.0])
    assert a.interpolate(b, 0.0).allclose(a, atol=1e-12)
    assert a.interpolate(b, 1.0).allclose(b, atol=1e-9)
    half = a.interpolate(b, 0.5)
    assert (a.inverse() @ half).angle() == pytest.approx((a.inverse() @ b).angle() / 2, abs=1e-9)


def test_small_angles_are_accurate() -> None:
    w = np.array([1e-10, -2e-10, 3e-10])
    np.testing.assert_allclose(SO3.exp(w).log(), w, rtol=1e-6, atol=1e-18)


@pytest.mark.parametrize(
    "bad",
    [[np.nan, 0, 0, 1], [0, 0, 0, 0], [1, 0, 0], [np.inf, 0, 0, 0]],
)
def test_invalid_quaternions_are_rejected_with_a_reason(bad) -> None:
    with pytest.raises(InvalidTransform) as err:
        SO3(np.array(bad, dtype=float))
    assert "quaternion" in str(err.value)


def test_non_rotation_matrix_is_rejected() -> None:
    with pytest.raises(InvalidTransform, match="not a rotation"):
        SO3.from_matrix(np.diag([1.0, 1.0, -1.0]))


def test_frozen() -> None:
    t = SE3.from_translation([1.0, 2.0, 3.0])
    with pytest.raises(ValueError):
        t.translation[0] = 5.0
    with pytest.raises(AttributeError):
        t.translation = np.zeros(3)  # type: ignore[misc]
