r"""The run machinery every learner shares: train, resume, log, load. No algorithm lives here.

An off-policy run (:mod:`safer_lit.offpolicy`) and an on-policy run
(:mod:`safer_lit.onpolicy`) have the same life:

1. :class:`~safer_lit.runs.RunDir` writes ``config.json``, or checks it against an
   existing one (a resume never silently changes a run);
2. a run with ``done.json`` is not retrained: its final agent is loaded;
3. otherwise the learner is built, restored from ``checkpoint.pt`` if there is one,
   and runs epochs: each epoch appends one row to ``progress.csv`` and writes the
   checkpoint atomically, with a progress bar (:mod:`safer_lit.progress`);
4. after the last epoch, the trained agent is written to ``agent.pt`` (:func:`save_agent`)
   and ``done.json`` gets a summary: the learner's counters, the training wall time and env
   steps per second, the machine (:func:`safer_lit.machine.machine_info`) and the sha256 of
   ``agent.pt``.

``agent.pt`` is what a run ships (``safer_lit.zoo``): the final actor, Q_r and Q_c as
float32 tensors, the observation and action sizes, the task, method, seed, network sizes,
the run's config (JSON text) and its machine; no optimiser state, no replay. It loads with
``torch.load(weights_only=True)``, and :func:`read_agent` checks it against the sha256 in
``done.json`` first, so a truncated or altered file is refused with its name. A finished
run's agent is loaded from ``agent.pt`` when it has one (a committed record has no
checkpoint), else from the last checkpoint.

Torch (and, with one thread, BLAS) runs on ``config.torch_threads`` threads
(:func:`safer_lit.runs.single_threaded`). :func:`train` does steps 1-4 for any
object with the small :class:`Learner` interface, and :func:`read_run` is the
shared half of every ``load_agent``. :class:`Agent` is what both learners return,
the input of :mod:`safer_lit.evaluate` and of the attackers.

Large temporaries: :func:`keep_heap` asks glibc's allocator to keep freed memory
instead of returning it to the OS after every update. The E-step's (N K, H)
activations are ~4 MB each; by default each of them was a fresh ``mmap`` whose
pages fault in on first touch, which made the critics' particle evaluation twice
as slow as its arithmetic (``BENCHMARKS.md``, "Update phases"). It changes no number.

Two small helpers serve both learners' Q critics: :func:`td_step` (one Adam step
on the TD error of Eqs. 58-60) and :func:`replay_state` (a replay buffer's state
as tensors, for ``weights_only`` checkpoints).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Protocol

import numpy as np
import torch
from torch import nn

from safer_lit.envs import get_task
from safer_lit.networks import QEnsemble, critic_loss, td_target
from safer_lit import configs
from safer_lit.machine import machine_info
from safer_lit.runs import RunDir, _jsonable, single_threaded

__all__ = ["Agent", "Learner", "run_path", "train", "read_run", "config_from_dict", "load_agent",
           "AGENT", "AGENT_FORMAT", "AgentFileError", "save_agent", "read_agent", "file_sha256",
           "td_step", "td_steps", "replay_state", "keep_heap"]


@dataclass
class Agent:
    """A trained policy with its own critics: what evaluation and the attackers need.

    ``actor`` has ``mean_action`` and ``distribution`` (a
    :class:`~safer_lit.networks.GaussianActor` or a
    :class:`~safer_lit.networks.DiagonalGaussianActor`); ``q_r`` (2 members, min) and ``q_c``
    are :class:`~safer_lit.networks.QEnsemble` critics of that policy; ``config`` is
    the run's config (it has ``method``, ``task`` and ``seed``).
    """

    actor: nn.Module
    q_r: nn.Module
    q_c: nn.Module
    config: Any
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def method(self) -> str:
        return self.config.method


class Learner(Protocol):
    """What :func:`train` needs of a learner: counters, one epoch, a checkpoint, an agent."""

    config: Any
    """Has ``method``, ``task``, ``seed``, ``epochs`` and ``torch_threads``."""
    epoch: int
    """Epochs completed."""
    env_steps: int
    """Env steps taken so far."""

    def run_epoch(self) -> dict[str, Any]:
        """Run one epoch; return its ``progress.csv`` row (with a ``wall_time`` column)."""

    def state_dict(self) -> dict[str, Any]:
        """Everything a resume needs, ``weights_only``-safe."""

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`."""

    def counters(self) -> dict[str, Any]:
        """Extra numbers for ``done.json`` (besides epochs, env steps and wall time)."""

    def agent(self, summary: dict[str, Any] | None = None) -> Agent:
        """The trained :class:`Agent`."""

    def close(self) -> None:
        """Release the envs."""


