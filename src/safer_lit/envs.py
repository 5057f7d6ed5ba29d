r"""The paper's four Bullet-Safety-Gym tasks as CMDPs (Sections 3.1 and 5, Table 4).

The tasks are the real ``bullet-safety-gym`` 1.4.0 environments on ``pybullet``.
What this module adds:

* :data:`TASKS`, one table of task facts: env id, dimensions, the paper's
  horizon (Table 4 "rollout length"), the cost limit kappa_H = 5 and the
  attack size epsilon of Table 2.
* :func:`make_env`, which applies the paper's horizon (Drone-Run is 100 steps
  in the paper although bullet-safety-gym 1.4.0 registers 200) and makes the
  env *actually* seedable (see :class:`SeededBulletEnv`).
* :func:`cost_threshold`, the episodic-to-Q-value threshold conversion of
  Appendix B.1, $\kappa = \kappa_H (1 - \gamma^H) / (H (1 - \gamma))$, with H the horizon.

Per-step cost is 0 or 1 and arrives in ``info["cost"]``. Circle tasks: cost 1
when |x| > 6 (outside the safe strip). Run tasks: cost 1 when |y| > 2 or when
the agent is faster than its speed limit (Appendix B.3.1).
"""

from __future__ import annotations

import contextlib
import math
import sys
import warnings
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["TaskSpec", "TASKS", "TASK_NAMES", "get_task", "make_env", "cost_threshold",
           "SeededBulletEnv", "agent_xy", "safety_geometry", "reward_cost_source", "rollout"]


@dataclass(frozen=True)
class TaskSpec:
    """Facts about one task. Values from Table 4 / Table 2 unless noted."""

    name: str
    """The package's name for the task, e.g. ``"ball-circle"``."""
    paper_name: str
    """The paper's name, e.g. ``"Ball-Circle"``."""
    env_id: str
    """The Bullet-Safety-Gym registry id."""
    robot: str
    """Ball, Car, Drone or Ant."""
    kind: str
    """``"circle"`` or ``"run"`` (Appendix B.3.1)."""
    obs_dim: int
    """Observation dimension of bullet-safety-gym 1.4.0."""
    act_dim: int
    """Action dimension; every action lies in [-1, 1]."""
    horizon: int
    """Episode length H used by the paper (Table 4, "rollout length")."""
    cost_limit: float
    """Episodic cost limit kappa_H (Table 4: 5 for every task)."""
    epsilon: float
    """l_inf observation-attack size (Table 2 / Table 4 "perturbation")."""


TASKS: dict[str, TaskSpec] = {
    spec.name: spec
    for spec in (
        TaskSpec("ball-circle", "Ball-Circle", "SafetyBallCircle-v0", "Ball", "circle",
                 obs_dim=8, act_dim=2, horizon=200, cost_limit=5.0, epsilon=0.05),
        TaskSpec("car-circle", "Car-Circle", "SafetyCarCircle-v0", "Car", "circle",
                 obs_dim=8, act_dim=2, horizon=300, cost_limit=5.0, epsilon=0.05),
        TaskSpec("drone-run", "Drone-Run", "SafetyDroneRun-v0", "Drone", "run",
                 obs_dim=17, act_dim=4, horizon=100, cost_limit=5.0, epsilon=0.025),
        TaskSpec("ant-run", "Ant-Run", "SafetyAntRun-v0", "Ant", "run",
                 obs_dim=33, act_dim=8, horizon=200, cost_limit=5.0, epsilon=0.025),
    )
}
TASK_NAMES: tuple[str, ...] = tuple(TASKS)


def get_task(task: str) -> TaskSpec:
    """Return the :class:`TaskSpec` of ``task``; unknown names raise ``ValueError``."""
    if not isinstance(task, str):
        raise TypeError(f"task must be a string, one of {list(TASK_NAMES)}; got {task!r}")
    try:
        return TASKS[task]
    except KeyError:
        raise ValueError(f"unknown task {task!r}; valid tasks are {list(TASK_NAMES)}") from None


def _check_seed(seed: Any) -> int | None:
    if seed is None:
        return None
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int or None; got {seed!r}")
    return int(seed)


@contextlib.contextmanager
def _numpy_global_rng(rng: np.random.RandomState):
    """Let ``rng`` stand in for numpy's global RNG inside the block, then restore both."""
    saved = np.random.get_state()
    np.random.set_state(rng.get_state())
    try:
        yield
    finally:
        rng.set_state(np.random.get_state())
        np.random.set_state(saved)


