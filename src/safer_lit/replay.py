r"""The replay buffer $\mathcal{D}$ of the off-policy learners (Algorithm 2, lines 3-4).

A fixed-capacity numpy ring buffer of transitions ``(s, a, s', r, c, done)``.
When it is full, each new transition overwrites the oldest one. Sampling is
uniform with replacement. It draws from the buffer's own
``np.random.Generator``, so a seed fixes the sampled minibatches and nothing else
in the process is touched.

``done`` means **terminated**: the episode ended in a state with no future
(no bootstrap in Eqs. 58-59). A time-limit truncation is *not* done, because the
state it stops in still has a value. The paper's tasks end only by truncation,
at the horizon of Table 4. :meth:`ReplayBuffer.add` takes ``terminated`` and
``truncated`` separately, as ``env.step`` returns them, and stores only the former.

:meth:`ReplayBuffer.state_dict` holds the contents and the sampling RNG as plain
numpy arrays and ints. Turn the arrays into tensors with ``torch.from_numpy`` for
``torch.save``; the result loads with ``torch.load(weights_only=True)``, and
:meth:`ReplayBuffer.load_state_dict` accepts numpy arrays or tensors.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["ReplayBuffer", "FIELDS"]

FIELDS: tuple[str, ...] = ("obs", "act", "obs_next", "reward", "cost", "done")
"""Names of the stored arrays: s, a, s', r, c and done (= terminated)."""


