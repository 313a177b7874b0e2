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
from agloc.graph.factor_graph import (
    RADIAL_SHARE,
    AerialPrior,
    GraphInputs,
    RelativePose,
    optimize,
    radial_sigma,
    shared_chain_precisions,
)

PLAIN = {"aerial_noise": "independent", "odometry_rotation_information_scale": 1.0,
         "odometry_translation_information_scale": 1.0, "aerial_rotation_information_scale": 1.0,
         "released_variance_factor_position": 1.0, "released_variance_factor_rotation": 1.0}
"""The graph with the registrations' information as it is: independent priors, unscaled odometry blocks, the
released covariance the graph's own (the tests below check the models one at a time)."""
RELEASED_AS_GRAPH = {"released_variance_factor_position": 1.0, "released_variance_factor_rotation": 1.0}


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
                    aerial_information_scale=1.0, **PLAIN)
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
    p = GraphParams(use_imu=False, use_gnss=False, odometry_noise=noise, aerial_information_scale=1.0,  # type: ignore[arg-type]
                    **PLAIN)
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
    from agloc.sensors.profiles import PLATFORM_PROCESSING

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
    from agloc.graph.factor_graph import coverage_of_draws, posterior_error_draws

    K = 21
    inputs, _ = _still_chain(K, (1e-4, 0.004))
    inputs.aerial.append(AerialPrior(K - 1, np.eye(4), np.diag(np.r_[np.full(3, 1e6), np.full(3, 1e4)])))
    p = GraphParams(use_imu=False, use_gnss=False, aerial_information_scale=1.0, **PLAIN)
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


def test_draws_carry_the_images_own_rotation_part() -> None:
    """An image's rotation sigma holds more than its keyframes' (the scans' own error, the interpolation
    between scans): drawn with that extra part the images' errors / sigma hold 95.45 % within 2 and an RMS
    of what the covariance implies; the keyframes' draws alone would lie far inside the same sigmas."""
    from agloc.graph.factor_graph import (
        keyframe_rotation_covariance_at,
        normalised_errors_of_draws,
        posterior_error_draws,
        radial_sigma,
    )

    K = 21
    inputs, _ = _still_chain(K, (1e-4, 0.004))
    inputs.aerial.append(AerialPrior(K - 1, np.eye(4), np.diag(np.r_[np.full(3, 1e6), np.full(3, 1e4)])))
    p = GraphParams(use_imu=False, use_gnss=False, aerial_information_scale=1.0, **PLAIN)
    res, draws = posterior_error_draws(inputs, p, 1500, seed=2)
    t = res.trajectory.stamps
    capture = np.linspace(t[0], t[-1], 40)
    part1 = keyframe_rotation_covariance_at(res, capture)
    extra = np.tile(np.diag([4.0, 1.0, 0.25]) * part1[:, 0, 0].mean(), (len(capture), 1, 1))  # anisotropic, 3x wider
    sig_r = np.degrees(radial_sigma(part1 + extra))
    sig_p = np.interp(capture, t, res.sigma_position_m)
    zp, zr = normalised_errors_of_draws(res, draws, capture, sig_p, sig_r, extra_rotation_covariance=extra)
    assert zp.shape == zr.shape == (1500, 40)
    assert np.mean(zr <= 2.0) == pytest.approx(RADIAL_SHARE, abs=0.02)
    # its RMS is the covariance's: sqrt(trace / sigma^2) per image
    want = np.sqrt(np.mean(np.trace(part1 + extra, axis1=1, axis2=2) / np.radians(sig_r) ** 2))
    assert np.sqrt(np.mean(zr**2)) == pytest.approx(want, rel=0.05)
    _, alone = normalised_errors_of_draws(res, draws, capture, sig_p, sig_r)
    assert np.mean(alone <= 2.0) > 0.995
    with pytest.raises(GraphError, match="extra rotation covariances"):
        normalised_errors_of_draws(res, draws, capture, sig_p, sig_r, extra_rotation_covariance=extra[:3])