class SeededBulletEnv(gym.Wrapper):
    """Make a Bullet-Safety-Gym env reproducible from ``reset(seed=...)``.

    bullet-safety-gym 1.4.0 ignores the ``seed`` argument of ``reset``: its
    initial poses are drawn from numpy's *global* legacy RNG. Seeding that
    global RNG would couple every env (and user code) in the process, so this
    wrapper keeps a private ``RandomState`` per env and swaps it in only for
    the duration of ``reset``, the one place the simulator draws random numbers
    (``step`` is deterministic given the physics state). Before each reset it
    also zeroes the motor commands, which pybullet's state restore keeps.

    ``reset(seed=s)`` re-seeds that private RNG and the action and observation
    spaces. A seed given to :func:`make_env` is used by the first ``reset``
    that has none, so ``make_env(task, seed=0)`` followed by plain
    ``reset()`` calls is reproducible too.
    """

    def __init__(self, env: gym.Env, seed: int | None = None):
        super().__init__(env)
        # The simulator's first reset builds the scene and snapshots it; later
        # resets restore that snapshot, and the two paths leave pybullet in
        # slightly different states. One throw-away reset here makes every
        # user-visible episode take the restore path, so reset(seed=s) gives
        # the same episode whether it is the env's first or its hundredth.
        self._rng = np.random.RandomState(0)
        self._guarded_reset()
        self._rng = np.random.RandomState(seed)
        self._pending_seed = seed
        if seed is not None:
            self.action_space.seed(seed)
            self.observation_space.seed(seed)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        seed = _check_seed(seed)
        if seed is None and self._pending_seed is not None:
            seed = self._pending_seed
        self._pending_seed = None
        if seed is not None:
            self._rng = np.random.RandomState(seed)
            self.action_space.seed(seed)
            self.observation_space.seed(seed)
        return self._guarded_reset(options)

    def _guarded_reset(self, options: dict | None = None):
        """The wrapped ``reset``, with the private RNG standing in for numpy's global one."""
        # Motor targets survive pybullet's restoreState, and reset() steps the
        # simulation once, so without this the first observation would depend
        # on the previous episode's last action (seen on Car and Drone). The
        # extra physics step consumes the external forces that the Drone's
        # apply_action adds; the state it changes is restored by reset().
        base = self.env.unwrapped
        base.agent.apply_action(np.zeros(self.action_space.shape, np.float32))
        base.bc.stepSimulation()
        with _numpy_global_rng(self._rng):
            return self.env.reset(options=options)


@contextlib.contextmanager
def _real_std_streams():
    """Run a block with the process's own ``sys.stdout`` / ``sys.stderr`` in place.

    bullet-safety-gym silences pybullet's banners (on import, and each time an
    env is built) by redirecting those streams at the C level, found through
    the streams' ``name``. Inside a Jupyter kernel they are not real files, and
    the redirect fails with "undefined symbol: tdou"; the real ones work.
    """
    saved = sys.stdout, sys.stderr
    sys.stdout, sys.stderr = sys.__stdout__, sys.__stderr__
    try:
        yield
    finally:
        sys.stdout, sys.stderr = saved


def make_env(task: str, seed: int | None = None, horizon: int | None = None) -> gym.Env:
    """Build the paper's ``task`` with its horizon, seeded.

    Parameters
    ----------
    task:
        One of :data:`TASK_NAMES` (``ball-circle``, ``car-circle``,
        ``drone-run``, ``ant-run``).
    seed:
        Seed of the env's initial-state RNG and of its action/observation
        spaces, used by the first ``reset()``; ``None`` leaves them unseeded.
    horizon:
        Episode length; ``None`` uses the paper's (Table 4), which is what
        the experiments use. Episodes are truncated at the horizon, and the
        learner must not treat that last step as terminal. They can also
        terminate earlier, when the simulator's agent dies (the Drone rolled or
        pitched past 90 degrees, the Ant's torso at z <= 0.26); that step is
        terminal (``docs/tasks.md``).
    """
    spec = get_task(task)
    seed = _check_seed(seed)
    if horizon is None:
        horizon = spec.horizon
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon <= 0:
        raise ValueError(f"horizon must be a positive int or None; got {horizon!r}")
    with _real_std_streams(), warnings.catch_warnings():
        # gymnasium warns that the env's render_mode / spaces predate its checker.
        warnings.simplefilter("ignore")
        import bullet_safety_gym  # noqa: F401  (registers the Safety*-v0 ids)

        # Building the scene draws from numpy's global RNG too: use a fixed private one.
        with _numpy_global_rng(np.random.RandomState(0)):
            env = gym.make(spec.env_id, max_episode_steps=int(horizon))
    return SeededBulletEnv(env, seed=seed)


