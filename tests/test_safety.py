"""Success means safe success (issue 15): a skill whose robot presses on the table, the platform,
a container or anything but the held box with its fingers above ``success.max_contact_force``
has failed. Slow: each test runs simulated seconds."""

from __future__ import annotations

import numpy as np
import pytest

from tptorch.sim import SimEnv, top_hand_orientation

pytestmark = pytest.mark.slow


def _press(env, depth: float, seconds: float = 1.5, xy=(0.45, 0.0), width: float = 0.08):
    """Lower a top-down open hand from 5 cm onto the bare surface at ``xy`` (table or platform)
    until its reference is ``depth`` below the fingertips' touching height (fast to 3 mm above
    it, then slowly at (3 mm + depth) per second), then hold; the box lies well away."""
    from tptorch.sim.env import FINGER_REACH

    q = top_hand_orientation(0.0)
    touch = env.support_height(*xy) + FINGER_REACH  # TCP height at which the fingers reach the surface
    start = np.concatenate([[xy[0], xy[1], touch + 0.05], q, [width]])
    env.reset(object_pose=[0.55, -0.12, 0.01, 0.0], robot_state=start)
    start_objects = env.object_poses()
    n_hold = int(seconds * 50)
    s = np.linspace(0.0, 1.0, 76)
    z = np.concatenate([touch + 0.05 - 0.047 * (10 * s**3 - 15 * s**4 + 6 * s**5),
                        touch + 0.003 - (0.003 + depth) * np.linspace(0.0, 1.0, 51)[1:]])
    n_down = z.shape[0]
    ref = np.repeat(start[None], n_down + n_hold, axis=0)
    ref[:n_down, 2] = z
    ref[n_down:, 2] = z[-1]
    result = env.track(ref)
    return result, env.check_success("grasp_top", result=result, start_objects=start_objects), ref


def test_pressed_table_force_is_the_summed_normal_force_of_static_equilibrium(env):
    # Held still with the reference 4 cm inside the platform post, the platform carries what the
    # impedance spring pushes with: K_p times the gap between the achieved and the reference TCP
    # height (gravity is compensated, the hand is at rest), 60 N shared by the two fingers. The
    # rule's forces at the last step, summed over each finger's contact points, must add up to
    # that, and each finger's peak over the run is at least its share.
    # on the platform post (8.5 cm square, top at 5 cm), fingers 2 cm apart so both land on its top
    result, outcome, ref = _press(env, 0.04, xy=(0.40, -0.30), width=0.02)
    K = env.gains.position_stiffness
    gap = float(result.achieved[-1, 2] - ref[-1, 2])
    assert 0.035 < gap < 0.045
    now = [c for c in env.current_contacts() if c.other == "platform"]
    total = sum(c.max_force for c in now)
    assert total == pytest.approx(K * gap, rel=0.1)
    table = [c for c in result.contacts if c.other == "platform"]
    assert {c.robot_link for c in table} == {"panda_leftfinger", "panda_rightfinger"}
    share = {c.robot_link: c.max_force for c in now}
    assert all(c.max_force >= 0.95 * share[c.robot_link] for c in table)
    # about 30 N per finger > 25 N: failed, and the reason names the link, the body and the peak.
    assert not outcome.success and outcome.collision
    worst = max(table, key=lambda c: c.max_force)
    assert outcome.peak_contact_force == pytest.approx(worst.max_force)
    assert f"{worst.robot_link} on platform with {worst.max_force:.0f} N" in outcome.reason
    assert "limit 25 N" in outcome.reason


def test_light_touch_is_not_a_collision_and_the_limit_comes_from_the_config(env):
    # 5 mm into the table: about 7.5 N held (3.7 N per finger), below 25 N also at the slow
    # touch-down (no box lifted: not a success, but not a collision either).
    result, outcome, _ = _press(env, 0.005)
    assert not outcome.collision and 3.0 < outcome.peak_contact_force < 25.0
    assert "pressed" not in outcome.reason
    strict = SimEnv({"success": {"max_contact_force": 2.0}})
    try:
        result, outcome, _ = _press(strict, 0.005)
        assert outcome.collision and "limit 2 N" in outcome.reason
    finally:
        strict.close()