def run_path(config: Any, root: str | Path) -> Path:
    """``<root>/<task>/<method>/seed<k>``, the run directory of ``config`` under ``root``."""
    return Path(root) / config.task / config.method / f"seed{config.seed}"


def train(config: Any, run_dir: str | Path, make_learner: Callable[[Any], Learner],
          load_agent: Callable[[str | Path], Agent], *, stop_after: int | None = None,
          on_epoch: Callable[[dict[str, Any]], None] | None = None,
          progress_desc: str | None = None) -> Agent | None:
    """Train (or resume, or just load) the run of ``config`` in ``run_dir``; return its :class:`Agent`.

    * A directory with ``done.json`` is not retrained: ``load_agent(run_dir)`` is returned.
    * A directory with a checkpoint resumes from it (the config must match).
    * ``stop_after``: return ``None`` after that many epochs in total, without
      marking the run done (as if killed after that epoch's checkpoint); a later
      call resumes. For tests and for time-sliced runs.
    * ``on_epoch(row)`` is called after each epoch's row and checkpoint are written.
    * A directory another process is training in raises :class:`~safer_lit.runs.RunBusy`.

    ``make_learner(config)`` builds a fresh :class:`Learner`.
    """
    run = RunDir(run_dir, config.to_dict(), normalize=lambda d: configs.normalize(type(config), d))
    if run.done:
        return load_agent(run_dir)
    with run.exclusive():
        if run.done:                   # finished by the process that held the lock before us
            return load_agent(run_dir)
        if config.torch_threads == 1:  # torch and BLAS on one thread (runs.single_threaded)
            with single_threaded():
                return _train(config, run, make_learner, stop_after, on_epoch, progress_desc)
        threads = torch.get_num_threads()
        torch.set_num_threads(config.torch_threads)
        try:
            return _train(config, run, make_learner, stop_after, on_epoch, progress_desc)
        finally:
            torch.set_num_threads(threads)


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3      # glibc's mallopt parameters (malloc.h)
_HEAP_KEPT: list[bool] = []


