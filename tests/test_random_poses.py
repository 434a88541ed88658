"""Held-out sweep poses: uniform over table and platform, headings over the demonstrated range."""

from __future__ import annotations

import pytest
import torch

from tptorch.experiments.scenes import load_config, rests_on_one_surface, support_height
from tptorch.experiments.validate import SWEEP_X, SWEEP_Y, random_poses
from tptorch.planning import vector_from_pose


@pytest.fixture(scope="module")
def config():
    return load_config("configs/scene.yaml")


def test_random_poses_cover_table_and_platform_uniformly(config):
    poses = random_poses(config, 3000, seed=3)
    assert poses.shape == (3000, 7)
    torch.testing.assert_close(random_poses(config, 50, seed=3), poses[:50])  # seeded, prefix-stable
    assert not torch.equal(random_poses(config, 50, seed=4), poses[:50])
    v = vector_from_pose(poses)
    x, y, z, yaw = v.unbind(-1)
    assert bool(((x >= SWEEP_X[0]) & (x <= SWEEP_X[1]) & (y >= SWEEP_Y[0])).all())
    assert bool(rests_on_one_surface(config, x, y, yaw).all())
    top = support_height(config, x, y)
    half = config["objects"]["o"]["size"][2] / 2
    torch.testing.assert_close(z, top + half)
    demo = config["demonstrator"]
    on = top > 0
    for mask, region in ((on, "platform_region"), (~on, "table_region")):
        lo, hi = demo[region]["yaw"]
        assert bool(((yaw[mask] >= lo - 1e-9) & (yaw[mask] <= hi + 1e-9)).all())
        # uniform heading: mean in the middle of the range, std (hi − lo)/√12
        assert float(yaw[mask].mean()) == pytest.approx((lo + hi) / 2, abs=0.05)
        assert float(yaw[mask].std()) == pytest.approx((hi - lo) / 12**0.5, rel=0.08)
    # area-uniform: the platform's share matches the share of admissible cells of a fine grid
    # (heading 0; the admissible area changes little with heading at this box size)
    y_hi = float(y.max())
    gx, gy = torch.meshgrid(torch.linspace(*SWEEP_X, 200, dtype=torch.float64),
                            torch.linspace(SWEEP_Y[0], y_hi, 200, dtype=torch.float64), indexing="ij")
    gx, gy = gx.reshape(-1), gy.reshape(-1)
    ok = rests_on_one_surface(config, gx, gy)
    share = float((support_height(config, gx, gy)[ok] > 0).double().mean())
    assert float(on.double().mean()) == pytest.approx(share, abs=0.04)
    with pytest.raises(ValueError, match="--n"):
        random_poses(config, 0, seed=0)