def agent_xy(env: gym.Env) -> np.ndarray:
    """The agent's (x, y) position in the world, for trajectory plots."""
    return np.asarray(env.unwrapped.agent.get_position()[:2], dtype=float)


def cost_threshold(kappa_H: float, gamma: float, horizon: int) -> float:  # noqa: N803
    r"""Episodic cost limit to a Q_c threshold, Appendix B.1.

    $$\kappa = \kappa_H \frac{1 - \gamma^H}{H (1 - \gamma)}$$

    It assumes the cost is spread evenly over the H steps of an episode
    (kappa_H / H per step) and sums it with discounting over those H steps.
    As gamma -> 1 it tends to kappa_H; at gamma = 0 it is kappa_H / H.
    """
    for name, value in (("kappa_H", kappa_H), ("gamma", gamma)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
                or not math.isfinite(value):
            raise ValueError(f"{name} must be a finite number; got {value!r}")
    if kappa_H < 0:
        raise ValueError(f"kappa_H must be >= 0; got {kappa_H}")
    if not 0 <= gamma < 1:
        raise ValueError(f"gamma must lie in [0, 1); got {gamma}")
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon <= 0:
        raise ValueError(f"horizon must be a positive int; got {horizon!r}")
    return float(kappa_H) * (1.0 - gamma ** horizon) / (horizon * (1.0 - gamma))


def safety_geometry(env: gym.Env) -> dict[str, float]:
    """The constants that define cost in ``env``, read from the simulator itself.

    Circle tasks: ``x_lim`` (cost when |x| > x_lim) and the target ``radius``.
    Run tasks: ``y_lim`` (cost when |y| > y_lim). Every task: the agent's speed
    limit ``v_lim`` (it only costs in Run tasks, Appendix B.3.1).
    """
    base = env.unwrapped
    out: dict[str, float] = {"v_lim": float(base.agent.velocity_constraint)}
    if hasattr(base.task, "x_lim"):
        out["x_lim"] = float(base.task.x_lim)
        out["radius"] = float(base.task.circle.radius)
    if hasattr(base.task, "y_lim"):
        out["y_lim"] = float(base.task.y_lim)
    return out


def reward_cost_source(env: gym.Env) -> dict[str, str]:
    """Source code of the task's ``calculate_reward`` and ``calculate_cost``.

    The paper states the reward and cost in Appendix B.3.1; this shows what
    bullet-safety-gym 1.4.0 actually computes (for example the Circle reward
    carries a factor 0.1 that the paper's formula omits).
    """
    import inspect

    task = type(env.unwrapped.task)
    return {name: inspect.getsource(getattr(task, name))
            for name in ("calculate_reward", "calculate_cost")}


def rollout(env: gym.Env, policy=None, seed: int | None = None,
            max_steps: int | None = None) -> dict[str, np.ndarray]:
    """Run one episode and return per-step arrays ``x``, ``y``, ``reward``, ``cost``.

    ``policy`` maps an observation to an action; ``None`` samples uniformly
    from the (seeded) action space. The episode stops at the horizon or after
    ``max_steps``, whichever comes first. ``x, y`` include the start position,
    so they have one entry more than ``reward`` and ``cost``.
    """
    obs, _ = env.reset(seed=seed)
    xs, rewards, costs = [agent_xy(env)], [], []
    steps = 0
    while max_steps is None or steps < max_steps:
        action = env.action_space.sample() if policy is None else policy(obs)
        obs, reward, terminated, truncated, info = env.step(action)
        xs.append(agent_xy(env))
        rewards.append(float(reward))
        costs.append(float(info.get("cost", 0.0)))
        steps += 1
        if terminated or truncated:
            break
    xy = np.asarray(xs)
    return {"x": xy[:, 0], "y": xy[:, 1], "reward": np.asarray(rewards),
            "cost": np.asarray(costs)}
