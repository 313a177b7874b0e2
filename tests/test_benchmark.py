"""Benchmark scoring on hand-computed cases, and the two baselines on the tiny release."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from agloc.bench.global_localization import (
    baseline_gnss,
    baseline_random,
    chance_recall,
    pose_errors,
    recall_at_k,
    score_fine,
    score_global,
)
from agloc.cli import app
from agloc.errors import ReleaseError
from agloc.io import release_files as rf
from agloc.trajectory import make_T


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


def test_chance_recall_hand_computed():
    # one positive among 10: a random first item is it with probability 1/10; ten items always hold it
    assert chance_recall(np.array([1]), np.array([10]), 1)[0] == pytest.approx(0.1)
    assert chance_recall(np.array([1]), np.array([10]), 10)[0] == pytest.approx(1.0)
    # two positives among 10, two draws: 1 - C(8, 2) / C(10, 2)
    assert chance_recall(np.array([2]), np.array([10]), 2)[0] == pytest.approx(1 - 28 / 45)
    r = recall_at_k(np.zeros((1, 3)), np.array([[1.0, 0, 0], [50, 0, 0], [60, 0, 0], [70, 0, 0]]),
                    np.array([[1, 0, 2]]), ks=(1, 2), radius_m=5.0)
    assert r["chance"]["recall@1"] == pytest.approx(0.25) and r["chance"]["recall@2"] == pytest.approx(0.5)
    assert r["recall@1"] == 0.0 and r["recall@2"] == 1.0


def _split_keys(release, split="test"):
    qk, qp = rf.read_keyed_positions(release / "splits" / split / "queries.txt")
    dk, dp = rf.read_keyed_positions(release / "splits" / split / "database.txt")
    return qk, qp, dk, dp


def _best(release, split="test", k=20):
    """Per query its positives first (nearest first), then the other items by distance."""
    qk, qp, dk, dp = _split_keys(release, split)
    pos = dict(rf.read_key_lists(release / "splits" / split / "positives.txt"))
    dist = np.linalg.norm(qp[:, None] - dp[None], axis=2)
    rows = []
    for i, q in enumerate(qk):
        order = [dk[j] for j in np.argsort(dist[i])]
        rows.append((q, (sorted(pos[q], key=order.index) + [d for d in order if d not in pos[q]])[:k]))
    return rows


def test_the_database_is_the_city_map(release):
    """Test queries are images of the held-out region; the database is every map item of the city."""
    qk, qp, dk, dp = _split_keys(release)
    items, _ = rf.read_keyed_positions(release / "testcity" / "map" / "items.txt")
    assert dk == items and all(k.startswith("testcity/map/") for k in dk)
    assert len(qk) == 9 and all(p[0] >= 26.0 for p in qp)  # one per 6 m of each pass inside x >= 26 m
    assert {k.split("/")[1] for k in qk} == {"loop1", "loop2", "loop3"}


def test_score_global_perfect_and_worst_rankings(release, tmp_path):
    qk, qp, dk, dp = _split_keys(release)
    rf.write_key_lists(tmp_path / "best.txt", _best(release))
    res = score_global(release, tmp_path / "best.txt")
    assert res["overall"]["recall@1"] == 1.0 and res["per_sequence"]["testcity/loop2"]["recall@20"] == 1.0
    assert res["per_region"]["testcity/east"]["recall@1"] == 1.0 and res["database"] == "map"
    assert res["coverage"] == {"scored": 9, "expected": 9, "missing": 0, "fraction": 1.0} and not res["partial"]
    # the chance level is the one splits.json records for the split
    doc = json.loads((release / "splits" / "splits.json").read_text())
    assert res["overall"]["chance"]["recall@5"] == pytest.approx(doc["splits"]["test"]["chance"]["recall@5"])
    assert 0.0 < res["overall"]["chance"]["recall@1"] < 0.5
    dist = np.linalg.norm(qp[:, None] - dp[None], axis=2)
    worst = [(q, [dk[j] for j in np.argsort(-dist[i])[:20]]) for i, q in enumerate(qk)]
    rf.write_key_lists(tmp_path / "worst.txt", worst[:3])  # 3 of 9 queries submitted, all wrong
    with pytest.raises(ReleaseError, match=r"3 of 9 queries submitted, 6 missing .*--allow-partial"):
        score_global(release, tmp_path / "worst.txt")
    res = score_global(release, tmp_path / "worst.txt", allow_partial=True)
    assert res["overall"]["recall@20"] == 0.0 and res["queries_submitted"] == 3 and res["partial"]
    assert res["coverage"]["missing"] == 6
    # a ranking that gets exactly the first 2 queries right at rank 1
    best = _best(release)
    mixed = [best[i] if i < 2 else w for i, w in enumerate(worst)]
    rf.write_key_lists(tmp_path / "mixed.txt", mixed)
    assert score_global(release, tmp_path / "mixed.txt")["overall"]["recall@1"] == pytest.approx(2 / len(qk))


def test_recall_excluded_items_skipped():
    Q = np.array([[0.0, 0, 0]])
    D = np.array([[1.0, 0, 0], [2.0, 0, 0], [500.0, 0, 0]])
    # item 0 is excluded: item 1 (a positive) at position 2 of the list is rank 1
    r = recall_at_k(Q, D, np.array([[0, 1, 2]]), ks=(1,), radius_m=5.0, excluded=[{0}])
    assert r["recall@1"] == 1.0
    # the chance level draws from the two items left: one of them a positive
    assert r["chance"]["recall@1"] == pytest.approx(0.5)
    # with every nearby item excluded the query has no positive and is left out
    r = recall_at_k(Q, D, np.array([[0, 1, 2]]), ks=(1,), radius_m=5.0, excluded=[{0, 1}])
    assert r["queries"] == 0 and r["without_positive"] == 1


def test_score_global_refuses_unknown_keys_short_and_repeated_rankings(release, tmp_path):
    qk, _, dk, _ = _split_keys(release)
    (tmp_path / "r.txt").write_text(f"{qk[0]} testcity/map/999999\n")
    with pytest.raises(ReleaseError, match="needs at least 20"):
        score_global(release, tmp_path / "r.txt", allow_partial=True)
    with pytest.raises(ReleaseError, match="not a database item"):
        score_global(release, tmp_path / "r.txt", ks=(1,), allow_partial=True)
    (tmp_path / "r.txt").write_text(f"testcity/loop1/000000 {dk[0]}\n")
    with pytest.raises(ReleaseError, match="not a query"):
        score_global(release, tmp_path / "r.txt", ks=(1,), allow_partial=True)
    rows = _best(release)
    assert all(len(items) == 20 for _, items in rows)
    rf.write_key_lists(tmp_path / "short.txt", [(q, items[:9]) for q, items in rows])
    with pytest.raises(ReleaseError, match=r"line 1: 9 database items .* recall@10 needs at least 10"):
        score_global(release, tmp_path / "short.txt", ks=(1, 5, 10))
    assert score_global(release, tmp_path / "short.txt", ks=(1, 5))["overall"]["recall@5"] == 1.0
    rf.write_key_lists(tmp_path / "dup.txt", [(q, [items[0], *items[:19]]) for q, items in rows])
    with pytest.raises(ReleaseError, match="ranked twice"):
        score_global(release, tmp_path / "dup.txt")
    with pytest.raises(ReleaseError, match="has no 'eval' split; it has: train, test"):
        score_global(release, tmp_path / "dup.txt", split="eval")


def test_random_rankings_average_to_the_chance_level(release, tmp_path):
    """The chance level is what random rankings score on average (200 seeds), to sampling error."""
    r1, r5 = [], []
    for seed in range(200):
        baseline_random(release, tmp_path / "random.txt", k=5, seed=seed)
        res = score_global(release, tmp_path / "random.txt", ks=(1, 5))
        r1.append(res["overall"]["recall@1"])
        r5.append(res["overall"]["recall@5"])
    chance = res["overall"]["chance"]
    # 9 queries a draw: the mean of 200 draws has a standard error of about 0.011 at these rates
    assert np.mean(r1) == pytest.approx(chance["recall@1"], abs=0.04)
    assert np.mean(r5) == pytest.approx(chance["recall@5"], abs=0.04)


def test_baselines_write_rankings_gnss_beats_random(release, tmp_path):
    baseline_random(release, tmp_path / "random.txt", k=5, seed=3)
    baseline_gnss(release, tmp_path / "gnss.txt", k=5)
    rows = rf.read_key_lists(tmp_path / "random.txt")
    assert len(rows) == 9 and all(len(r) == 5 for _, r in rows)
    r_rand = score_global(release, tmp_path / "random.txt", ks=(1, 5))
    r_gnss = score_global(release, tmp_path / "gnss.txt", ks=(1, 5))
    assert r_gnss["overall"]["recall@1"] >= 0.8  # 2 m GNSS noise, 8 m positive radius
    assert r_gnss["overall"]["recall@1"] >= r_rand["overall"]["recall@1"]


def test_bench_global_cli_prints_chance_and_writes_markdown_and_table(release, tmp_path):
    baseline_random(release, tmp_path / "random.txt", seed=1)
    baseline_gnss(release, tmp_path / "gnss.txt")
    runner = CliRunner()
    for name in ("random", "gnss"):
        out = runner.invoke(app, ["bench", "global", "--release", str(release), "--ranking",
                                  str(tmp_path / f"{name}.txt"), "--json", str(tmp_path / f"{name}.json"),
                                  "--markdown", str(tmp_path / f"{name}.md"), "--method", name])
        assert out.exit_code == 0, out.output
        assert "chance@1" in out.output and "region testcity/east" in out.output
    md = (tmp_path / "gnss.md").read_text()
    assert "| **overall** | 9 | 0 | 100.0 |" in md and "chance R@20" in md
    out = runner.invoke(app, ["bench", "table", f"random={tmp_path / 'random.json'}",
                              f"GNSS prior={tmp_path / 'gnss.json'}", "--out", str(tmp_path / "t.md")])
    assert out.exit_code == 0, out.output
    lines = (tmp_path / "t.md").read_text().splitlines()
    assert lines[4].startswith("| chance level |") and lines[5].startswith("| random |")
    assert lines[6].startswith("| GNSS prior | 100.0")
    bad = runner.invoke(app, ["bench", "global", "--release", str(release), "--ranking", str(tmp_path / "gnss.txt"),
                              "--json", str(tmp_path / "no" / "such" / "x.json")])
    assert bad.exit_code == 1 and "does not exist" in bad.output


def _test_images(release, split="test"):
    """The keys of ``splits/<split>/images.txt``, in order."""
    return [k for k, _ in rf.read_key_lists(release / "splits" / split / "images.txt")]


def _fine_submission(release, tmp_path, keys=None, frame="lidar", limit=None, name="poses"):
    """Every image of ``keys`` (default: the test split's) at its released pose, turned 4° about its
    z axis and moved 1 m (odd image index) or 3 m (even) along map x."""
    keys = _test_images(release) if keys is None else keys
    dR = Rotation.from_euler("z", 4.0, degrees=True).as_matrix()
    truth = {}
    for s in sorted({k.rsplit("/", 1)[0] for k in keys}):
        seq = release / s
        poses = rf.read_poses(seq / "poses.txt")
        if frame == "camera":
            poses = poses @ np.linalg.inv(rf.read_calibration(seq / "calib").T_cam_lidar)
        names = [r.image[:-4] for r in rf.read_patch_index(seq / "patch_index.txt")]
        truth.update({f"{s}/{nm}": (i, T) for i, (nm, T) in enumerate(zip(names, poses, strict=True))})
    lines = []
    for key in keys[:limit]:
        i, T = truth[key]
        E = T.copy()
        E[:3, :3] = T[:3, :3] @ dR
        E[:3, 3] += [1.0 if i % 2 else 3.0, 0.0, 0.0]
        lines.append(f"{key} " + " ".join(f"{v:.12f}" for v in E.reshape(16)))
    path = tmp_path / f"{name}-{frame}-{limit}.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


def _offsets(keys):
    return np.array([1.0 if int(k.rsplit("/", 1)[1]) % 2 else 3.0 for k in keys])


def test_fine_scores_the_images_of_the_held_out_region(release, tmp_path):
    """The test split's images are those of the test region (camera x >= 26 m) on every drive, and
    nothing of the 16 m guard band west of it; the score is the perturbation put in."""
    keys = _test_images(release)
    cams = {}
    for s in ("loop1", "loop2", "loop3"):
        seq = release / "testcity" / s
        cam = rf.read_poses(seq / "poses.txt") @ np.linalg.inv(rf.read_calibration(seq / "calib").T_cam_lidar)
        for r, T in zip(rf.read_patch_index(seq / "patch_index.txt"), cam, strict=True):
            cams[f"testcity/{s}/{r.image[:-4]}"] = T[:3, 3]
    assert sorted(keys) == sorted(k for k, c in cams.items() if c[0] >= 26.0) and len(keys) == 24
    sub = _fine_submission(release, tmp_path)
    res = score_fine(release, sub)
    assert res["split"] == "test" and res["queries"] == "images"
    reg = res["per_region"]["testcity"]
    assert reg["n"] == reg["images"] == 24 and res["coverage"]["fraction"] == 1.0 and not res["partial"]
    assert reg["rre_deg"]["mean"] == pytest.approx(4.0, abs=1e-6) and reg["rre_deg"]["std"] == pytest.approx(0, abs=1e-6)
    assert reg["rre_geodesic_deg"]["mean"] == pytest.approx(4.0, abs=1e-6)  # one axis: both definitions agree
    assert reg["rte_m"]["mean"] == pytest.approx(_offsets(keys).mean())
    # recall at the defaults (2 m, 5 deg): exactly the images moved by 1 m
    assert reg["recall"] == pytest.approx(np.mean(_offsets(keys) < 2.0))
    assert res["per_sequence"]["testcity/loop2"]["n"] == 8
    assert not res["warnings"] and not res["frame_check"]["suspect"]
    runner = CliRunner()
    out = runner.invoke(app, ["bench", "fine", "--release", str(release), "--poses", str(sub),
                              "--json", str(tmp_path / "f.json")])
    assert out.exit_code == 0 and "testcity" in out.output and "4.00" in out.output, out.output
    assert "split test" in out.output and "24/24 images scored" in out.output
    assert f"{100 * np.mean(_offsets(keys) < 2.0):9.1f}" in out.output  # the recall column
    assert json.loads((tmp_path / "f.json").read_text())["per_region"]["testcity"]["n"] == 24
    # the release before the train/val/test rule called its evaluation split eval: read as test
    assert score_fine(release, sub, split="eval")["split"] == "test"


def test_score_fine_camera_poses(release, tmp_path):
    """Camera-frame submissions are scored against T_map_cam: the same perturbation, the same error."""
    keys = _test_images(release)
    res = score_fine(release, _fine_submission(release, tmp_path, frame="camera"), frame="camera")
    reg = res["per_region"]["testcity"]
    assert reg["rre_deg"]["mean"] == pytest.approx(4.0, abs=1e-6)
    assert reg["rte_m"]["mean"] == pytest.approx(_offsets(keys).mean())


def test_score_fine_refuses_partial_and_other_splits(release, tmp_path):
    keys = _test_images(release)
    sub = _fine_submission(release, tmp_path, limit=20)
    with pytest.raises(ReleaseError, match=rf"20 of 24 images submitted, 4 missing \({keys[20]}"):
        score_fine(release, sub)
    res = score_fine(release, sub, allow_partial=True)
    assert res["partial"] and res["coverage"] == {"scored": 20, "expected": 24, "missing": 4, "fraction": 20 / 24}
    assert res["per_sequence"]["testcity/loop3"]["coverage"]["scored"] == 4
    out = CliRunner().invoke(app, ["bench", "fine", "--release", str(release), "--poses", str(sub)])
    assert out.exit_code == 1 and "4 missing" in out.output and "--allow-partial" in out.output
    out = CliRunner().invoke(app, ["bench", "fine", "--release", str(release), "--poses", str(sub),
                                   "--allow-partial"])
    assert out.exit_code == 0 and "20/24 images scored (PARTIAL" in out.output
    # a train image (west of the guard band) is not a test image, nor is one of the guard band
    train_keys = _test_images(release, "train")
    assert len(train_keys) == 15 and not set(train_keys) & set(keys)
    train = _fine_submission(release, tmp_path, keys=train_keys, name="train")
    with pytest.raises(ReleaseError, match="not an image of the 'test' split"):
        score_fine(release, train)
    guard = _fine_submission(release, tmp_path, keys=["testcity/loop1/000008"], name="guard")
    with pytest.raises(ReleaseError, match="not an image of the 'train' split"):
        score_fine(release, guard, split="train", allow_partial=True)
    assert score_fine(release, train, split="train")["per_region"]["testcity"]["n"] == 15
    assert score_fine(release, train, split="all", allow_partial=True)["coverage"]["expected"] == 63
    with pytest.raises(ReleaseError, match="no image of split 'val'; the release's splits are test, train"):
        score_fine(release, train, split="val")


def test_cli_baseline_and_global(release, tmp_path):
    runner = CliRunner()
    out = runner.invoke(app, ["bench", "baseline", "gnss", "--release", str(release), "--out", str(tmp_path / "g.txt")])
    assert out.exit_code == 0, out.output
    out = runner.invoke(app, ["bench", "global", "--release", str(release), "--ranking", str(tmp_path / "g.txt"),
                              "--json", str(tmp_path / "g.json")])
    assert out.exit_code == 0 and "testcity/loop2" in out.output and (tmp_path / "g.json").is_file(), out.output
    assert "9/9 queries submitted" in out.output
    doc = json.loads((tmp_path / "g.json").read_text())
    assert doc["coverage"]["scored"] == 9 and doc["database"] == "map"
    rf.write_key_lists(tmp_path / "part.txt", rf.read_key_lists(tmp_path / "g.txt")[:5])
    out = runner.invoke(app, ["bench", "global", "--release", str(release), "--ranking", str(tmp_path / "part.txt")])
    assert out.exit_code == 1 and "4 missing" in out.output
    out = runner.invoke(app, ["bench", "global", "--release", str(release), "--ranking", str(tmp_path / "part.txt"),
                              "--allow-partial", "--split", "test"])
    assert out.exit_code == 0 and "5/9 queries submitted (PARTIAL" in out.output
    out = runner.invoke(app, ["bench", "baseline", "nope", "--release", str(release), "--out", str(tmp_path / "x")])
    assert out.exit_code == 1 and "unknown baseline" in out.output
