"""Eigenvalue features of local point neighbourhoods (Demantké et al. 2011, Weinmann et al. 2015).

For each point the covariance of its neighbourhood has eigenvalues ``l1 >= l2 >= l3 >= 0`` and the
eigenvector of ``l3`` is the surface normal. The dimensionality features are

* linearity  ``(l1 - l2) / l1``
* planarity  ``(l2 - l3) / l1``
* scattering ``l3 / l1``

(they sum to one), and verticality ``1 - |n_z|`` (0 for a horizontal surface such as a road or a
flat roof, 1 for a wall). Neighbourhoods are the ``k`` nearest points (Open3D's KD-tree and
covariances), or every point within ``radius`` (capped at ``max_neighbours``, scipy's cKDTree).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from agloc.errors import AglocError

log = logging.getLogger(__name__)

_CHUNK = 200_000
"""Points per block of covariance work: bounds memory at about ``_CHUNK * k * 24`` bytes."""


@dataclass
class EigenFeatures:
    """Per-point neighbourhood features.

    linearity, planarity, scattering, verticality: (N,) float32 in [0, 1].
    normals: (N, 3) float32, unit, same frame as the input points, oriented with n_z >= 0.
    eigenvalues: (N, 3) float32, l1 >= l2 >= l3, m^2 (covariance eigenvalues).
    neighbours: (N,) int32, neighbourhood size used (points with fewer than 3 get NaN features).
    """

    linearity: np.ndarray
    planarity: np.ndarray
    scattering: np.ndarray
    verticality: np.ndarray
    normals: np.ndarray
    eigenvalues: np.ndarray
    neighbours: np.ndarray

    def __len__(self) -> int:
        return int(self.normals.shape[0])


def _sym3_eigen(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eigenvalues and smallest-eigenvalue eigenvector of many symmetric 3x3 matrices, in closed form.

    cov: (B, 3, 3) float64 symmetric. Returns eigenvalues (B, 3), l1 >= l2 >= l3 (clipped at 0), and the
    unit eigenvector of l3 (B, 3) with n_z >= 0. ``np.linalg.eigh`` runs LAPACK once per matrix and
    costs about twice as much here; this is the trigonometric solution of the characteristic cubic
    (Smith 1961) plus, for the normal, the largest cross product of two rows of ``cov - l3 I``
    (exact when l2 > l3; where l2 == l3 the normal is not defined by the neighbourhood anyway).
    Agrees with eigh to ~1e-13 relative on ALS covariances.
    """
    c = cov.reshape(-1, 9)
    a00, a11, a22, a01, a02, a12 = c[:, 0], c[:, 4], c[:, 8], c[:, 1], c[:, 2], c[:, 5]
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    s01, s02, s12 = a01 * a01, a02 * a02, a12 * a12
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (s01 + s02 + s12)) / 6.0)
    det = b00 * b11 * b22 + 2.0 * a01 * a02 * a12 - b00 * s12 - b11 * s02 - b22 * s01
    p3 = 2.0 * p * p * p
    r = np.divide(det, p3, out=np.zeros_like(det), where=p3 > 0)
    phi = np.arccos(np.clip(r, -1.0, 1.0)) / 3.0
    l1 = q + 2.0 * p * np.cos(phi)
    l3 = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    l2 = 3.0 * q - l1 - l3
    m00, m11, m22 = a00 - l3, a11 - l3, a22 - l3
    # cross products of the rows (m00, a01, a02), (a01, m11, a12), (a02, a12, m22) of cov - l3 I
    x0 = np.stack([a01 * a12 - a02 * m11, a02 * a01 - m00 * a12, m00 * m11 - s01], 1)
    x1 = np.stack([a01 * m22 - a02 * a12, s02 - m00 * m22, m00 * a12 - a01 * a02], 1)
    x2 = np.stack([m11 * m22 - s12, a12 * a02 - a01 * m22, a01 * a12 - m11 * a02], 1)
    n0, n1, n2 = (np.einsum("ij,ij->i", x, x) for x in (x0, x1, x2))
    v = np.where((n0 >= n1)[:, None], x0, x1)
    nv = np.maximum(n0, n1)
    v = np.where((n2 > nv)[:, None], x2, v)
    nv = np.sqrt(np.maximum(nv, n2))
    ok = nv > 0
    v = np.where(ok[:, None], v / np.where(ok, nv, 1.0)[:, None], np.array([0.0, 0.0, 1.0]))
    v *= np.where(v[:, 2:3] < 0, -1.0, 1.0)
    evals = np.clip(np.stack([l1, l2, l3], 1), 0.0, None)
    return evals, v


