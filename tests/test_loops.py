"""Loop closures: footprint candidates, prior-first GICP, FPFH + RANSAC + GICP registration, consistency."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from als_scene import make_city, perturb, pose, sample_mls
from shapely.geometry import box

from agloc.build.records import LoopRecord
from agloc.config import LoopParams
from agloc.errors import RegistrationError
from agloc.frontend import loops
from agloc.frontend.loops import (
    find_candidates,
    prepare_submap,
    register_loop,
    reject_inconsistent,
    reject_inconsistent_records,
    revisit_groups,
)
from agloc.frontend.registration import pose_error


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
    assert find_candidates(fps, stamps, params, max_per_submap=None) == pairs
    assert find_candidates([], [], params) == []
    with pytest.raises(RegistrationError, match="2 footprints but 1 stamps"):
        find_candidates(fps[:2], [0.0], params)
    with pytest.raises(RegistrationError, match="max_per_submap"):
        find_candidates(fps, stamps, params, max_per_submap=0)


def test_candidates_bounded_per_submap() -> None:
    # a 10-submap street driven three times, submaps every 10 m, 50 m long: each submap overlaps ~7
    # of every other pass, so all pairs grow with the square of the passes
    fps = [box(10.0 * k, 0, 10.0 * k + 50, 20) for _ in range(3) for k in range(10)]
    stamps = [100.0 * p + 5.0 * k for p in range(3) for k in range(10)]
    params = LoopParams(iou_threshold=0.3, min_time_gap_s=30.0)
    everything = find_candidates(fps, stamps, params, max_per_submap=None)
    bounded = find_candidates(fps, stamps, params, max_per_submap=2)
    assert set(bounded) < set(everything)
    assert len(bounded) <= 2 * len(fps)
    # every submap keeps its best partners: those of the same place on the other passes
    for s in range(len(fps)):
        same_place = {t for t in range(s % 10, len(fps), 10) if t != s}
        assert same_place <= {b for a, b in bounded if a == s} | {a for a, b in bounded if b == s}


def test_true_revisit_found_from_a_poor_prior(street) -> None:  # type: ignore[no-untyped-def]
    (TA, A), (TB, B) = street["A"], street["B"]
    true = np.linalg.inv(TA) @ TB
    prior = perturb(true, np.random.default_rng(0), horiz_m=7.0, vert_m=1.0, yaw_deg=12.0)
    r = register_loop(A, B, prior, LoopParams(), i=0, j=1)
    assert r.accepted, r.reason
    assert r.method == "fpfh-ransac"  # GICP alone cannot correct 7 m and 12 deg: the global stage ran
    et, er = pose_error(r.T_i_j, true)
    assert et < 0.10 and er < 0.1, (et, er, r.method)
    assert r.fitness > 0.5
    info = r.information
    np.testing.assert_allclose(info, info.T)
    assert np.all(np.linalg.eigvalsh(info) > 0)
    assert json.loads(json.dumps(r.to_json()))["method"] == "fpfh-ransac"


@pytest.mark.parametrize(("horiz_m", "yaw_deg", "method"), [(0.3, 0.5, "prior-only"), (2.0, 3.0, "fpfh-ransac")])
def test_prior_first(street, horiz_m: float, yaw_deg: float, method: str) -> None:  # type: ignore[no-untyped-def]
    """A prior GICP barely corrects is the answer without the global stage; one it moved far is checked by it."""
    (TA, A), (TB, B) = street["A"], street["B"]
    true = np.linalg.inv(TA) @ TB
    prior = perturb(true, np.random.default_rng(2), horiz_m=horiz_m, vert_m=0.2, yaw_deg=yaw_deg)
    r = register_loop(A, B, prior, LoopParams())
    both = register_loop(A, B, prior, LoopParams(), prior_first=False)
    assert r.accepted and both.accepted, (r.reason, both.reason)
    assert r.method == method
    for res in (r, both):
        et, er = pose_error(res.T_i_j, true)
        assert et < 0.05 and er < 0.05, (et, er, res.method)
    np.testing.assert_allclose(r.T_i_j, both.T_i_j, atol=1e-3)
    assert abs(r.fitness - both.fitness) < 0.01


def test_loop_threads_are_the_configured_ones_and_agree_with_one(street, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    """small_gicp's calls of a loop take ``num_threads`` (a revisit's pairs run one after the other on one
    core otherwise); the registration agrees with the one-thread one."""
    import small_gicp

    (TA, A), (TB, B) = street["A"], street["B"]
    prior = perturb(np.linalg.inv(TA) @ TB, np.random.default_rng(2), horiz_m=0.3, vert_m=0.2, yaw_deg=0.5)
    seen: list[int] = []
    for name in ("preprocess_points", "align"):
        real = getattr(small_gicp, name)

        def recording(*args, _real=real, **kwargs):  # type: ignore[no-untyped-def]
            seen.append(kwargs.get("num_threads", 1))
            return _real(*args, **kwargs)

        monkeypatch.setattr(small_gicp, name, recording)
    results = {}
    for n in (1, 2):
        loops.clear_cache()
        seen.clear()
        results[n] = register_loop(A, B, prior, LoopParams(num_threads=n))
        assert seen and set(seen) == {n}
    loops.clear_cache()
    assert results[1].accepted and results[2].accepted
    et, er = pose_error(results[2].T_i_j, results[1].T_i_j)
    assert et < 1e-4 and er < 1e-4, (et, er)


def test_prepared_submaps_are_cached(street, monkeypatch: pytest.MonkeyPatch) -> None:  # type: ignore[no-untyped-def]
    A = street["A"][1]
    params = LoopParams()
    loops.clear_cache()
    calls: list[int] = []
    real = loops._prepare

    def counting(points: np.ndarray, p: LoopParams) -> loops.PreparedSubmap:
        calls.append(len(points))
        return real(points, p)

    monkeypatch.setattr(loops, "_prepare", counting)
    got: list[loops.PreparedSubmap] = []
    threads = [threading.Thread(target=lambda: got.append(prepare_submap(A, params))) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(calls) == 1 and all(g is got[0] for g in got)  # four threads at once: computed once
    assert prepare_submap(A.copy(), params) is got[0]  # keyed by content, not identity
    assert prepare_submap(A, LoopParams(voxel_m=0.6)) is not got[0]
    moved = A.copy()
    moved[0, 0] += 0.01
    assert prepare_submap(moved, params) is not got[0]
    assert len(calls) == 3
    kp, feat = got[0].features()
    assert got[0].features()[1] is feat and len(kp.points) == feat.data.shape[1] >= 3
    loops.clear_cache()


def test_false_loop_rejected(street) -> None:  # type: ignore[no-untyped-def]
    A, C = street["A"][1], street["C"][1]
    # the prior claims C was recorded where A was: it was 50 m away
    prior = perturb(np.eye(4), np.random.default_rng(1), horiz_m=3.0)
    r = register_loop(A, C, prior, LoopParams(), i=0, j=2)
    assert not r.accepted
    assert r.reason != "ok"


def _loop(i: int, j: int, T: np.ndarray) -> LoopRecord:
    return LoopRecord(i, j, -1, -1, T, np.eye(6), 0.9, 0.05, True, "ok")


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


def test_reject_inconsistent_records() -> None:
    """The same verdicts over loop records, submaps named by id, not by position."""
    truth = [np.eye(4) for _ in range(4)]
    for k, T in enumerate(truth):
        T[:3, 3] = [20.0 * k, 0.0, 0.0]
    subs = {10 + k: T for k, T in enumerate(truth)}

    def rec(i: int, j: int, shift: float) -> LoopRecord:
        T = np.linalg.inv(truth[i - 10]) @ truth[j - 10]
        T[0, 3] += shift
        return LoopRecord(i, j, 0, 1, T, np.eye(6), 0.9, 0.05, True, "ok")

    recs = [rec(10, 12, 0.0), rec(11, 13, 0.1), rec(10, 13, 0.05), rec(11, 12, 5.0)]
    out = reject_inconsistent_records(recs, subs)
    assert [r.accepted for r in out] == [True, True, True, False]
    assert "inconsistent" in out[3].reason and out[3].anchor_j == 1
    assert recs[3].accepted
    # the JSON round trip the loop files go through keeps every field
    back = LoopRecord.from_json(out[3].to_json())
    assert back.to_json() == out[3].to_json() and np.allclose(back.T_i_j, out[3].T_i_j)
    with pytest.raises(RegistrationError, match="not in the submap index"):
        reject_inconsistent_records([LoopRecord(10, 99, 0, 1, np.eye(4), np.eye(6), 0.9, 0.05, True, "ok")], subs)


def test_register_loop_input_errors() -> None:
    with pytest.raises(RegistrationError, match=r"points_i must have shape"):
        register_loop(np.zeros((5, 2)), np.zeros((5, 3)), np.eye(4), LoopParams())
    with pytest.raises(RegistrationError, match="finite"):
        register_loop(np.zeros((5, 3)), np.zeros((5, 3)), np.full((4, 4), np.nan), LoopParams())
    r = register_loop(np.zeros((5, 3)), np.zeros((500, 3)), np.eye(4), LoopParams())
    assert not r.accepted and "too few points" in r.reason


def test_consistency_is_checked_within_each_revisit() -> None:
    """Two revisits correct different drifts (3 m apart, beyond consistency_m): both keep their loops;
    a loop that disagrees with the rest of its own revisit is rejected."""
    truth = [np.eye(4) for _ in range(40)]
    for k, T in enumerate(truth):
        T[:3, 3] = [10.0 * k, 0.0, 0.0]
    init = [T.copy() for T in truth]
    for k in range(20, 40):
        init[k][:3, 3] += [1.0, 0.5, 0.0] if k < 30 else [4.0, -1.0, 0.0]  # drift of each revisit
    subs = {k: init[k] for k in range(40)}
    pairs = [(0, 20), (1, 21), (2, 22), (3, 23), (10, 30), (11, 31), (12, 32)]
    recs = []
    for i, j in pairs:
        T = np.linalg.inv(truth[i]) @ truth[j]
        if (i, j) == (2, 22):
            T[:3, 3] += [5.0, 3.0, 0.0]  # a false loop inside the first revisit
        recs.append(LoopRecord(i, j, i, j, T, np.eye(6), 0.8, 0.05, True, "ok"))
    assert revisit_groups(pairs, 3) == [[0, 1, 2, 3], [4, 5, 6]]
    out = reject_inconsistent_records(recs, subs)
    assert [r.accepted for r in out] == [True, True, False, True, True, True, True]
    everything = reject_inconsistent_records(recs, subs, revisit_gap=None)  # one check over the sequence
    assert sum(r.accepted for r in everything) < 6  # would lose one revisit's true loops
