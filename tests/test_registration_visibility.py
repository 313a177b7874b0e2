"""The refinement refuses matches to ALS surfaces that face away from the scanner (issue 27).

A street scanner under a ramped footbridge sees the deck's underside, 0.25 m below the top the ALS
sees: inside the match distance, and along the ramp's tilted normal it pulls the submap sideways.
The scene is built by hand (ground, four walls, the deck), the deck's surfaces exactly known.
"""

from __future__ import annotations

import numpy as np
import pytest

from agloc.als.features import KIND_FACADE, KIND_GROUND, KIND_OTHER, KIND_ROOF, AlsFeatures
from agloc.config import RegistrationParams
from agloc.errors import RegistrationError
from agloc.frontend.registration import (
    _back_facing,
    _view_directions,
    pose_error,
    prepare_target,
    register_submap,
)

SLOPE = np.deg2rad(20.0)  # the deck rises along y
N_DECK = np.array([0.0, -np.sin(SLOPE), np.cos(SLOPE)])  # its top's normal, oriented up
DECK_X = (-6.0, 6.0)  # across the street (x): 12 m wide
DECK_Y = (-4.0, 4.0)
THICKNESS = 0.25


def _grid(u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.meshgrid(u, v, indexing="ij")
    return a.ravel(), b.ravel()


def _deck(y: np.ndarray, x: np.ndarray, offset: float) -> np.ndarray:
    """Points on the deck's top (offset 0) or underside (offset -THICKNESS along its normal)."""
    z = 5.0 + np.tan(SLOPE) * y
    return np.stack([x, y, z], 1) + offset * N_DECK


def _scene(step: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Surfaces (points, normals): ground z=0 over 60 x 60 m, walls at x = +-10 and y = +-25."""
    pts, nrm = [], []
    x, y = _grid(np.arange(-30, 30, step), np.arange(-30, 30, step))
    pts.append(np.stack([x, y, np.zeros_like(x)], 1))
    nrm.append(np.tile([0.0, 0.0, 1.0], (len(x), 1)))
    for wx in (-10.0, 10.0):
        yy, zz = _grid(np.arange(-30, 30, step), np.arange(0.2, 12, step))
        pts.append(np.stack([np.full_like(yy, wx), yy, zz], 1))
        nrm.append(np.tile([-np.sign(wx), 0.0, 0.0], (len(yy), 1)))  # facing the street
    for wy in (-25.0, 25.0):
        xx, zz = _grid(np.arange(-10, 10, step), np.arange(0.2, 12, step))
        pts.append(np.stack([xx, np.full_like(xx, wy), zz], 1))
        nrm.append(np.tile([0.0, -np.sign(wy), 0.0], (len(xx), 1)))
    return pts, nrm


def _als(params: RegistrationParams, step: float = 0.35) -> AlsFeatures:
    """The ALS side: walls as the pipeline completes them (façade kind and weight), the deck's top."""
    rng = np.random.default_rng(1)
    pts, nrm = _scene(step)
    kinds = [KIND_GROUND] + [KIND_FACADE] * 4
    yd, xd = _grid(np.arange(*DECK_Y, step), np.arange(*DECK_X, step))
    pts.append(_deck(yd, xd, 0.0))
    nrm.append(np.tile(N_DECK, (len(yd), 1)))
    kinds.append(KIND_OTHER)
    P = np.concatenate(pts) + rng.normal(0, 0.01, (sum(len(p) for p in pts), 3))
    kind = np.concatenate([np.full(len(p), k, np.uint8) for p, k in zip(pts, kinds, strict=True)])
    weight = np.where(kind == KIND_FACADE, params.facade_weight, 1.0).astype(np.float32)
    return AlsFeatures(P, np.concatenate(nrm).astype(np.float32), kind, weight, step)


def _mls(step: float = 0.2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (M, 3), ground (M,), viewpoints (K, 3)) in the map frame: a drive along y at z = 1.8 m."""
    rng = np.random.default_rng(2)
    pts, _ = _scene(step)
    keep = [np.abs(pts[0][:, 0]) < 10]  # the street's ground
    keep += [np.abs(p[:, 1]) < 20 for p in pts[1:3]] + [np.ones(len(p), bool) for p in pts[3:]]
    pts = [p[k] for p, k in zip(pts, keep, strict=True)]
    yd, xd = _grid(np.arange(*DECK_Y, step), np.arange(*DECK_X, step))
    under = _deck(yd, xd, -THICKNESS)
    P = np.concatenate(pts + [under])
    P += rng.normal(0, 0.01, P.shape)
    ground = np.zeros(len(P), bool)
    ground[: len(pts[0])] = True
    views = np.stack([np.zeros(21), np.linspace(-20, 20, 21), np.full(21, 1.8)], 1)
    return P, ground, views


@pytest.fixture(scope="module")
def scene():  # type: ignore[no-untyped-def]
    params = RegistrationParams(refine_iterations=30)
    return _als(params), _mls(), params


def _judged(pts: np.ndarray, normals: np.ndarray, kind: np.ndarray) -> list[bool]:
    """The back-facing rule on ALS points (N, 3) with their normals and kinds, each matched by itself,
    seen from a scanner at (0, 0, 1.8)."""
    params = RegistrationParams()
    # a target needs 100 points: pad far away
    pad = np.column_stack([np.linspace(500, 600, 120), np.zeros(120), np.zeros(120)])
    f = AlsFeatures(np.concatenate([pts, pad]), np.concatenate([normals, np.tile([0, 0, 1.0], (120, 1))]),
                    np.concatenate([kind, np.full(120, KIND_GROUND, np.uint8)]), np.ones(len(pts) + 120, np.float32),
                    0.5)
    target = prepare_target(f, params)
    idx = target.fine_tree.query(pts)[1]
    view = _view_directions(pts, np.array([[0.0, 0.0, 1.8]]))
    assert view is not None
    return _back_facing(np.eye(4), idx, np.ones(len(pts), bool), view, target, params).tolist()


def test_back_facing_rule_on_known_normals() -> None:
    """Only surfaces whose side is known are judged: façades (outward) and non-vertical normals (up)."""
    pts = np.array([[0, 0, 5.0], [0, 0, 0.0], [5, 0, 1.0], [-5, 0, 1.0], [0, 5, 1.0], [0, 0, 3.0]])
    normals = np.array([[0, 0, 1.0], [0, 0, 1.0], [-1, 0, 0.0], [-1, 0, 0.0], [1, 0, 0.0], [0, 0, 1.0]])
    kind = np.array([KIND_OTHER, KIND_GROUND, KIND_FACADE, KIND_FACADE, KIND_OTHER, KIND_ROOF], np.uint8)
    back = _judged(pts, normals, kind)
    # the deck above the scanner: back; the ground below it: facing; a façade facing the scanner
    # (x=5, normal -x): facing; the same façade behind the scanner (x=-5, normal -x): back; a vertical
    # "other" surface: side unknown, kept; a roof above the scanner: back
    assert back == [True, False, False, True, False, True]
    assert _view_directions(pts, None) is None


def test_deck_underside_does_not_pull_the_submap(scene) -> None:  # type: ignore[no-untyped-def]
    als, (pts, ground, views), params = scene
    target = prepare_target(als, params)
    T_true = np.eye(4)
    T_true[:3, 3] = [3.0, -2.0, 0.0]  # the anchor frame: the map moved by this
    T_anchor_map = np.linalg.inv(T_true)
    pts_a = pts @ T_anchor_map[:3, :3].T + T_anchor_map[:3, 3]
    views_a = views @ T_anchor_map[:3, :3].T + T_anchor_map[:3, 3]
    T_init = T_true.copy()
    T_init[:3, 3] += [0.05, -0.04, 0.02]
    seen = register_submap(pts_a, T_init, target, params, ground_mask=ground, viewpoints_anchor=views_a)
    blind = register_submap(pts_a, T_init, target, params, ground_mask=ground)
    off = register_submap(pts_a, T_init, target, params.model_copy(update={"refuse_back_facing": False}),
                          ground_mask=ground, viewpoints_anchor=views_a)
    e_seen, e_blind, e_off = (pose_error(r.T_map_anchor, T_true)[0] for r in (seen, blind, off))
    assert seen.accepted and blind.accepted
    # without the rule the underside pulls the pose up the ramp (0.70 m here, until it lies on the top:
    # the walls are completed façades at their low weight); with it the pose stays within millimetres
    assert e_blind > 0.01, e_blind
    assert e_seen < 0.3 * e_blind, (e_seen, e_blind)
    assert e_seen < 0.005, e_seen
    # no viewpoints and the rule switched off are the same registration
    assert e_off == pytest.approx(e_blind, abs=1e-9)  # (small_gicp's threads sum in any order)


def test_viewpoints_are_checked(scene) -> None:  # type: ignore[no-untyped-def]
    als, (pts, ground, _), params = scene
    target = prepare_target(als, params)
    with pytest.raises(RegistrationError, match="viewpoints_anchor"):
        register_submap(pts, np.eye(4), target, params, viewpoints_anchor=np.zeros((3, 2)))
    with pytest.raises(RegistrationError, match="viewpoints_anchor"):
        register_submap(pts, np.eye(4), target, params, viewpoints_anchor=np.full((3, 3), np.nan))


def test_back_facing_rule_judges_vertical_surfaces_whose_side_is_known() -> None:
    """A near-vertical 'other' surface turned to its seen side (KIND_OTHER_FACING) is judged as a façade:
    the inner face of a pier seen from the street behind it is refused, the same face in front kept; with
    its side unknown (KIND_OTHER) both are kept."""
    from agloc.als.features import KIND_OTHER_FACING

    pts = np.array([[0, 5, 1.0], [0, -5, 1.0], [0, 5, 1.5], [0, -5, 1.5]])
    normals = np.array([[0, 1, 0.0], [0, 1, 0.0], [0, 1, 0.0], [0, 1, 0.0]])
    kind = np.array([KIND_OTHER_FACING, KIND_OTHER_FACING, KIND_OTHER, KIND_OTHER], np.uint8)
    assert _judged(pts, normals, kind) == [True, False, False, False]
