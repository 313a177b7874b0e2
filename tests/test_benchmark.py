"""Benchmark scoring on hand-computed cases, and the two baselines on the tiny release."""

from __future__ import annotations

import numpy as np
import pytest
from _release_scene import build_release
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from agloc.benchmark import baseline_gnss, baseline_random, pose_errors, recall_at_k, score_fine, score_global
from agloc.cli import app
from agloc.errors import ReleaseError
from agloc.io import release_files as rf
from agloc.trajectory import make_T


@pytest.fixture(scope="module")
def release(tmp_path_factory):
    return build_release(tmp_path_factory.mktemp("bench"))


def test_recall_hand_computed():
    # 4 queries on a line, database items at 0, 100, 200, 300 m; radius 20 m
    Q = np.array([[0.0, 0, 0], [100, 0, 0], [200, 0, 0], [300, 0, 0]])
    D = Q + [5.0, 0, 0]
    ranking = np.array([
        [0, 1, 2],    # right at rank 1
        [0, 1, 2],    # right at rank 2
        [0, 1, 3],    # never right
        [-1, -1, -1],  # nothing submitted
    ])
    r = recall_at_k(Q, D, ranking, ks=(1, 2, 3), radius_m=20.0)
    assert r["recall@1"] == pytest.approx(1 / 4)
    assert r["recall@2"] == pytest.approx(2 / 4)
    assert r["recall@3"] == pytest.approx(2 / 4)
    assert r["queries"] == 4 and r["without_positive"] == 0


def test_recall_leaves_out_unanswerable_queries():
    Q = np.array([[0.0, 0, 0], [1000, 0, 0]])
    D = np.array([[10.0, 0, 0]])
    r = recall_at_k(Q, D, np.array([[0], [0]]), ks=(1,), radius_m=20.0)
    assert r["queries"] == 1 and r["without_positive"] == 1 and r["recall@1"] == 1.0


@pytest.mark.parametrize("axis", ["x", "y", "z"])
@pytest.mark.parametrize("deg", [3.0, -10.0, 25.0])
def test_rre_of_a_rotation_about_each_axis(axis, deg):
    R_gt = Rotation.from_euler("zyx", [40, -5, 12], degrees=True).as_matrix()
    T_gt = make_T(R_gt, np.array([10.0, 20.0, 3.0]))
    R_e = R_gt @ Rotation.from_euler(axis, deg, degrees=True).as_matrix()
    T_e = make_T(R_e, np.array([13.0, 24.0, 3.0]))
    rre, rte = pose_errors(T_gt, T_e)
    assert rre == pytest.approx(abs(deg), abs=1e-9)
    assert rte == pytest.approx(5.0)


def test_rre_sums_the_euler_angles():
    R = Rotation.from_euler("xyz", [2.0, -3.0, 4.0], degrees=True).as_matrix()
    rre, rte = pose_errors(np.eye(4), make_T(R, np.zeros(3)))
    assert rre == pytest.approx(9.0) and rte == 0.0


def _split_keys(release, split="eval"):
    qk, qp = rf.read_keyed_positions(release / "splits" / split / "queries.txt")
    dk, dp = rf.read_keyed_positions(release / "splits" / split / "database.txt")
    return qk, qp, dk, dp


def test_score_global_perfect_and_worst_rankings(release, tmp_path):
    qk, qp, dk, dp = _split_keys(release)
    dist = np.linalg.norm(qp[:, None] - dp[None], axis=2)
    best = [(q, [dk[j] for j in np.argsort(dist[i])[:20]]) for i, q in enumerate(qk)]
    rf.write_key_lists(tmp_path / "best.txt", best)
    res = score_global(release, tmp_path / "best.txt")
    assert res["overall"]["recall@1"] == 1.0 and res["per_sequence"]["testcity/loop2"]["recall@20"] == 1.0
    worst = [(q, [dk[j] for j in np.argsort(-dist[i])[:1]]) for i, q in enumerate(qk)]
    rf.write_key_lists(tmp_path / "worst.txt", worst[:3])  # 3 of 7 queries submitted, all wrong
    res = score_global(release, tmp_path / "worst.txt")
    assert res["overall"]["recall@20"] == 0.0 and res["queries_submitted"] == 3
    # a ranking that gets exactly the first 2 queries right at rank 1
    mixed = [(q, [dk[int(np.argmin(dist[i]))]]) if i < 2 else (q, [dk[int(np.argmax(dist[i]))]])
             for i, q in enumerate(qk)]
    rf.write_key_lists(tmp_path / "mixed.txt", mixed)
    assert score_global(release, tmp_path / "mixed.txt")["overall"]["recall@1"] == pytest.approx(2 / len(qk))