def _positive_int(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise ValueError(f"{name} must be a positive int; got {value!r}")
    return int(value)


def _rng_to_array(rng: np.random.Generator) -> np.ndarray:
    """PCG64 state as six non-negative int64 words (two 128-bit ints as 4 x 32 bits, +2)."""
    state = rng.bit_generator.state
    if state["bit_generator"] != "PCG64":
        raise ValueError(f"only PCG64 generators are supported; got {state['bit_generator']}")
    words = []
    for key in ("state", "inc"):
        v = int(state["state"][key])
        words += [(v >> (32 * i)) & 0xFFFFFFFF for i in range(4)]
    words += [int(state["has_uint32"]), int(state["uinteger"])]
    return np.asarray(words, dtype=np.int64)


def _rng_from_array(words: np.ndarray) -> np.random.Generator:
    w = [int(x) for x in np.asarray(words, dtype=np.int64).ravel()]
    if len(w) != 10:
        raise ValueError(f"rng_state must have 10 entries; got {len(w)}")
    state_int = sum(w[i] << (32 * i) for i in range(4))
    inc_int = sum(w[4 + i] << (32 * i) for i in range(4))
    rng = np.random.Generator(np.random.PCG64())
    rng.bit_generator.state = {"bit_generator": "PCG64",
                               "state": {"state": state_int, "inc": inc_int},
                               "has_uint32": w[8], "uinteger": w[9]}
    return rng


class ReplayBuffer:
    """Ring buffer of ``capacity`` transitions with seeded uniform sampling.

    Parameters
    ----------
    obs_dim, act_dim:
        Sizes of s (and s') and of a.
    capacity:
        Number of transitions kept; beyond it the oldest are overwritten.
    seed:
        Seed of the buffer's own ``np.random.Generator`` (PCG64), used only by
        :meth:`sample`.
    dtype:
        Storage dtype of the float arrays. The default is float32, the dtype of
        the networks. Bullet-Safety-Gym observations are float64; they are cast on
        :meth:`add`.
    """

    def __init__(self, obs_dim: int, act_dim: int, capacity: int, seed: int | None = None,
                 dtype: Any = np.float32):
        self.obs_dim = _positive_int("obs_dim", obs_dim)
        self.act_dim = _positive_int("act_dim", act_dim)
        self.capacity = _positive_int("capacity", capacity)
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))
                                 or seed < 0):
            raise ValueError(f"seed must be a non-negative int or None; got {seed!r}")
        self.dtype = np.dtype(dtype)
        self.rng = np.random.default_rng(seed)
        self._shapes = {"obs": (self.obs_dim,), "act": (self.act_dim,),
                        "obs_next": (self.obs_dim,), "reward": (), "cost": (), "done": ()}
        self._data = {k: np.zeros((self.capacity, *shape), dtype=self.dtype)
                      for k, shape in self._shapes.items()}
        self.ptr = 0
        """Slot that the next transition is written to."""
        self.size = 0
        """Number of stored transitions, at most ``capacity``."""

    def __len__(self) -> int:
        return self.size

    # -- writing -------------------------------------------------------------
    def add(self, obs, act, reward, cost, obs_next, terminated, truncated=False) -> None:
        """Store one transition, or a batch of them (leading dimension B).

        ``terminated`` is stored as ``done``. ``truncated`` is accepted so that
        the call mirrors ``env.step``, and it is deliberately *not* stored: a
        truncated transition bootstraps from ``obs_next``, which must be the
        real next observation (not the reset observation of a new episode).
        """
        obs = np.asarray(obs, dtype=self.dtype)
        batched = obs.ndim == 2
        n = obs.shape[0] if batched else 1
        values = {"obs": obs, "act": act, "obs_next": obs_next, "reward": reward,
                  "cost": cost, "done": terminated}
        rows = {}
        for key, value in values.items():
            arr = np.asarray(value, dtype=self.dtype)
            shape = (n, *self._shapes[key]) if batched else self._shapes[key]
            if arr.shape != shape:
                raise ValueError(f"{key} must have shape {shape}; got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"{key} contains non-finite values")
            rows[key] = arr.reshape(n, *self._shapes[key])
        del truncated  # bootstraps: nothing to store
        done = rows["done"]
        if not np.all((done == 0) | (done == 1)):
            raise ValueError(f"terminated must be 0/1 or bool; got {values['done']!r}")
        idx = (self.ptr + np.arange(n)) % self.capacity
        if n > self.capacity:  # only the last `capacity` rows survive
            idx, keep = idx[-self.capacity:], slice(n - self.capacity, n)
        else:
            keep = slice(None)
        for key, arr in rows.items():
            self._data[key][idx] = arr[keep]
        self.ptr = int((self.ptr + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))

    # -- reading -------------------------------------------------------------
    def sample(self, batch_size: int) -> dict[str, np.ndarray]:
        """``batch_size`` transitions drawn uniformly with replacement (the N of Algorithm 2, line 4).

        Returns a dict of arrays keyed by :data:`FIELDS`; ``reward``, ``cost``
        and ``done`` have shape ``(batch_size,)``.
        """
        batch_size = _positive_int("batch_size", batch_size)
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = self.rng.integers(0, self.size, size=batch_size)
        return {k: v[idx] for k, v in self._data.items()}

    def contents(self) -> dict[str, np.ndarray]:
        """All stored transitions, oldest first (copies)."""
        order = (self.ptr + np.arange(self.size)) % self.capacity if self.size == self.capacity \
            else np.arange(self.size)
        return {k: v[order] for k, v in self._data.items()}

    # -- checkpointing -------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Contents and RNG as plain data: numpy arrays and ints.

        The arrays hold the filled slots ``[:size]`` in storage order, so the
        ring position ``ptr`` is restored exactly. ``rng_state`` holds the sampling
        RNG, so sampling after a reload continues the same sequence.
        """
        out: dict[str, Any] = {k: v[: self.size].copy() for k, v in self._data.items()}
        out.update(ptr=self.ptr, size=self.size, capacity=self.capacity,
                   obs_dim=self.obs_dim, act_dim=self.act_dim, rng_state=_rng_to_array(self.rng))
        return out

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned. Arrays may also be torch tensors."""
        def plain(v):
            return v.detach().cpu().numpy() if hasattr(v, "detach") else np.asarray(v)

        for key in ("capacity", "obs_dim", "act_dim"):
            if int(plain(state[key])) != getattr(self, key):
                raise ValueError(f"state {key}={int(plain(state[key]))} does not match this "
                                 f"buffer's {getattr(self, key)}")
        size, ptr = int(plain(state["size"])), int(plain(state["ptr"]))
        if not (0 <= size <= self.capacity and 0 <= ptr < self.capacity):
            raise ValueError(f"invalid size={size} / ptr={ptr} for capacity {self.capacity}")
        for key, shape in self._shapes.items():
            arr = plain(state[key])
            if arr.shape != (size, *shape):
                raise ValueError(f"{key} must have shape {(size, *shape)}; got {arr.shape}")
            self._data[key][:] = 0
            self._data[key][:size] = arr
        self.size, self.ptr = size, ptr
        self.rng = _rng_from_array(plain(state["rng_state"]))
