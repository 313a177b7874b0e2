"""Loop closures: footprint candidates, FPFH + RANSAC + GICP registration, consistency."""

from __future__ import annotations

import json

import numpy as np
import pytest
from als_scene import make_city, perturb, pose, sample_mls
from shapely.geometry import box

from agloc.config import LoopParams
from agloc.errors import RegistrationError
from agloc.loops import LoopResult, find_candidates, register_loop, reject_inconsistent
from agloc.registration import pose_error


@pytest.fixture(scope="module")
def street():  # type: ignore[no-untyped-def]
    scene = make_city(seed=7, half_length_m=60.0)
    TA = pose(scene, 0.0)
    A, _ = sample_mls(scene, TA, length_m=40.0, seed=1, lane_y_m=-2.0)
    # the revisit: driven the other way, minutes later, 4 m further on
    TB = pose(scene, 4.0, heading_deg=180.0)
    B, _ = sample_mls(scene, TB, length_m=40.0, seed=2, lane_y_m=-2.0)
    TC = pose(scene, 50.0)
    C, _ = sample_mls(scene, TC, length_m=40.0, seed=3)
    return {"A": (TA, A), "B": (TB, B), "C": (TC, C)}


def test_candidates_by_iou_and_time_gap() -> None:
    fps = [box(0, 0, 50, 20), box(5, 0, 55, 20), box(200, 0, 250, 20), box(2, 0, 52, 20), box(40, 0, 90, 20)]
    stamps = [0.0, 10.0, 60.0, 300.0, 400.0]
    params = LoopParams(iou_threshold=0.5, min_time_gap_s=30.0)
    pairs = find_candidates(fps, stamps, params)
    # 0-1 overlap but only 10 s apart; 0-3 and 1-3 are revisits; 4 overlaps 3 by too little
    assert pairs == [(0, 3), (1, 3)]
    assert find_candidates([], [], params) == []
    with pytest.raises(RegistrationError, match="2 footprints but 1 stamps"):
        find_candidates(fps[:2], [0.0], params)


def test_true_revisit_found_from_a_poor_prior(street) -> None:  # type: ignore[no-untyped-def]
    (TA, A), (TB, B) = street["A"], street["B"]
    true = np.linalg.inv(TA) @ TB
    prior = perturb(true, np.random.default_rng(0), horiz_m=7.0, vert_m=1.0, yaw_deg=12.0)
    r = register_loop(A, B, prior, LoopParams(), i=0, j=1)
    assert r.accepted, r.reason
    et, er = pose_error(r.T_i_j, true)
    assert et < 0.10 and er < 0.1, (et, er, r.method)
    assert r.fitness > 0.5
    info = r.information
    np.testing.assert_allclose(info, info.T)
    assert np.all(np.linalg.eigvalsh(info) > 0)
    json.dumps(r.to_dict())


def test_false_loop_rejected(street) -> None:  # type: ignore[no-untyped-def]
    A, C = street["A"][1], street["C"][1]
    # the prior claims C was recorded where A was: it was 50 m away
    prior = perturb(np.eye(4), np.random.default_rng(1), horiz_m=3.0)
    r = register_loop(A, C, prior, LoopParams(), i=0, j=2)
    assert not r.accepted
    assert r.reason != "ok"


def _loop(i: int, j: int, T: np.ndarray) -> LoopResult:
    return LoopResult(i, j, T, np.eye(6), 0.9, 0.05, True, "ok")


def test_reject_inconsistent_keeps_the_agreeing_loops(rng: np.random.Generator) -> None:
    truth = [np.eye(4) for _ in range(6)]
    for k, T in enumerate(truth):
        T[:3, 3] = [20.0 * k, 0.0, 0.0]
    # initial poses drift by a common offset of 3 m from submap 3 on
    init = [T.copy() for T in truth]
    for T in init[3:]:
        T[:3, 3] += [3.0, -1.0, 0.0]
    loops = [_loop(0, 3, np.linalg.inv(truth[0]) @ truth[3]), _loop(1, 4, np.linalg.inv(truth[1]) @ truth[4]),
             _loop(2, 5, np.linalg.inv(truth[2]) @ truth[5])]
    bogus = np.linalg.inv(truth[0]) @ truth[5]
    bogus[:3, 3] += [6.0, 4.0, 0.0]
    loops.append(_loop(0, 5, bogus))
    out = reject_inconsistent(loops, init)
    assert [lp.accepted for lp in out] == [True, True, True, False]
    assert "inconsistent" in out[3].reason
    assert loops[3].accepted  # inputs untouched
    with pytest.raises(RegistrationError, match="outside"):
        reject_inconsistent([_loop(0, 9, np.eye(4)), _loop(1, 2, np.eye(4))], init)


def test_register_loop_input_errors() -> None:
    with pytest.raises(RegistrationError, match=r"points_i must have shape"):
        register_loop(np.zeros((5, 2)), np.zeros((5, 3)), np.eye(4), LoopParams())
    with pytest.raises(RegistrationError, match="finite"):
        register_loop(np.zeros((5, 3)), np.zeros((5, 3)), np.full((4, 4), np.nan), LoopParams())
    r = register_loop(np.zeros((5, 3)), np.zeros((500, 3)), np.eye(4), LoopParams())
    assert not r.accepted and "too few points" in r.reason
