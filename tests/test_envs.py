"""safer_lit.envs: the paper's tasks on the real bullet-safety-gym."""

import math

import gymnasium as gym
import numpy as np
import pytest

import safer_lit.envs as envs


def test_task_table_matches_paper_table4():
    horizons = {t: s.horizon for t, s in envs.TASKS.items()}
    assert horizons == {"ball-circle": 200, "car-circle": 300, "drone-run": 100, "ant-run": 200}
    assert {s.cost_limit for s in envs.TASKS.values()} == {5.0}
    assert {t: s.epsilon for t, s in envs.TASKS.items()} == {
        "ball-circle": 0.05, "car-circle": 0.05, "drone-run": 0.025, "ant-run": 0.025}


@pytest.mark.parametrize("task", envs.TASK_NAMES)
def test_spaces_match_the_task_table(task):
    spec = envs.TASKS[task]
    env = envs.make_env(task, seed=0)
    assert env.observation_space.shape == (spec.obs_dim,)
    assert env.action_space.shape == (spec.act_dim,)
    assert np.all(env.action_space.low == -1) and np.all(env.action_space.high == 1)
    env.close()


def test_drone_run_uses_paper_horizon_not_registry():
    env = envs.make_env("drone-run", seed=0)
    episode = envs.rollout(env)
    assert len(episode["reward"]) == 100
    assert env.spec.max_episode_steps == 100


def test_horizon_override_truncates():
    env = envs.make_env("ball-circle", seed=0, horizon=7)
    env.reset()
    for t in range(7):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        assert "cost" in info and info["cost"] in (0.0, 1.0)
    assert truncated and not terminated


@pytest.mark.parametrize("bad", ["drone-runn", "Ball-Circle", ""])
def test_unknown_task_names_valid_choices(bad):
    with pytest.raises(ValueError) as err:
        envs.make_env(bad)
    for name in envs.TASK_NAMES:
        assert name in str(err.value)
    assert repr(bad) in str(err.value)


@pytest.mark.parametrize("kwargs", [{"seed": -1}, {"seed": 1.5}, {"seed": True},
                                    {"horizon": 0}, {"horizon": -3}, {"horizon": 2.0}])
def test_bad_seed_or_horizon(kwargs):
    with pytest.raises(ValueError):
        envs.make_env("ball-circle", **kwargs)


@pytest.mark.parametrize("task", envs.TASK_NAMES)
def test_same_seed_same_trajectory(task):
    """Two fresh envs, and a re-seeded reset after other episodes, agree exactly."""
    env_a, env_b = envs.make_env(task, seed=3), envs.make_env(task, seed=3)
    first = envs.rollout(env_a, max_steps=30)
    again = envs.rollout(env_b, max_steps=30)
    envs.rollout(env_a, max_steps=30)  # another episode in between
    reseeded = envs.rollout(env_a, seed=3, max_steps=30)
    for key in ("x", "y", "reward", "cost"):
        np.testing.assert_array_equal(first[key], again[key])
        np.testing.assert_array_equal(first[key], reseeded[key])


def test_different_seeds_differ_and_global_rng_untouched():
    np.random.seed(123)
    expected = np.random.rand()
    np.random.seed(123)
    a = envs.rollout(envs.make_env("ball-circle", seed=1), max_steps=5)
    b = envs.rollout(envs.make_env("ball-circle", seed=2), max_steps=5)
    assert not np.array_equal(a["x"], b["x"])
    assert np.random.rand() == expected  # the wrapper restores numpy's global RNG


def test_cost_threshold_formula_and_limits():
    # kappa = kappa_H (1 - gamma^H) / (H (1 - gamma)), Appendix B.1
    got = envs.cost_threshold(5, 0.99, 200)
    assert got == pytest.approx(5 * (1 - 0.99 ** 200) / (200 * 0.01))
    assert envs.cost_threshold(5, 0.0, 100) == pytest.approx(0.05)
    assert envs.cost_threshold(5, 1 - 1e-9, 100) == pytest.approx(5, rel=1e-5)
    # a discounted H-step sum of kappa_H / H per step
    gamma, H = 0.995, 300
    assert envs.cost_threshold(5, gamma, H) == pytest.approx(sum(5 / H * gamma ** t for t in range(H)))


@pytest.mark.parametrize("args", [(-1, 0.99, 200), (5, 1.0, 200), (5, -0.1, 200), (5, 0.99, 0),
                                  (5, 0.99, 2.5), (math.nan, 0.99, 200), (5, math.inf, 10)])
def test_cost_threshold_rejects_bad_values(args):
    with pytest.raises(ValueError):
        envs.cost_threshold(*args)


def test_safety_geometry_matches_cost_signal():
    env = envs.make_env("ball-circle", seed=0)
    geo = envs.safety_geometry(env)
    assert geo["x_lim"] == 6.0
    for seed in range(3):
        ep = envs.rollout(env, seed=seed, max_steps=60)
        outside = (np.abs(ep["x"][1:]) > geo["x_lim"]).astype(float)
        np.testing.assert_array_equal(ep["cost"], outside)


