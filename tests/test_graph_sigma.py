"""The released sigmas' model: the radial sigma of a 3-D covariance and the scan-to-map odometry noise.

``radial_sigma`` is half the radius holding 95.45 % of a Gaussian 3-D error (so "within 2 sigma" is
the 1-D share whatever the covariance's shape); the scan-to-map odometry model makes n chained
odometry edges err about as much as one (plus the drift share), where independent increments let
the error grow with sqrt(n). The accuracy tables are ``benchmarks/bench_accuracy.py``.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from agloc.config import GraphParams, ImuSensor
from agloc.errors import GraphError
from agloc.graph import RADIAL_SHARE, AerialPrior, GraphInputs, RelativePose, optimize, radial_sigma


def test_radial_sigma_isotropic_and_one_dimensional() -> None:
    s = radial_sigma(np.stack([np.eye(3) * 4.0, np.diag([9.0, 0.0, 0.0]), np.full((3, 3), np.nan)]))
    assert s[0] == pytest.approx(0.5 * np.sqrt(4.0 * chi2.ppf(RADIAL_SHARE, 3)), rel=1e-9)
    assert s[1] == pytest.approx(3.0, rel=1e-4)  # a 1-D error: the plain sigma
    assert np.isnan(s[2])  # no marginals: no sigma


@pytest.mark.parametrize("diag", [(1.0, 1.0, 1.0), (1.0, 0.2, 0.05), (1.0, 1.0, 0.01), (0.3, 1.0, 0.3)])
def test_radial_sigma_holds_the_2_sigma_share(diag: tuple[float, float, float]) -> None:
    rng = np.random.default_rng(3)
    Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    C = Q @ np.diag(diag) @ Q.T
    s = radial_sigma(C[None])[0]
    e = rng.multivariate_normal(np.zeros(3), C, size=100_000)
    share = np.mean(np.linalg.norm(e, axis=1) <= 2 * s)
    assert share == pytest.approx(RADIAL_SHARE, abs=0.006), share
    assert s <= np.sqrt(np.trace(C)) + 1e-12  # never wider than the RMS of the error norm


def _still_chain(K: int, edge_sigma: tuple[float, float]) -> tuple[GraphInputs, np.ndarray]:
    """K keyframes at rest, odometry edges between consecutive ones and one very sure aerial prior on
    the first: a linear problem whose marginals are sums of the edge covariances."""
    sr, st = edge_sigma
    info = np.diag(np.r_[np.full(3, sr**-2), np.full(3, st**-2)])
    edges = [RelativePose(k, k + 1, np.eye(4), info) for k in range(K - 1)]
    prior = AerialPrior(0, np.eye(4), np.eye(6) * 1e14)
    inputs = GraphInputs(stamps=np.arange(K) * 0.2, T_map_lidar_init=np.tile(np.eye(4), (K, 1, 1)), odometry=edges,
                         loops=[], aerial=[prior], gnss=None, imu=None, imu_params=ImuSensor(topic="/imu"))
    return inputs, np.linalg.inv(info)


def test_scan_to_map_odometry_errs_like_one_edge_plus_drift() -> None:
    K, n = 41, 40
    inputs, C = _still_chain(K, (1e-4, 0.004))
    f_r, f_t = 0.01, 0.05
    p = GraphParams(use_imu=False, use_gnss=False, odometry_drift_rotation=f_r, odometry_drift_translation=f_t,
                    aerial_information_scale=1.0)
    res = optimize(inputs, p)
    assert res.covariance is not None
    np.testing.assert_allclose(res.trajectory.poses, inputs.T_map_lidar_init, atol=1e-9)  # exact edges: exact poses
    # keyframe n: (1 - f) of one edge (its own error and the first keyframe's) + n f (the drift)
    want_t = ((1 - f_t) + n * f_t) * C[3, 3]
    want_r = ((1 - f_r) + n * f_r) * C[0, 0]
    np.testing.assert_allclose(np.diag(res.covariance[n])[3:], want_t, rtol=0.02)
    np.testing.assert_allclose(np.diag(res.covariance[n])[:3], want_r, rtol=0.02)
    # independent increments: n edges, n times one edge's covariance
    inc = optimize(inputs, p.model_copy(update={"odometry_noise": "increments"}))
    assert inc.covariance is not None
    np.testing.assert_allclose(np.diag(inc.covariance[n])[3:], n * C[3, 3], rtol=0.02)
    assert inc.sigma_position_m[n] > 2.5 * res.sigma_position_m[n]
    assert res.sigma_position_m[n] == pytest.approx(radial_sigma(res.covariance[n:n + 1, 3:, 3:])[0])


def test_scan_to_map_odometry_rejects_a_bad_edge_information() -> None:
    inputs, _ = _still_chain(5, (1e-4, 0.004))
    inputs.odometry[2] = RelativePose(2, 3, np.eye(4), np.zeros((6, 6)))
    with pytest.raises(GraphError, match=r"odometry edge \(2, 3\)"):
        optimize(inputs, GraphParams(use_imu=False, use_gnss=False))


@pytest.mark.parametrize("noise", ["scan_to_map", "increments"])
def test_odometry_information_scale_divides_the_odometry_covariance(noise: str) -> None:
    K, n, s = 21, 20, 16.0
    inputs, _ = _still_chain(K, (1e-4, 0.004))
    p = GraphParams(use_imu=False, use_gnss=False, odometry_noise=noise, aerial_information_scale=1.0)  # type: ignore[arg-type]
    one = optimize(inputs, p)
    sure = optimize(inputs, p.model_copy(update={"odometry_information_scale": s}))
    assert one.covariance is not None and sure.covariance is not None
    # the first keyframe is held by the (sure) prior: every marginal is the odometry's, 1/s of it
    np.testing.assert_allclose(np.diag(sure.covariance[n]), np.diag(one.covariance[n]) / s, rtol=0.02)
    assert sure.sigma_position_m[n] == pytest.approx(one.sigma_position_m[n] / np.sqrt(s), rel=0.01)
    np.testing.assert_allclose(inputs.odometry[0].information[3, 3], 0.004**-2)  # the inputs are left as they were


def test_platform_sets_the_odometry_and_aerial_weights_unless_the_city_does() -> None:
    from pathlib import Path

    import yaml

    from agloc.config import city_from_dict, dump_city
    from agloc.profiles import PLATFORM_PROCESSING

    cities = Path(__file__).resolve().parents[1] / "cities"
    helmet = yaml.safe_load((cities / "wuhan.yaml").read_text())
    vehicle = yaml.safe_load((cities / "sanfrancisco.yaml").read_text())
    want = PLATFORM_PROCESSING["helmet"]["graph"]
    g = city_from_dict(helmet).processing.graph
    assert (g.odometry_information_scale, g.aerial_information_scale) == (want["odometry_information_scale"],
                                                                          want["aerial_information_scale"])
    assert want["odometry_information_scale"] > 1.0 and want["aerial_information_scale"] != GraphParams().aerial_information_scale
    v = city_from_dict(vehicle).processing.graph
    assert (v.odometry_information_scale, v.aerial_information_scale) == (1.0, GraphParams().aerial_information_scale)
    # a value in the city file wins over the platform's; the others still come from the platform
    helmet.setdefault("processing", {}).setdefault("graph", {})["aerial_information_scale"] = 0.12
    cfg = city_from_dict(helmet)
    assert cfg.processing.graph.aerial_information_scale == 0.12
    assert cfg.processing.graph.odometry_information_scale == want["odometry_information_scale"]
    # `agloc config show` prints the values in use, and reading them back changes nothing
    assert city_from_dict(yaml.safe_load(dump_city(cfg))).model_dump() == cfg.model_dump()


def test_posterior_error_draws_have_the_marginal_covariance() -> None:
    """Whole-sequence draws from the graph's posterior: their covariance at each keyframe is the released
    marginal, neighbouring keyframes' errors are correlated (the odometry holds them together), and a
    draw's share of keyframes within 2 sigma scatters around 95.45 %."""
    from agloc.graph import coverage_of_draws, posterior_error_draws

    K = 21
    inputs, _ = _still_chain(K, (1e-4, 0.004))
    inputs.aerial.append(AerialPrior(K - 1, np.eye(4), np.diag(np.r_[np.full(3, 1e6), np.full(3, 1e4)])))
    p = GraphParams(use_imu=False, use_gnss=False, aerial_information_scale=1.0)
    res, draws = posterior_error_draws(inputs, p, 800, seed=4)
    assert draws.shape == (800, K, 6)
    assert res.covariance is not None
    for k in (3, 10, 17):
        C = res.covariance[k][3:, 3:]
        np.testing.assert_allclose(np.cov(draws[:, k, 3:].T), C, rtol=0.15, atol=0.1 * C.diagonal().max())
    c = np.corrcoef(draws[:, 9, 3], draws[:, 10, 3])[0, 1]
    assert c > 0.5, c
    # at the keyframes themselves, each draw's share within 2 sigma scatters around 95.45 %
    share_p, share_r = coverage_of_draws(res, draws, res.trajectory.stamps, res.sigma_position_m, res.sigma_rotation_deg)
    assert share_p.mean() == pytest.approx(RADIAL_SHARE, abs=0.02)
    assert share_r.mean() == pytest.approx(RADIAL_SHARE, abs=0.02)
    assert share_p.std() > 0.05  # 21 correlated keyframes: one draw says little about the covariance
    # sigmas half as wide: the same draws fall outside far more often
    half, _ = coverage_of_draws(res, draws, res.trajectory.stamps, res.sigma_position_m / 2, res.sigma_rotation_deg)
    assert half.mean() < 0.75
    with pytest.raises(GraphError, match="at least one draw"):
        posterior_error_draws(inputs, p, 0)
