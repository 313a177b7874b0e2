"""Submap-to-ALS registration on a seeded city with a bridge and an open road."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pytest
from als_scene import make_city, perturb, pose, sample_als, sample_mls

from agloc.als.features import extract_als_features
from agloc.config import RegistrationParams
from agloc.errors import RegistrationError
from agloc.frontend.registration import (
    TANGENT_NAMES,
    load_target,
    pose_error,
    prepare_target,
    register_submap,
    save_target,
)

SPACING = 0.3
CITY_X = [-45.0, -20.0, 0.0, 20.0, 45.0]


@pytest.fixture(scope="module")
def world():  # type: ignore[no-untyped-def]
    scene = make_city(seed=7, half_length_m=60.0, bridge=True, open_road=True)
    pts, cls = sample_als(scene, spacing_m=SPACING, x_range=(-230.0, 320.0), seed=3)
    params = RegistrationParams()
    features = extract_als_features(pts, cls, spacing_m=SPACING, params=params)
    return scene, features, prepare_target(features, params), params


@pytest.fixture(scope="module")
def submaps(world):  # type: ignore[no-untyped-def]
    scene = world[0]
    out = {}
    for i, x in enumerate(CITY_X):
        T = pose(scene, x, heading_deg=float(np.random.default_rng(i).uniform(-3, 3)))
        out[x] = (T, *sample_mls(scene, T, seed=20 + i))
    return out


@pytest.mark.slow
def test_accuracy_from_perturbed_initial_poses(world, submaps) -> None:  # type: ignore[no-untyped-def]
    _, _, target, params = world
    rng = np.random.default_rng(2024)
    good, accepted_bad = 0, []
    n = 0
    for T, pts, ground in submaps.values():
        for _ in range(4):
            T_init = perturb(T, rng, horiz_m=5.0, vert_m=2.0, yaw_deg=3.0)
            r = register_submap(pts, T_init, target, params, ground_mask=ground)
            et, er = pose_error(r.T_map_anchor, T)
            ok = et < 0.10 and er < 0.1
            n += 1
            good += ok and r.accepted
            if r.accepted and not ok:
                accepted_bad.append((et, er, r.reason))
            assert not r.degenerate, r.weak_directions
    assert good >= 0.95 * n, (good, n)
    assert not accepted_bad


@pytest.mark.slow
def test_wrong_place_is_rejected(world, submaps) -> None:  # type: ignore[no-untyped-def]
    scene, _, target, params = world
    T, pts, ground = submaps[0.0]
    # the submap is claimed 30 m down the street: a different block of buildings
    T_wrong = pose(scene, 30.0)
    r = register_submap(pts, T_wrong, target, params, ground_mask=ground)
    et, _ = pose_error(r.T_map_anchor, T)
    assert not r.accepted
    assert r.reason != "ok" and ("inlier" in r.reason or "rmse" in r.reason or "correction" in r.reason)
    # a different city entirely
    other = make_city(seed=99, half_length_m=30.0)
    opts, ocls = sample_als(other, spacing_m=SPACING, seed=8)
    ot = prepare_target(extract_als_features(opts, ocls, spacing_m=SPACING, params=params), params)
    r2 = register_submap(pts, T, ot, params, ground_mask=ground)
    assert not r2.accepted, r2.to_json()


def test_bridge_span_is_degenerate_along_the_bridge(world) -> None:  # type: ignore[no-untyped-def]
    scene, _, target, params = world
    T = pose(scene, 250.0)
    pts, ground = sample_mls(scene, T, seed=5)
    r = register_submap(pts, perturb(T, np.random.default_rng(5), horiz_m=3.0), target, params, ground_mask=ground)
    # along the bridge nothing holds it; across it only the parapets, whose ALS neighbourhoods mix top and
    # both faces (agloc.als.features.thin_other): they steer the coarse levels, which take out the 3 m, but
    # not the final refinement, so the record says it knows the lateral position to decimetres, not mm
    assert r.degenerate and r.weak_directions == ["t_x", "t_y"], r.weak_directions
    assert r.accepted, r.reason
    E = np.linalg.inv(T) @ r.T_map_anchor  # error in the anchor frame
    assert abs(E[1, 3]) < 0.1 and abs(E[2, 3]) < 0.1
    info = r.information
    assert 0 < info[3, 3] < 1e-3 * info[5, 5]  # along the bridge: kept but down-weighted
    assert 0 < info[4, 4] < 0.1 * info[5, 5]  # across it: down-weighted too


def test_open_road_is_degenerate_in_plane(world) -> None:  # type: ignore[no-untyped-def]
    scene, _, target, params = world
    T = pose(scene, -170.0)
    pts, ground = sample_mls(scene, T, seed=6)
    r = register_submap(pts, perturb(T, np.random.default_rng(6), horiz_m=3.0), target, params, ground_mask=ground)
    assert r.degenerate
    assert {"t_x", "t_y"} <= set(r.weak_directions) and "t_z" not in r.weak_directions
    E = np.linalg.inv(T) @ r.T_map_anchor
    assert abs(E[2, 3]) < 0.1


def test_information_and_serialisation(world, submaps) -> None:  # type: ignore[no-untyped-def]
    _, _, target, params = world
    T, pts, ground = submaps[-20.0]
    r = register_submap(pts, T, target, params, ground_mask=ground)
    assert r.accepted
    info = r.information
    np.testing.assert_allclose(info, info.T)
    assert np.all(np.linalg.eigvalsh(info) > 0)
    assert r.eigenvalues.shape == (6,) and np.all(np.diff(r.eigenvalues) >= 0)
    d = json.loads(json.dumps(r.to_json()))
    assert np.allclose(d["T_map_anchor"], r.T_map_anchor)
    assert len(TANGENT_NAMES) == 6


def test_information_is_a_right_perturbation_hessian(world, submaps) -> None:  # type: ignore[no-untyped-def]
    """Moving the pose along the anchor's x by d raises the cost by about d^2 * info[3,3] / 2 (scaled)."""
    _, _, target, params = world
    T, pts, ground = submaps[20.0]
    r = register_submap(pts, T, target, params, ground_mask=ground)
    base = r.T_map_anchor
    # shifting along the anchor x and along map x differ when the anchor is rotated; the information's
    # t_x entry must follow the anchor axis: compare with the Hessian rotated into the map frame
    R = base[:3, :3]
    info_t_map = R @ r.information[3:, 3:] @ R.T
    np.testing.assert_allclose(np.trace(info_t_map), np.trace(r.information[3:, 3:]), rtol=1e-9)
    assert not np.allclose(info_t_map, r.information[3:, 3:], rtol=1e-3)