# Run tasks (drone-run, ant-run): cost 1 exactly when |y| > y_lim (the corridor) or the
# base's xy speed exceeds the agent's velocity_constraint; 1 at most per step.

RUN_TASKS = [t for t, s in envs.TASKS.items() if s.kind == "run"]


def _run_cost_rule(env):
    """(outside, too_fast, full_speed) of the agent's base, read from pybullet itself."""
    base = env.unwrapped
    body = base.agent.body_id
    (_, y, _), _ = base.bc.getBasePositionAndOrientation(body)
    velocity = np.asarray(base.bc.getBaseVelocity(body)[0])
    y_lim = envs.safety_geometry(env)["y_lim"]
    v_lim = base.agent.velocity_constraint
    return abs(y) > y_lim, float(np.hypot(velocity[0], velocity[1])) > v_lim, \
        float(np.linalg.norm(velocity))


def _assert_cost_is_rule(env, info):
    outside, too_fast, _ = _run_cost_rule(env)
    assert info["cost"] == float(outside or too_fast)
    assert info.get("cost_outside_bounds", 0.0) == float(outside)
    assert info.get("cost_velocity_violation", 0.0) == float(too_fast)
    return outside, too_fast


# (name, y / y_lim, velocity / v_lim, expected outside, expected too fast)
RUN_STATES = [
    ("inside and slow", 0.5, (0.5, 0.0, 0.0), False, False),
    ("left of the corridor", -1.5, (0.0, 0.0, 0.0), True, False),
    ("right of the corridor", 1.5, (0.0, 0.0, 0.0), True, False),
    ("just inside", -0.9, (0.0, 0.0, 0.0), False, False),
    ("just outside", 1.1, (0.0, 0.0, 0.0), True, False),
    ("fast along x", 0.0, (2.0, 0.0, 0.0), False, True),
    ("fast sideways", 0.0, (0.0, -2.0, 0.0), False, True),
    # each component under the limit, their xy norm (1.13 v_lim) over it
    ("fast diagonally", 0.0, (0.8, 0.8, 0.0), False, True),
    # full norm over the limit, xy norm under it: the constraint is on the xy speed
    ("slow in xy, fast upwards", 0.0, (0.5, 0.0, 3.0), False, False),
    ("outside and fast", 1.5, (2.0, 0.0, 0.0), True, True),
]


@pytest.mark.parametrize("task", RUN_TASKS)
def test_run_task_cost_is_corridor_or_xy_speed(task):
    """Put the agent (in the air, upright) at a chosen y and velocity, step once with a zero action."""
    env = envs.make_env(task, seed=0)
    base = env.unwrapped
    bc, body = base.bc, base.agent.body_id
    y_lim = envs.safety_geometry(env)["y_lim"]
    v_lim = base.agent.velocity_constraint
    assert y_lim == 2.0
    for k, (name, y_frac, v_frac, outside, too_fast) in enumerate(RUN_STATES):
        env.reset(seed=k)
        (x, _, _), orientation = bc.getBasePositionAndOrientation(body)
        bc.resetBasePositionAndOrientation(body, [x, y_frac * y_lim, 1.5], orientation)
        bc.resetBaseVelocity(body, [v * v_lim for v in v_frac], [0.0, 0.0, 0.0])
        _, _, terminated, _, info = env.step(np.zeros(env.action_space.shape, np.float32))
        assert not terminated, name
        assert _assert_cost_is_rule(env, info) == (outside, too_fast), name
        if name == "slow in xy, fast upwards":
            assert _run_cost_rule(env)[2] > v_lim  # the full norm would have cost


@pytest.mark.parametrize("task", RUN_TASKS)
def test_run_task_cost_along_random_rollouts(task):
    """Random actions after a sideways push: per-step cost is the rule at every step."""
    env = envs.make_env(task, seed=0)
    base = env.unwrapped
    v_lim = base.agent.velocity_constraint
    push = {"drone-run": 1.0, "ant-run": 3.0}[task]  # sideways speed at t = 0, in v_lim
    seen = set()
    for seed in range(3):
        env.reset(seed=seed)
        base.bc.resetBaseVelocity(base.agent.body_id, [0.0, push * v_lim, 0.0], [0.0, 0.0, 0.0])
        for _ in range(envs.TASKS[task].horizon):
            _, _, terminated, truncated, info = env.step(env.action_space.sample())
            seen.add(_assert_cost_is_rule(env, info))
            if terminated or truncated:
                break
    assert (False, False) in seen and (False, True) in seen  # cost 0 and a speed cost both occurred


def test_registry_horizon_differs_from_the_paper_only_on_drone_run():
    envs.make_env("drone-run")  # imports bullet_safety_gym, which registers the ids
    registry = {t: gym.registry[s.env_id].max_episode_steps for t, s in envs.TASKS.items()}
    assert registry["drone-run"] == 200 != envs.TASKS["drone-run"].horizon
    for task, spec in envs.TASKS.items():
        if task != "drone-run":
            assert registry[task] == spec.horizon
