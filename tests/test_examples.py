"""docs/examples/train_cross_modal.py: its datasets over a split of the tiny release, a training
step that fits, and the script run end to end (skipped where torch is not installed)."""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "train_cross_modal.py"


@pytest.fixture(scope="module")
def ex():
    spec = importlib.util.spec_from_file_location("train_cross_modal", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_split_pairs_give_an_image_and_a_positive_items_cloud(ex, release):
    from agloc.dataset import Release

    torch.manual_seed(0)
    rel = Release(release)
    data = ex.SplitPairs(rel, "train", n_points=256, image_size=(32, 48))
    view = rel.split("train")
    assert len(data) == sum(1 for q in view.queries if view.positives.get(q)) > 1
    s = data[0]
    assert s["image"].shape == (3, 32, 48) and s["image"].dtype == torch.float32
    assert float(s["image"].min()) >= 0.0 and float(s["image"].max()) <= 1.0
    assert s["item"] in view.positives[s["query"]]
    item = rel.item_cloud(s["item"])
    cloud = s["cloud"].numpy()
    assert cloud.shape == (256, 3)
    # the item's ALS in its local frame: every point within the item radius, all from the item's cloud
    assert np.all(np.hypot(cloud[:, 0], cloud[:, 1]) <= item.radius_m + 1e-4)
    local = (item.points - item.position).astype(np.float32)
    assert {tuple(p) for p in cloud} <= {tuple(p) for p in local}
    batch = next(iter(torch.utils.data.DataLoader(data, batch_size=4)))
    assert batch["image"].shape == (4, 3, 32, 48) and batch["cloud"].shape == (4, 256, 3)
    items = ex.MapItems(rel, "test", n_points=128)
    assert len(items) == len(rel.split("test").database) and items[0]["cloud"].shape == (128, 3)


def test_camera_clouds_are_in_the_camera_frame(ex, release):
    from agloc.dataset import Release

    rel = Release(release)
    key = rel.split("test").queries[0]
    s = ex.CameraClouds(rel, [key], radius_m=10.0, n_points=512)[0]
    T = s["T_map_cam"].numpy()
    assert np.allclose(T, rel.sample_meta(key).T_map_cam)
    pts_map = s["cloud"].numpy().astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    assert np.all(np.hypot(*(pts_map[:, :2] - T[:2, 3]).T) <= 10.0 + 1e-3)
    vis = s["in_image"].numpy()
    assert vis.any() and np.all(s["cloud"].numpy()[vis, 2] > 0.1)  # in front of the camera


def test_a_training_step_fits_one_batch(ex, release):
    """The two encoders and the loss learn: on one fixed batch the InfoNCE loss falls well below
    its value for unrelated embeddings (ln B)."""
    from agloc.dataset import Release

    torch.manual_seed(0)
    torch.set_num_threads(1)
    data = ex.SplitPairs(Release(release), "train", n_points=256, image_size=(32, 48))
    batch = next(iter(torch.utils.data.DataLoader(data, batch_size=8)))
    img, pts = ex.ImageEncoder(), ex.PointEncoder()
    opt = torch.optim.Adam([*img.parameters(), *pts.parameters()], lr=3e-3)
    losses = []
    for _ in range(60):
        loss = ex.info_nce(img(batch["image"]), pts(batch["cloud"]))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[0] > 0.8 * math.log(8)
    assert losses[-1] < 0.3 * losses[0], losses[::10]


def test_the_example_runs_as_a_script(release, tmp_path):
    from agloc.dataset import Release

    out = tmp_path / "metrics.json"
    res = subprocess.run([sys.executable, str(EXAMPLE), str(release), "--epochs", "2", "--batch-size", "4",
                          "--points", "256", "--image-size", "32", "48", "--eval-split", "test", "--threads", "1",
                          "--out", str(out)], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    doc = json.loads(out.read_text())
    assert doc["split"] == "train" and len(doc["loss_per_epoch"]) == 2
    assert all(math.isfinite(x) and x > 0 for x in doc["loss_per_epoch"])
    ev = doc["eval"]
    rel = Release(release)
    view = rel.split("test")
    assert ev["queries"] == sum(1 for q in view.queries if view.positives.get(q))
    assert ev["database"] == len(view.database)
    assert 0.0 <= ev["recall@1"] <= ev["recall@5"] <= ev["recall@20"] <= 1.0
    chance = rel.meta["splits"]["splits"]["test"]["chance"]
    assert ev["chance_recall@1"] == chance["recall@1"] and ev["chance_recall@20"] == chance["recall@20"]