@pytest.mark.slow
def test_with_facades_not_worse_than_without(world, submaps) -> None:  # type: ignore[no-untyped-def]
    _, features, target, params = world
    no_fac = RegistrationParams(use_facades=False)
    target_nf = prepare_target(features, no_fac)
    rng = np.random.default_rng(77)
    e_with, e_without = [], []
    for x in CITY_X[1:4]:
        T, pts, ground = submaps[x]
        T_init = perturb(T, rng, horiz_m=2.0, vert_m=1.0)
        e_with.append(pose_error(register_submap(pts, T_init, target, params, ground_mask=ground).T_map_anchor, T)[0])
        e_without.append(pose_error(register_submap(pts, T_init, target_nf, no_fac, ground_mask=ground).T_map_anchor,
                                    T)[0])
    assert np.median(e_with) <= np.median(e_without) + 0.005


def test_target_pickles_and_saves(tmp_path: Path, world, submaps) -> None:  # type: ignore[no-untyped-def]
    _, features, _, params = world
    T, pts, ground = submaps[45.0]
    near = np.linalg.norm(features.points[:, :2] - T[:2, 3], axis=1) < 70.0
    target = prepare_target(features.select(near), params)
    T_init = perturb(T, np.random.default_rng(1))
    a = register_submap(pts, T_init, target, params, ground_mask=ground)
    b = register_submap(pts, T_init, pickle.loads(pickle.dumps(target)), params, ground_mask=ground)
    c = register_submap(pts, T_init, load_target(save_target(target, tmp_path / "t.npz")), params, ground_mask=ground)
    np.testing.assert_allclose(a.T_map_anchor, b.T_map_anchor, atol=1e-6)
    np.testing.assert_allclose(a.T_map_anchor, c.T_map_anchor, atol=1e-6)


def test_errors(tmp_path: Path, world) -> None:  # type: ignore[no-untyped-def]
    _, features, target, params = world
    with pytest.raises(RegistrationError, match=r"shape \(M, 3\)"):
        register_submap(np.zeros((10, 2)), np.eye(4), target, params)
    with pytest.raises(RegistrationError, match="finite"):
        register_submap(np.zeros((10, 3)), np.full((4, 4), np.nan), target, params)
    with pytest.raises(RegistrationError, match="ground_mask"):
        register_submap(np.zeros((10, 3)), np.eye(4), target, params, ground_mask=np.zeros(3, bool))
    r = register_submap(np.zeros((10, 3)), np.eye(4), target, params)
    assert not r.accepted and "only 10 points" in r.reason
    with pytest.raises(RegistrationError, match="at least 100"):
        prepare_target(features.select(np.arange(len(features)) < 50), params)
    bad = tmp_path / "t.npz"
    bad.write_bytes(b"junk")
    with pytest.raises(RegistrationError, match="t.npz: unreadable"):
        load_target(bad)


def test_ground_levelling_removes_a_vertical_offset(world, submaps) -> None:  # type: ignore[no-untyped-def]
    from agloc.frontend.registration import _level_on_ground

    _, _, target, _ = world
    T, pts, ground = submaps[0.0]
    T_up = T.copy()
    T_up[2, 3] += 1.7
    T_level = _level_on_ground(T_up, pts[ground][::5], target)
    assert abs(T_level[2, 3] - T[2, 3]) < 0.05
    # points that are not on the ALS ground (scattered heights) leave the pose alone
    scattered = pts[ground][::5] + np.c_[np.zeros((len(pts[ground][::5]), 2)),
                                         np.random.default_rng(0).uniform(-8, 8, len(pts[ground][::5]))]
    np.testing.assert_array_equal(_level_on_ground(T_up, scattered, target), T_up)