def _block_features(points: np.ndarray, idx: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, ...]:
    """Eigen decomposition of neighbourhood covariances for one block.

    points: (N, 3) float64 all points; idx: (B, k) int neighbour indices; valid: (B, k) bool mask.
    """
    nb = points[np.where(valid, idx, 0)]  # (B, k, 3)
    w = valid.astype(np.float64)[..., None]
    cnt = w.sum(axis=1)  # (B, 1)
    safe = np.maximum(cnt, 1.0)
    mean = (nb * w).sum(axis=1) / safe
    d = (nb - mean[:, None, :]) * w
    cov = np.einsum("bki,bkj->bij", d, d) / safe[:, :, None]
    evals, normal = _sym3_eigen(cov)
    return evals, normal, cnt[:, 0].astype(np.int32)


def _open3d_knn(pts: np.ndarray, k: int, evals: np.ndarray, normals: np.ndarray) -> None:
    """Fill evals (N, 3) descending and normals (N, 3) from Open3D k-NN covariances, in blocks."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    pcd.estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(k))
    cov = np.asarray(pcd.covariances)
    for s in range(0, len(pts), _CHUNK):
        evals[s:s + _CHUNK], normals[s:s + _CHUNK] = _sym3_eigen(cov[s:s + _CHUNK])


def eigen_features(
    points: np.ndarray,
    *,
    k: int = 20,
    radius: float | None = None,
    max_neighbours: int = 64,
    query_points: np.ndarray | None = None,
    tree: cKDTree | None = None,
) -> EigenFeatures:
    """Eigenvalue features of every point's neighbourhood.

    points: (N, 3) float64, metres, any frame. k: neighbourhood size when ``radius`` is None.
    radius: metres; when given, neighbours within it, at most ``max_neighbours`` (the nearest).
    query_points: (Q, 3) optional points to describe (default: ``points`` themselves).
    tree: a cKDTree of ``points`` to reuse.
    Returns features for each query point (Q = N by default).
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise AglocError(f"eigen_features: points must have shape (N, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise AglocError("eigen_features: points must be finite (found NaN or inf)")
    q = pts if query_points is None else np.ascontiguousarray(query_points, dtype=np.float64)
    n_q = q.shape[0]
    if pts.shape[0] == 0 or n_q == 0:
        z1 = np.zeros(n_q, np.float32)
        return EigenFeatures(z1, z1.copy(), z1.copy(), z1.copy(), np.zeros((n_q, 3), np.float32),
                             np.zeros((n_q, 3), np.float32), np.zeros(n_q, np.int32))
    if radius is None and k < 3:
        raise AglocError(f"eigen_features: k must be at least 3 (a plane needs 3 points), got {k}")
    if radius is not None and radius <= 0:
        raise AglocError(f"eigen_features: radius must be positive, got {radius}")
    kk = min(k if radius is None else max_neighbours, pts.shape[0])
    evals = np.empty((n_q, 3), np.float64)
    normals = np.empty((n_q, 3), np.float64)
    counts = np.empty(n_q, np.int32)
    use_o3d = radius is None and query_points is None and tree is None
    if use_o3d:
        # k nearest of every point: Open3D's multithreaded KD-tree and covariances (C++)
        _open3d_knn(pts, kk, evals, normals)
        counts[:] = kk
    kd = tree if tree is not None else cKDTree(pts) if not use_o3d else None
    for s in range(0, n_q, _CHUNK) if kd is not None else ():
        assert kd is not None
        e = min(s + _CHUNK, n_q)
        if radius is None:
            _, idx = kd.query(q[s:e], k=kk)
            idx = np.asarray(idx).reshape(e - s, kk)
            valid = np.ones(idx.shape, bool)
        else:
            dist, idx = kd.query(q[s:e], k=kk, distance_upper_bound=radius)
            idx = np.asarray(idx).reshape(e - s, kk)
            valid = np.isfinite(np.asarray(dist).reshape(e - s, kk))
        evals[s:e], normals[s:e], counts[s:e] = _block_features(pts, idx, valid)

    l1 = evals[:, 0]
    ok = (counts >= 3) & (l1 > 0)
    inv = np.where(ok, 1.0 / np.where(ok, l1, 1.0), np.nan)
    lin = (evals[:, 0] - evals[:, 1]) * inv
    pla = (evals[:, 1] - evals[:, 2]) * inv
    sca = evals[:, 2] * inv
    ver = np.where(ok, 1.0 - np.abs(normals[:, 2]), np.nan)
    return EigenFeatures(
        linearity=lin.astype(np.float32),
        planarity=pla.astype(np.float32),
        scattering=sca.astype(np.float32),
        verticality=ver.astype(np.float32),
        normals=normals.astype(np.float32),
        eigenvalues=evals.astype(np.float32),
        neighbours=counts,
    )