def test_shared_chain_is_an_ar1_process() -> None:
    rho = np.array([0.5, 0.3, 0.8, 0.0, 0.6])
    node, pair = shared_chain_precisions(rho)
    assert (node > 0).all() and (pair >= 0).all()
    Q = np.diag(node)
    for i, w in enumerate(pair):
        Q[i:i + 2, i:i + 2] += w * np.array([[1.0, -1.0], [-1.0, 1.0]])
    want = np.eye(len(node))
    for i in range(len(node)):
        for j in range(i + 1, len(node)):
            want[i, j] = want[j, i] = np.prod(rho[i:j])
    np.testing.assert_allclose(np.linalg.inv(Q), want, atol=1e-12)


@pytest.mark.parametrize("rho", [0.0, 0.4, 0.8])
def test_correlated_aerial_priors_keep_their_shared_error(rho: float) -> None:
    """A rigid walk (sure odometry) seen by 5 priors whose own errors are tiny: independent priors put its
    sigma at theirs (the graph averages every error away); correlated ones keep the shared error, whose mean
    over 5 AR(1) draws has variance sigma^2 / (1' R^-1 1)."""
    K = 21
    inputs, _ = _still_chain(K, (1e-7, 1e-6))
    sure = np.eye(6) * 1e12
    inputs.aerial = [AerialPrior(k, np.eye(4), sure) for k in (0, 5, 10, 15, 20)]
    sh, sv = 0.006, 0.002
    p = GraphParams(use_imu=False, use_gnss=False, aerial_noise="correlated", aerial_own_information_scale=1.0,
                    aerial_shared_sigma_horizontal_m=sh, aerial_shared_sigma_height_m=sv,
                    aerial_shared_sigma_tilt_deg=0.004, aerial_shared_sigma_yaw_deg=0.01, aerial_shared_correlation=rho,
                    **RELEASED_AS_GRAPH)
    res = optimize(inputs, p)
    ind = optimize(inputs, p.model_copy(update={"aerial_noise": "independent", "aerial_information_scale": 1.0}))
    assert res.covariance is not None and ind.covariance is not None
    R = rho ** np.abs(np.subtract.outer(np.arange(5), np.arange(5)))
    share = 1.0 / np.sum(np.linalg.inv(R))  # variance of the best estimate of a mean, in sigma^2
    for k in (0, 10, 20):
        np.testing.assert_allclose(np.diag(res.covariance[k])[3:], np.array([sh, sh, sv]) ** 2 * share, rtol=0.02)
        np.testing.assert_allclose(np.diag(res.covariance[k])[:3],
                                   np.radians([0.004, 0.004, 0.01]) ** 2 * share, rtol=0.02)
        assert ind.sigma_position_m[k] < 1e-5 < 0.5 * sh * np.sqrt(share) < res.sigma_position_m[k]
    np.testing.assert_allclose(res.trajectory.poses, inputs.T_map_lidar_init, atol=1e-9)


def test_odometry_block_scales_divide_their_blocks() -> None:
    K, n = 21, 20
    inputs, _ = _still_chain(K, (1e-4, 0.004))
    p = GraphParams(use_imu=False, use_gnss=False, aerial_information_scale=1.0, **PLAIN)
    one = optimize(inputs, p)
    both = optimize(inputs, p.model_copy(update={"odometry_rotation_information_scale": 0.25,
                                                 "odometry_translation_information_scale": 4.0}))
    assert one.covariance is not None and both.covariance is not None
    np.testing.assert_allclose(np.diag(both.covariance[n])[:3], np.diag(one.covariance[n])[:3] * 4.0, rtol=0.02)
    np.testing.assert_allclose(np.diag(both.covariance[n])[3:], np.diag(one.covariance[n])[3:] / 4.0, rtol=0.02)