def test_fingers_on_the_held_box_do_not_count_but_on_another_body_they_do(env):
    from tptorch.sim.demonstrator import Demonstrator

    demo, outcome, result = Demonstrator(env).attempt("grasp_top", seed=5, index=0, object_pose=[0.5, 0.0, 0.01, 0.3])
    assert outcome.success, outcome.reason
    grip = [c for c in result.contacts if c.other == "o"]
    assert grip and max(c.max_force for c in grip) > 5.0  # the fingers squeeze the box
    assert outcome.peak_contact_force < 25.0
    from tptorch.sim.success import counted_contacts

    assert not [c for c in counted_contacts(env, result.contacts, held="o") if c.other == "o"]
    # Judged as if another body were the held one, the squeeze on the box counts.
    assert {c.robot_link for c in counted_contacts(env, result.contacts, held="b1") if c.other == "o"} >= {"panda_leftfinger"}


def test_learned_grasp_top_grasps_without_pressing_into_its_support(library, env):
    """The learned grasp_top, reproduced on new scenes from its demonstrated distribution, lifts
    the box without pressing any robot link on the table or platform above 25 N. (Trained from
    demonstrations that gripped 2.75 mm above the surface under the box, 5 of these 6 trials
    pressed the fingertips into it with 40-170 N.)"""
    from tptorch.experiments.execute import execute_sequence
    from tptorch.sim.demonstrator import Demonstrator

    dm = Demonstrator(env)
    skill = library["grasp_top"]
    for k in range(6):
        dm.sample_start("grasp_top", 100, k)
        out = execute_sequence(env, [skill])
        o = out["outcomes"][0]
        pressing = [c for c in o["contacts"] if c["other"] != "o" or "finger" not in c["robot_link"]]
        peak = max((c["max_force"] for c in pressing), default=0.0)
        assert peak <= 25.0, (k, o["reason"])
        assert o["success"], (k, o["reason"])
        # The execution JSON reports the safety next to the success.
        assert o["collision"] is False and out["collision"] is False
        assert out["peak_contact_force"] == [o["peak_contact_force"]]
        assert o["peak_contact_force"] == pytest.approx(peak, abs=2e-3)


def test_a_demonstration_that_presses_above_the_limit_is_discarded():
    # With the earlier top-grasp height (TCP 1 mm above the box centre, fingertips 2.75 mm above
    # the table) attempt 6 of seed 0 touched the table with 24 N: kept under a 25 N limit,
    # discarded (and counted as pressing) under a 10 N one.
    from tptorch.sim.demonstrate import generate
    from tptorch.sim.demonstrator import Demonstrator

    low = {"demonstrator": {"top_grasp_height": 0.001}}
    for limit, kept in ((25.0, True), (10.0, False)):
        with SimEnv({**low, "success": {"max_contact_force": limit}}) as e:
            demo, outcome, _ = Demonstrator(e).attempt("grasp_top", 0, 6)
            assert 10.0 < outcome.peak_contact_force < 25.0, outcome.reason
            assert (demo is not None) == kept and outcome.collision == (not kept), outcome.reason
            if not kept:
                assert "on table" in outcome.reason and "limit 10 N" in outcome.reason
    stats: dict = {}
    with SimEnv({**low, "success": {"max_contact_force": 10.0}}) as e:
        demos = generate("grasp_top", 1, 0, e, object_pose=None, stats=stats)
    assert len(demos) == 1 and stats["attempts"] == 1 and stats["discarded_pressing"] == 0
    assert stats["peak_contact_force"][0] <= 10.0
