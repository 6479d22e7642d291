"""The core's q-method (eq. 14) against ``scipy.spatial.transform.Rotation.align_vectors``.

``align_vectors(a, b, weights)`` returns the R minimising ``1/2 sum w |a_i - R b_i|^2`` (a ≈ R b).
With ``a = r_cam`` and ``b = r_j2000`` that R is ``q_cam_from_j2000``, the rotation the q-method
returns, so both solve the same Wahba problem and must agree to rounding, noisy data included.
"""

import numpy as np
import pytest

Rotation = pytest.importorskip("scipy.spatial.transform").Rotation
_core = pytest.importorskip("farnav._core", reason="the Rust extension is not built")

import farnav  # noqa: E402


def _angle_between(q1, q2):
    """Rotation angle of q1^-1 q2, radians."""
    return (Rotation.from_quat(q1).inv() * Rotation.from_quat(q2)).magnitude()


def _wahba_loss(rot, r_cam, r_j2000, w):
    return 0.5 * np.sum(w * np.sum((r_cam - rot.apply(r_j2000)) ** 2, axis=1))


def _star_field(rng, n, half_angle_rad):
    """n unit vectors within a cone of half_angle around +z (a camera's field of view)."""
    cos_t = rng.uniform(np.cos(half_angle_rad), 1.0, n)
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    sin_t = np.sqrt(1.0 - cos_t**2)
    return np.column_stack([sin_t * np.cos(phi), sin_t * np.sin(phi), cos_t])


def _perturb(rng, v, sigma_rad):
    noisy = v + rng.normal(0.0, sigma_rad, v.shape)
    return noisy / np.linalg.norm(noisy, axis=1, keepdims=True)


@pytest.mark.parametrize("n", [2, 3, 10, 60])
def test_q_method_recovers_noise_free_attitude_like_scipy(n):
    rng = np.random.default_rng(100 + n)
    for trial in range(20):
        truth = Rotation.random(random_state=rng.integers(1 << 31))
        r_cam = _star_field(rng, n, np.radians(11.0))
        r_j2000 = truth.inv().apply(r_cam)
        q = _core.q_method(r_cam, r_j2000)
        ref, _ = Rotation.align_vectors(r_cam, r_j2000)
        assert _angle_between(q, truth.as_quat()) < 1e-9, f"trial {trial}"
        assert _angle_between(q, ref.as_quat()) < 1e-9, f"trial {trial}"
        # Convention: scipy's apply of the returned q maps J2000 to camera.
        np.testing.assert_allclose(Rotation.from_quat(q).apply(r_j2000), r_cam, atol=1e-9)


@pytest.mark.parametrize("sigma_rad", [1e-5, 1e-3, 2e-2])
def test_q_method_finds_the_same_weighted_optimum_as_scipy_on_noisy_vectors(sigma_rad):
    rng = np.random.default_rng(7)
    for trial in range(25):
        n = int(rng.integers(3, 40))
        truth = Rotation.random(random_state=rng.integers(1 << 31))
        r_cam = _star_field(rng, n, np.radians(11.0))
        r_j2000 = _perturb(rng, truth.inv().apply(r_cam), sigma_rad)
        w = rng.uniform(0.1, 3.0, n)
        q = _core.q_method(r_cam, r_j2000, w)
        ref, _ = Rotation.align_vectors(r_cam, r_j2000, weights=w)
        assert _angle_between(q, ref.as_quat()) < 1e-9, f"trial {trial}"
        loss_core = _wahba_loss(Rotation.from_quat(q), r_cam, r_j2000, w)
        loss_ref = _wahba_loss(ref, r_cam, r_j2000, w)
        assert loss_core == pytest.approx(loss_ref, rel=1e-9, abs=1e-15)
        # The weights matter: the unweighted optimum is a different rotation.
        if sigma_rad >= 1e-3:
            q_unweighted = _core.q_method(r_cam, r_j2000)
            ref_unweighted, _ = Rotation.align_vectors(r_cam, r_j2000)
            assert _angle_between(q_unweighted, ref_unweighted.as_quat()) < 1e-9
            assert _angle_between(q_unweighted, q) > 1e-6


def test_q_method_handles_half_turn_and_identity():
    rng = np.random.default_rng(3)
    r_j2000 = _star_field(rng, 8, np.radians(30.0))
    for truth in (Rotation.identity(), Rotation.from_rotvec([0.0, np.pi, 0.0]),
                  Rotation.from_rotvec(np.pi * np.array([1.0, 1.0, 0.0]) / np.sqrt(2.0))):
        r_cam = truth.apply(r_j2000)
        q = _core.q_method(r_cam, r_j2000)
        assert _angle_between(q, truth.as_quat()) < 1e-9
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)


def test_q_method_rejects_degenerate_and_mismatched_inputs():
    v = np.array([[0.0, 0.0, 1.0]])
    with pytest.raises(farnav.CoreError):
        _core.q_method(v, v)  # one pair does not fix the rotation about it
    parallel = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    with pytest.raises(farnav.CoreError):
        _core.q_method(parallel, parallel)
    two = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    with pytest.raises(farnav.InputError, match="r_j2000"):
        _core.q_method(two, np.vstack([two, v]))
    with pytest.raises(farnav.InputError, match="weights"):
        _core.q_method(two, two, [1.0])
    with pytest.raises(farnav.InputError, match=r"\(n, 3\)"):
        _core.q_method(np.zeros((2, 2)), np.zeros((2, 2)))