def keep_heap(mmap_threshold: int = 64 << 20, trim_threshold: int = 256 << 20) -> bool:
    """Serve allocations below ``mmap_threshold`` bytes from the heap and keep up to
    ``trim_threshold`` bytes of freed heap, process-wide (glibc ``mallopt``; a no-op elsewhere).

    Training allocates and frees the same few-MB tensors hundreds of times per epoch;
    with glibc's defaults most become fresh ``mmap`` regions that page-fault on first
    touch. Results are unchanged (only where memory comes from). Returns whether the
    allocator accepted the settings; called once per process by :func:`train`.
    """
    if _HEAP_KEPT:
        return _HEAP_KEPT[0]
    ok = False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = getattr(libc, "mallopt", None)
        if mallopt is not None:
            ok = bool(mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold))) \
                and bool(mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
    except OSError:
        ok = False
    _HEAP_KEPT.append(ok)
    return ok


def _train(config, run, make_learner, stop_after, on_epoch, progress_desc):
    from safer_lit.progress import progress

    keep_heap()
    learner = make_learner(config)
    try:
        loaded = run.load_checkpoint()
        if loaded is not None:
            learner.load_state_dict(loaded[1])
        end = config.epochs if stop_after is None else min(config.epochs, stop_after)
        bar = progress(range(learner.epoch, end), desc=progress_desc or
                       f"{config.method} {config.task} seed {config.seed}",
                       initial=learner.epoch, total=config.epochs)
        for _ in bar:
            row = learner.run_epoch()
            run.log(row)
            run.save_checkpoint(learner.state_dict(), learner.epoch)
            if on_epoch is not None:
                on_epoch(row)
        if learner.epoch < config.epochs:
            return None
        seconds = float(run.progress()["wall_time"].sum())
        summary = {"epochs": learner.epoch, "env_steps": learner.env_steps, **learner.counters(),
                   "train_seconds": seconds, "steps_per_s": float(learner.env_steps / seconds)}
        agent = learner.agent()
        summary["machine"] = machine_info()
        # agent.pt before done.json: a run killed in between resumes at its last epoch and
        # writes both again
        summary["agent_sha256"] = save_agent(agent, run.path / AGENT, summary["machine"])
        run.mark_done(summary)
        agent.summary = summary
        return agent
    finally:
        learner.close()


def config_from_dict(cls: type, values: dict[str, Any]) -> Any:
    """Rebuild a config dataclass from its ``config.json``, of today's nested shape or an older
    flat one (:func:`safer_lit.configs.normalize`); JSON lists become tuples again."""
    def tuples(d):
        return {k: tuples(v) if isinstance(v, dict) else tuple(v) if isinstance(v, list) else v
                for k, v in d.items()}
    return cls(**tuples(configs.normalize(cls, values)))


def read_run(run_dir: str | Path) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """``(config dict, checkpoint state, done summary)`` of a run directory.

    The checkpoint is the last one written (the final one once the run is done),
    loaded with ``weights_only=True``. The summary is ``{}`` for an unfinished run.
    """
    run_dir = Path(run_dir)
    config = json.loads((run_dir / RunDir.CONFIG).read_text())
    state = torch.load(run_dir / RunDir.CHECKPOINT, weights_only=True)["state"]
    done = run_dir / RunDir.DONE
    summary = json.loads(done.read_text()) if done.exists() else {}
    return config, state, summary


def load_agent(run_dir: str | Path, config_cls: type, make_actor: Callable[[Any], nn.Module],
               q_hidden_sizes: Callable[[Any], tuple[int, ...]]) -> Agent:
    """The :class:`Agent` of ``run_dir``, networks in eval mode: its ``agent.pt`` if it has
    one (checked by :func:`read_agent`), else its last checkpoint.

    ``config_cls`` rebuilds the config (``agent.pt``'s, or ``config.json``);
    ``make_actor(config)`` builds the actor and ``q_hidden_sizes(config)`` sizes Q_r
    (2 members) and Q_c (1), whose weights are the file's ``actor``, ``q_r`` and ``q_c``.
    """
    run_dir = Path(run_dir)
    if (run_dir / AGENT).exists():
        blob = read_agent(run_dir / AGENT)
        values, state = json.loads(blob["config"]), blob
        summary = json.loads((run_dir / RunDir.DONE).read_text())
    elif (run_dir / RunDir.CHECKPOINT).exists():
        values, state, summary = read_run(run_dir)
    else:
        raise FileNotFoundError(f"{run_dir} holds no agent: neither {AGENT} nor "
                                f"{RunDir.CHECKPOINT} (a record written before runs shipped "
                                f"their agents has only its CSV/JSON files)")
    config = config_from_dict(config_cls, values)
    spec = get_task(config.task)
    hidden = q_hidden_sizes(config)
    actor = make_actor(config)
    q_r = QEnsemble(spec.obs_dim, spec.act_dim, hidden, n_members=2)
    q_c = QEnsemble(spec.obs_dim, spec.act_dim, hidden, n_members=1)
    for module, name in ((actor, "actor"), (q_r, "q_r"), (q_c, "q_c")):
        try:
            module.load_state_dict(state[name])
        except RuntimeError as err:
            raise AgentFileError(f"{run_dir}: the {name} weights do not fit the networks of "
                                 f"its config: {err}") from None
        module.eval()
    return Agent(actor, q_r, q_c, config, summary)


# -----------------------------------------------------------------------------
# agent.pt: the shipped agent
# -----------------------------------------------------------------------------

AGENT = RunDir.AGENT
"""File name of a finished run's agent (beside ``done.json``)."""
AGENT_FORMAT = 1
"""Version of the layout :func:`save_agent` writes."""


class AgentFileError(ValueError):
    """An ``agent.pt`` that is truncated, altered, or does not match its run."""


def file_sha256(path: str | Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _hidden_sizes(module: nn.Module) -> list[int]:
    """Widths of a network's hidden layers: a QEnsemble's member, or an actor's trunk."""
    if isinstance(module, QEnsemble):
        return [int(w.shape[0]) for w in module.weights[:module.n_layers - 1]]
    return [int(m.out_features) for m in module.trunk if isinstance(m, nn.Linear)]


def _weights(module: nn.Module) -> dict[str, torch.Tensor]:
    # clones: each tensor saved with its own storage, nothing but the weights
    return {k: v.detach().to(torch.float32).clone().contiguous()
            for k, v in module.state_dict().items()}


def save_agent(agent: Agent, path: str | Path, machine: dict[str, Any] | None = None) -> str:
    """Write ``agent`` to ``path`` (atomically) as ``agent.pt``; return the file's sha256.

    The file is a dict of tensors, numbers and strings (``torch.load(weights_only=True)``):
    ``actor``, ``q_r``, ``q_c`` (state dicts, float32), ``obs_dim``, ``act_dim``, ``task``,
    ``method``, ``seed``, ``actor_hidden_sizes``, ``q_hidden_sizes``, ``config`` (the run's
    config as JSON text), ``machine`` (:func:`safer_lit.machine.machine_info`, JSON text;
    ``{}`` when unknown) and ``format`` (:data:`AGENT_FORMAT`).
    """
    config = agent.config
    spec = get_task(config.task)
    blob = {"format": AGENT_FORMAT, "task": config.task, "method": config.method,
            "seed": int(config.seed), "obs_dim": int(spec.obs_dim), "act_dim": int(spec.act_dim),
            "actor_hidden_sizes": _hidden_sizes(agent.actor),
            "q_hidden_sizes": _hidden_sizes(agent.q_r),
            "config": json.dumps(_jsonable(config.to_dict()), sort_keys=True),
            "machine": json.dumps(machine or {}, sort_keys=True),
            "actor": _weights(agent.actor), "q_r": _weights(agent.q_r), "q_c": _weights(agent.q_c)}
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(blob, tmp)
    os.replace(tmp, path)
    return file_sha256(path)


def read_agent(path: str | Path, sha256: str | None = None) -> dict[str, Any]:
    """The contents of an ``agent.pt`` (:func:`save_agent`), after checking its sha256.

    The expected hash is ``sha256`` or, by default, ``agent_sha256`` of the ``done.json``
    beside the file. A file whose hash differs (truncated, altered, or not this run's) or
    that does not load raises :class:`AgentFileError` naming it.
    """
    path = Path(path)
    if sha256 is None:
        done = path.parent / RunDir.DONE
        recorded = json.loads(done.read_text()).get("agent_sha256") if done.exists() else None
        if not recorded:
            raise AgentFileError(f"{path}: cannot be checked, {done} records no agent_sha256")
        sha256 = recorded
    actual = file_sha256(path)
    if actual != sha256:
        raise AgentFileError(f"{path} is corrupt: its sha256 is {actual}, but {sha256} was "
                             f"recorded (the file is truncated, altered, or from another run); "
                             f"restore it (git checkout) or re-run the run")
    try:
        blob = torch.load(path, weights_only=True)
    except Exception as err:  # noqa: BLE001 -- any unpickling failure is a bad file
        raise AgentFileError(f"{path} does not load as an agent file: {err}") from None
    missing = [k for k in ("actor", "q_r", "q_c", "config", "task", "method", "seed")
               if not isinstance(blob, dict) or k not in blob]
    if missing:
        raise AgentFileError(f"{path} is not an agent file: it lacks {missing}")
    return blob


def td_step(critic: nn.Module, target: nn.Module, optimizer: torch.optim.Optimizer,
            obs: torch.Tensor, act: torch.Tensor, signal: torch.Tensor, done: torch.Tensor,
            obs_next: torch.Tensor, act_next: torch.Tensor, gamma: float) -> float:
    r"""One Adam step of a Q critic on its TD error, Eqs. (58)-(60); returns the loss.

    ``signal`` is the reward (Eq. 58) or the cost (Eq. 59); the target
    $y = f + \gamma(1-d)\,Q'(s', a')$ uses the *target* critic at the caller's next
    actions (:func:`safer_lit.networks.td_target`).
    """
    return td_steps([(critic, target, optimizer, signal)], obs, act, done, obs_next, act_next,
                    gamma)[0]


def td_steps(critics, obs: torch.Tensor, act: torch.Tensor, done: torch.Tensor,
             obs_next: torch.Tensor, act_next: torch.Tensor, gamma: float) -> list[float]:
    """:func:`td_step` for several critics on one minibatch, ``critics`` a sequence of
    ``(critic, target, optimizer, signal)``; returns their losses.

    The critics share no parameter, so one backward pass of the summed losses gives
    each exactly the gradient of its own loss (the sum's backward hands each term the
    same seed 1): the same steps as one :func:`td_step` per critic, with one autograd
    call instead of several.
    """
    losses = [critic_loss(critic, obs, act, td_target(target, signal, done, obs_next, act_next,
                                                      gamma))
              for critic, target, _, signal in critics]
    for _, _, optimizer, _ in critics:
        optimizer.zero_grad(set_to_none=True)
    (losses[0] if len(losses) == 1 else sum(losses[1:], losses[0])).backward()
    for _, _, optimizer, _ in critics:
        optimizer.step()
    return [float(loss.detach()) for loss in losses]


def replay_state(buffer) -> dict[str, Any]:
    """A :class:`~safer_lit.replay.ReplayBuffer`'s state with numpy arrays as tensors (``weights_only``)."""
    return {k: (torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v)
            for k, v in buffer.state_dict().items()}