@pytest.mark.parametrize("noise", ["independent", "correlated"])
def test_aerial_rotation_scale_divides_the_priors_rotation_block(noise: str) -> None:
    """An ALS prior's rotation block (with its cross terms) is scaled apart from its translation: a keyframe held
    by one prior (and a loose odometry edge to a second) has the prior's rotation covariance over the scale and
    its translation covariance as it was, whichever aerial model; a helmet keeps the registration's rotation."""
    from pathlib import Path

    import yaml

    from agloc.config import city_from_dict

    inputs, _ = _still_chain(2, (1.0, 10.0))
    rng = np.random.default_rng(7)
    A = rng.normal(size=(6, 6))
    H = A @ A.T * 1e2 + np.diag(np.r_[np.full(3, 1e7), np.full(3, 1e5)])  # cross terms between rotation and translation
    inputs.aerial = [AerialPrior(0, np.eye(4), H)]
    p = GraphParams(use_imu=False, use_gnss=False, **{**PLAIN, "aerial_noise": noise}, aerial_information_scale=1.0,
                    aerial_own_information_scale=1.0, aerial_shared_sigma_horizontal_m=1e-6,
                    aerial_shared_sigma_height_m=1e-6, aerial_shared_sigma_tilt_deg=1e-7, aerial_shared_sigma_yaw_deg=1e-7)
    one = optimize(inputs, p)
    wide = optimize(inputs, p.model_copy(update={"aerial_rotation_information_scale": 0.25}))
    assert one.covariance is not None and wide.covariance is not None
    S = np.diag(np.r_[np.full(3, 0.5), np.ones(3)])
    want = np.linalg.inv(S @ H @ S)
    np.testing.assert_allclose(wide.covariance[0], want, rtol=1e-3, atol=1e-12)
    np.testing.assert_allclose(one.covariance[0], np.linalg.inv(H), rtol=1e-3, atol=1e-12)
    assert wide.sigma_rotation_deg[0] > 1.8 * one.sigma_rotation_deg[0]
    np.testing.assert_allclose(inputs.aerial[0].information, H)  # the inputs are left as they were
    # a vehicle takes the field's default, a helmet keeps the registration's (agloc.sensors.profiles.PLATFORM_PROCESSING)
    cities = Path(__file__).resolve().parents[1] / "cities"
    assert city_from_dict(yaml.safe_load((cities / "wuhan.yaml").read_text())).processing.graph \
        .aerial_rotation_information_scale == 1.0
    assert city_from_dict(yaml.safe_load((cities / "sanfrancisco.yaml").read_text())).processing.graph \
        .aerial_rotation_information_scale == GraphParams().aerial_rotation_information_scale != 1.0


def test_released_variance_factor_scales_the_covariance_not_the_poses() -> None:
    """sigma0^2 of the released covariances: every marginal times the factor, sigmas times its root, the
    poses the same, and the posterior draws carry it (their covariance stays the released one)."""
    from agloc.graph.factor_graph import optimize, posterior_error_draws

    K = 15
    inputs, _ = _still_chain(K, (1e-4, 0.004))
    inputs.aerial.append(AerialPrior(K - 1, np.eye(4), np.diag(np.r_[np.full(3, 1e6), np.full(3, 1e4)])))
    p = GraphParams(use_imu=False, use_gnss=False, aerial_information_scale=1.0, **PLAIN)
    a = optimize(inputs, p)
    f = {"released_variance_factor_position": 0.64, "released_variance_factor_rotation": 0.81}
    b = optimize(inputs, p.model_copy(update=f))
    np.testing.assert_allclose(b.trajectory.poses, a.trajectory.poses, atol=1e-12)
    assert a.covariance is not None and b.covariance is not None
    s = np.r_[np.full(3, 0.9), np.full(3, 0.8)]
    np.testing.assert_allclose(b.covariance, a.covariance * np.outer(s, s), rtol=1e-9, atol=1e-18)
    np.testing.assert_allclose(b.sigma_position_m, 0.8 * a.sigma_position_m, rtol=1e-9)
    np.testing.assert_allclose(b.sigma_rotation_deg, 0.9 * a.sigma_rotation_deg, rtol=1e-9)
    res, draws = posterior_error_draws(inputs, p.model_copy(update=f), 800, seed=1)
    assert res.covariance is not None
    C = res.covariance[7]
    np.testing.assert_allclose(np.cov(draws[:, 7].T), C, rtol=0.15, atol=0.1 * np.abs(C).max())
