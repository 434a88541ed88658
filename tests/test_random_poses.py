"""Held-out sweep poses: uniform over the table and the platform post, headings over the demonstrated range."""

from __future__ import annotations

import pytest
import torch

from tptorch.experiments.scenes import load_config, rests_on_one_surface, support_height
from tptorch.experiments.validate import PLATFORM_SHARE, SWEEP_X, SWEEP_Y, hand_clear, random_poses
from tptorch.planning import vector_from_pose


@pytest.fixture(scope="module")
def config():
    return load_config("configs/scene.yaml")


def test_random_poses_cover_table_and_platform_uniformly(config):
    n = 1500
    poses = random_poses(config, n, seed=3)
    assert poses.shape == (n, 7)
    torch.testing.assert_close(random_poses(config, 50, seed=3), poses[:50])  # seeded, prefix-stable
    assert not torch.equal(random_poses(config, 50, seed=4), poses[:50])
    v = vector_from_pose(poses)
    x, y, z, yaw = v.unbind(-1)
    assert bool(rests_on_one_surface(config, x, y, yaw).all())
    top = support_height(config, x, y)
    half = config["objects"]["o"]["size"][2] / 2
    torch.testing.assert_close(z, top + half)
    on = top > 0
    # table poses in the sweep area, a top grasp's fingers clear of b1 and the post
    assert bool(((x[~on] >= SWEEP_X[0]) & (x[~on] <= SWEEP_X[1]) & (y[~on] >= SWEEP_Y[0]) & (y[~on] <= SWEEP_Y[1])).all())
    assert bool(hand_clear(config, x[~on], y[~on], yaw[~on]).all())
    # the platform's share: PLATFORM_SHARE up to binomial noise (4 standard deviations)
    sd = (PLATFORM_SHARE * (1 - PLATFORM_SHARE) / n) ** 0.5
    assert float(on.double().mean()) == pytest.approx(PLATFORM_SHARE, abs=4 * sd)
    demo = config["demonstrator"]
    for mask, region in ((on, "platform_region"), (~on, "table_region")):
        lo, hi = demo[region]["yaw"]
        assert bool(((yaw[mask] >= lo - 1e-9) & (yaw[mask] <= hi + 1e-9)).all())
        # uniform heading: mean in the middle of the range, std (hi − lo)/√12
        assert float(yaw[mask].mean()) == pytest.approx((lo + hi) / 2, abs=0.05 * (hi - lo) / 1.2)
        assert float(yaw[mask].std()) == pytest.approx((hi - lo) / 12**0.5, rel=0.08)
    # uniform over the table: the mean position over the admissible cells of a fine grid
    # (heading 0; the admissible area changes little with heading at this box size)
    gx, gy = torch.meshgrid(torch.linspace(*SWEEP_X, 120, dtype=torch.float64),
                            torch.linspace(*SWEEP_Y, 120, dtype=torch.float64), indexing="ij")
    gx, gy = gx.reshape(-1), gy.reshape(-1)
    ok = rests_on_one_surface(config, gx, gy) & (support_height(config, gx, gy) == 0)
    ok &= hand_clear(config, gx, gy, torch.zeros_like(gx))
    assert float(x[~on].mean()) == pytest.approx(float(gx[ok].mean()), abs=0.01)
    assert float(y[~on].mean()) == pytest.approx(float(gy[ok].mean()), abs=0.01)
    with pytest.raises(ValueError, match="--n"):
        random_poses(config, 0, seed=0)


def test_hand_clear_of_b1_and_the_post(config):
    # Next to b1 (at (0.55, 0.25), turned 0.43) a top grasp's hand, 20 cm wide across the box's
    # heading, reaches its wall; a few cm further away it does not.
    assert not bool(hand_clear(config, 0.53, 0.16, 0.0))
    assert bool(hand_clear(config, 0.45, 0.05, 0.0))
    # The sweep pose where the hand body (not the open fingers, 5.2 cm either side) landed on
    # b1's wall at 292 N: 10 cm from b1's centre, clear of the fingers' outline, not of the hand's.
    assert not bool(hand_clear(config, 0.55, 0.15, 0.0))
    from tptorch.sim.assets import FINGER_WIDTH, HAND_HALF_WIDTH
    assert HAND_HALF_WIDTH > config["gripper"]["max_opening"] / 2 + FINGER_WIDTH + 0.04
    # On the table right beside the post: the hand on the post's side; on the post itself: clear.
    assert not bool(hand_clear(config, 0.40, -0.215, 0.0))
    assert bool(hand_clear(config, 0.40, -0.30, 0.0))
    # The footprint turns with the heading: 10 cm in front of the post's +y side the hand, long
    # across the box, reaches the post at heading 0 (to y = -0.309) and not at heading pi/2.
    assert not bool(hand_clear(config, 0.36, -0.20, 0.0))
    assert bool(hand_clear(config, 0.36, -0.20, 1.5708))


def test_random_poses_pass_the_physical_check_plan_py_applies(config):
    """benchmarks/plan.py streams these poses through plan.py, which refuses physically impossible
    scenes (uniform draws over the sweep area put boxes inside b2: 'o' penetrates b2 in scene 7 of
    400 with seed 2)."""
    from tptorch.experiments.scenes import main_object, scene_violations

    poses = random_poses(config, 400, seed=2)
    assert scene_violations(config, {main_object(config): poses}) == []