def test_score_global_refuses_unknown_keys(release, tmp_path):
    qk, _, dk, _ = _split_keys(release)
    (tmp_path / "r.txt").write_text(f"{qk[0]} testcity/loop2/999999\n")
    with pytest.raises(ReleaseError, match="not a database item"):
        score_global(release, tmp_path / "r.txt")
    (tmp_path / "r.txt").write_text(f"testcity/loop1/000000 {dk[0]}\n")
    with pytest.raises(ReleaseError, match="not a query"):
        score_global(release, tmp_path / "r.txt")


def test_baselines_write_rankings_gnss_beats_random(release, tmp_path):
    baseline_random(release, tmp_path / "random.txt", k=5, seed=3)
    baseline_gnss(release, tmp_path / "gnss.txt", k=5)
    rows = rf.read_key_lists(tmp_path / "random.txt")
    assert len(rows) == 7 and all(len(r) == 5 for _, r in rows)
    r_rand = score_global(release, tmp_path / "random.txt", ks=(1, 5))
    r_gnss = score_global(release, tmp_path / "gnss.txt", ks=(1, 5))
    assert r_gnss["overall"]["recall@1"] >= 0.8  # 2 m GNSS noise, 8 m positive radius
    assert r_gnss["overall"]["recall@1"] >= r_rand["overall"]["recall@1"]


def test_score_fine_per_region(release, tmp_path):
    seq = release / "testcity" / "loop2"
    poses = rf.read_poses(seq / "poses.txt")
    names = [r.image[:-4] for r in rf.read_patch_index(seq / "patch_index.txt")]
    dR = Rotation.from_euler("z", 4.0, degrees=True).as_matrix()
    lines = []
    for i, (n, T) in enumerate(zip(names, poses, strict=True)):
        E = T.copy()
        E[:3, :3] = T[:3, :3] @ dR
        E[:3, 3] += [1.0 if i % 2 else 3.0, 0.0, 0.0]
        lines.append(f"testcity/loop2/{n} " + " ".join(f"{v:.12f}" for v in E.reshape(16)))
    (tmp_path / "poses.txt").write_text("\n".join(lines) + "\n")
    res = score_fine(release, tmp_path / "poses.txt")
    reg = res["per_region"]["testcity"]
    assert reg["n"] == len(names)
    assert reg["rre_deg"]["mean"] == pytest.approx(4.0, abs=1e-6) and reg["rre_deg"]["std"] == pytest.approx(0, abs=1e-6)
    assert reg["rte_m"]["mean"] == pytest.approx(np.mean([1.0 if i % 2 else 3.0 for i in range(len(names))]))
    runner = CliRunner()
    out = runner.invoke(app, ["bench", "fine", "--release", str(release), "--poses", str(tmp_path / "poses.txt")])
    assert out.exit_code == 0 and "testcity" in out.output and "4.00" in out.output


def test_cli_baseline_and_global(release, tmp_path):
    runner = CliRunner()
    out = runner.invoke(app, ["bench", "baseline", "gnss", "--release", str(release), "--out", str(tmp_path / "g.txt")])
    assert out.exit_code == 0, out.output
    out = runner.invoke(app, ["bench", "global", "--release", str(release), "--ranking", str(tmp_path / "g.txt"),
                              "--json", str(tmp_path / "g.json")])
    assert out.exit_code == 0 and "testcity/loop2" in out.output and (tmp_path / "g.json").is_file()
    out = runner.invoke(app, ["bench", "baseline", "nope", "--release", str(release), "--out", str(tmp_path / "x")])
    assert out.exit_code == 1 and "unknown baseline" in out.output
