"""Eigenvalue features on seeded planes, lines and blobs."""

from __future__ import annotations

import numpy as np
import pytest

from agloc.errors import AglocError
from agloc.features import eigen_features


def _plane(rng: np.random.Generator, n: int, normal: np.ndarray, noise: float = 0.002) -> np.ndarray:
    normal = normal / np.linalg.norm(normal)
    a = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    uv = rng.uniform(-5, 5, (n, 2))
    return uv[:, :1] * a + uv[:, 1:] * b + rng.normal(0, noise, (n, 1)) * normal


def test_horizontal_plane_is_planar_not_vertical(rng: np.random.Generator) -> None:
    f = eigen_features(_plane(rng, 3000, np.array([0.0, 0.0, 1.0])), k=20)
    assert np.median(f.planarity) > 0.5
    assert np.median(f.scattering) < 0.01
    assert np.median(f.verticality) < 0.02
    assert np.median(np.abs(f.normals[:, 2])) > 0.99
    np.testing.assert_allclose(f.linearity + f.planarity + f.scattering, 1.0, atol=1e-5)


def test_wall_is_vertical(rng: np.random.Generator) -> None:
    f = eigen_features(_plane(rng, 3000, np.array([1.0, 1.0, 0.0])), radius=0.8)
    assert np.median(f.verticality) > 0.98
    assert np.median(f.planarity) > 0.6
    assert np.all(f.normals[:, 2] >= 0)


def test_line_is_linear_and_blob_scatters(rng: np.random.Generator) -> None:
    t = rng.uniform(0, 20, 2000)
    line = np.c_[t, 0.5 * t, np.zeros_like(t)] + rng.normal(0, 0.003, (2000, 3))
    assert np.median(eigen_features(line, k=15).linearity) > 0.9
    blob = rng.normal(0, 1.0, (2000, 3))
    assert np.median(eigen_features(blob, k=30).scattering) > 0.2


def test_rotation_invariance_of_dimensionality(rng: np.random.Generator) -> None:
    pts = np.r_[_plane(rng, 800, np.array([0.0, 0.0, 1.0])), rng.normal(0, 2, (200, 3))]
    ang = 0.7
    R = np.array([[np.cos(ang), -np.sin(ang), 0], [np.sin(ang), np.cos(ang), 0], [0, 0, 1.0]])
    a = eigen_features(pts, k=12)
    b = eigen_features(pts @ R.T + [3.0, -2.0, 1.0], k=12)
    np.testing.assert_allclose(a.planarity, b.planarity, atol=1e-3)
    np.testing.assert_allclose(a.verticality, b.verticality, atol=1e-3)


def test_radius_with_isolated_point_gives_nan() -> None:
    pts = np.array([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0.01], [50, 50, 50]], float)
    f = eigen_features(pts, radius=0.5)
    assert f.neighbours[-1] == 1
    assert np.isnan(f.planarity[-1])
    assert np.all(np.isfinite(f.planarity[:4]))


def test_bad_input_is_rejected() -> None:
    with pytest.raises(AglocError, match=r"shape \(N, 3\)"):
        eigen_features(np.zeros((5, 2)))
    with pytest.raises(AglocError, match="finite"):
        eigen_features(np.array([[0, 0, np.nan]] * 4))
    with pytest.raises(AglocError, match="at least 3"):
        eigen_features(np.zeros((5, 3)), k=2)


def test_open3d_and_scipy_neighbourhoods_agree(rng: np.random.Generator) -> None:
    from scipy.spatial import cKDTree

    pts = np.r_[_plane(rng, 1500, np.array([0.3, 0.0, 1.0])), rng.normal(0, 2, (300, 3))]
    fast = eigen_features(pts, k=12)  # Open3D k-NN covariances
    ref = eigen_features(pts, k=12, tree=cKDTree(pts))  # scipy k-NN, numpy covariances
    np.testing.assert_allclose(fast.planarity, ref.planarity, atol=1e-4)
    np.testing.assert_allclose(fast.verticality, ref.verticality, atol=1e-4)
    np.testing.assert_allclose(np.abs(np.sum(fast.normals * ref.normals, axis=1)), 1.0, atol=1e-4)


def test_closed_form_eigen_matches_lapack(rng: np.random.Generator) -> None:
    from agloc.features import _sym3_eigen

    a = rng.normal(0, 1, (2000, 3, 3))
    cov = np.einsum("bij,bkj->bik", a, a)  # symmetric positive semi-definite
    cov[:5] = np.diag([1.0, 1e-3, 1e-9])  # planar, nearly degenerate in the plane normal
    cov[5:8] = np.eye(3)  # isotropic: any unit normal will do
    cov[8] = 0.0
    evals, normal = _sym3_eigen(cov)
    w, v = np.linalg.eigh(cov)
    np.testing.assert_allclose(evals, np.clip(w[:, ::-1], 0, None), atol=1e-10 * np.abs(w).max())
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-12)
    assert np.all(normal[:, 2] >= 0)
    gap = w[:, 1] - w[:, 0] > 1e-6 * w[:, 2]
    np.testing.assert_allclose(np.abs(np.sum(normal[gap] * v[gap, :, 0], axis=1)), 1.0, atol=1e-8)
