"""Run directories: config, progress log, checkpoints, resume, and seeding.

Every training run, off-policy or on-policy, owns one folder::

    runs/<budget>/<task>/<method>/seed<k>/
        config.json     the full configuration (written once; a resume must match it)
        progress.csv    one row per epoch (Spinning-Up style), appended as the run goes
        checkpoint.pt   the latest state, written atomically every epoch
        agent.pt        the final agent: weights and sizes only (``safer_lit.training.save_agent``)
        done.json       written last; its presence means the run finished (with the
                        machine it ran on and the sha256 of agent.pt)

Checkpoints hold only tensors, numbers, strings, lists and dicts, so they load
with ``torch.load(..., weights_only=True)``. A run killed at any moment resumes
from its last checkpoint; progress rows written after that checkpoint are
dropped on resume, so the log never has duplicated or orphaned epochs.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import fcntl
import json
import math
import os
import random
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

__all__ = ["seed_everything", "single_threaded", "rng_state", "set_rng_state", "RunDir",
           "ConfigMismatch", "RunBusy", "read_config"]


def seed_everything(seed: int) -> None:
    """Seed ``random``, numpy's global RNG and torch (CPU). Envs are seeded separately."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative int; got {seed!r}")
    random.seed(int(seed))
    np.random.seed(int(seed) % 2**32)
    torch.manual_seed(int(seed))


@contextlib.contextmanager
def single_threaded():
    """Run the block with torch and the BLAS libraries on one thread each.

    Training and evaluation work on small matrices, where threads do not pay: a
    multi-threaded OpenBLAS spins against whatever else runs on a 2-core machine
    (an E-step solve went from 0.9 ms to 9.8 ms with the other core busy). One
    thread also makes the numbers independent of the machine's core count.
    """
    from threadpoolctl import threadpool_limits

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1):
            yield
    finally:
        torch.set_num_threads(previous)


def rng_state() -> dict[str, Any]:
    """The global RNG states of ``random``, numpy and torch, in a ``weights_only``-safe form."""
    np_state = np.random.get_state()
    return {
        "python": _to_lists(random.getstate()),
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` captured."""
    random.setstate(_to_tuples(state["python"]))
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["cached_gaussian"]))
    torch.set_rng_state(state["torch"])


def _to_lists(obj):
    return [_to_lists(x) for x in obj] if isinstance(obj, (tuple, list)) else obj


def _to_tuples(obj):
    return tuple(_to_tuples(x) for x in obj) if isinstance(obj, list) else obj


class ConfigMismatch(ValueError):
    """A run directory already holds a run with a different configuration."""


class RunBusy(RuntimeError):
    """Another process is training in this run directory (:meth:`RunDir.exclusive`)."""


def _jsonable(config: dict[str, Any]) -> dict[str, Any]:
    # Round-trip through JSON so a fresh config compares equal to one read back.
    return json.loads(json.dumps(config, sort_keys=True, default=_json_default))


def _json_default(obj):
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating,)):
        return float(obj)
    if isinstance(obj, (tuple, set)):
        return list(obj)
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"config value {obj!r} of type {type(obj).__name__} is not JSON-serialisable")


def read_config(run: str | Path, cls: type | None = None) -> dict[str, Any] | None:
    """The ``config.json`` of the run folder ``run`` read in today's shape
    (:func:`safer_lit.configs.normalize`: an old flat record nested, the fields it predates at
    their defaults, which by rule are the old behaviour), in the form a fresh config takes
    under ``_jsonable(config.to_dict())``; None if the folder has no ``config.json``.

    ``cls`` is the config class to read it as; by default the class of the learner of its
    ``method`` field (a ``ValueError`` naming the file when that field is missing or unknown).

    The one reading behind "is this record that job?" (``sweep.record_folder``,
    ``sweep.finished_dir``) and "are these two runs one config?" (``replication.same_config``).
    """
    from safer_lit.configs import normalize        # configs and learners import this module
    from safer_lit.learners import LEARNERS, config_class

    path = Path(run) / RunDir.CONFIG
    if not path.exists():
        return None
    values = json.loads(path.read_text())
    if cls is None:
        if values.get("method") not in LEARNERS:
            raise ValueError(f"{path}: method {values.get('method')!r} is not one of "
                             f"{sorted(LEARNERS)}")
        cls = config_class(values["method"])
    return _jsonable(normalize(cls, values))


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _differing(a: Any, b: Any, prefix: str = "") -> list[str]:
    """The dotted paths where two nested config dicts differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[str] = []
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                out.append(prefix + k)
            else:
                out.extend(_differing(a[k], b[k], f"{prefix}{k}."))
        return out
    return [] if a == b else [prefix.rstrip(".")]


class RunDir:
    """One run's folder. Creating it on an existing folder resumes that run.

    Parameters
    ----------
    path:
        The folder; created if missing.
    config:
        The run's full configuration (JSON-serialisable). If the folder already
        holds a ``config.json``, the two must agree, or :class:`ConfigMismatch`
        names the keys that differ: a resume never silently changes a run.
    normalize:
        Maps a stored ``config.json`` dict to today's form (``safer_lit.configs.normalize``:
        an old flat record migrated to the nested shape, the fields it predates at their
        defaults, which by rule are the old behaviour). When that makes the two agree,
        ``config.json`` is rewritten whole in today's form.
    """

    CONFIG = "config.json"
    PROGRESS = "progress.csv"
    CHECKPOINT = "checkpoint.pt"
    AGENT = "agent.pt"
    DONE = "done.json"

    def __init__(self, path: str | Path, config: dict[str, Any],
                 normalize: Callable[[dict[str, Any]], dict[str, Any]] | None = None):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.config = _jsonable(config)
        existing = self.path / self.CONFIG
        if existing.exists():
            old = json.loads(existing.read_text())
            if normalize is not None and old != self.config \
                    and _jsonable(normalize(old)) == self.config:
                old = self.config
                _atomic_write_text(existing, json.dumps(self.config, indent=2, sort_keys=True) + "\n")
            if old != self.config:
                keys = _differing(_jsonable(normalize(old)) if normalize else old, self.config)
                raise ConfigMismatch(f"{self.path} holds a run with a different config; differing "
                                     f"keys: {keys}. Use another directory or delete this one.")
        else:
            _atomic_write_text(existing, json.dumps(self.config, indent=2, sort_keys=True) + "\n")

    # -- progress.csv ----------------------------------------------------------
    def log(self, row: dict[str, Any]) -> None:
        """Append one epoch's row to ``progress.csv``; the first row fixes the columns."""
        path = self.path / self.PROGRESS
        new = not path.exists() or path.stat().st_size == 0
        if not new:
            with path.open() as f:
                header = next(csv.reader(f))
            if list(row) != header:
                raise ValueError(f"progress row columns {list(row)} differ from {header}")
        with path.open("a", newline="") as f:
            writer = csv.writer(f)
            if new:
                writer.writerow(list(row))
            writer.writerow([_fmt(v) for v in row.values()])
            f.flush()
            os.fsync(f.fileno())

    def progress(self):
        """``progress.csv`` as a pandas DataFrame (empty if nothing was logged)."""
        import pandas as pd

        path = self.path / self.PROGRESS
        return pd.read_csv(path) if path.exists() and path.stat().st_size else pd.DataFrame()

    def _truncate_progress(self, epochs: int) -> None:
        """Keep the header and the first ``epochs`` rows (those covered by the checkpoint)."""
        path = self.path / self.PROGRESS
        if not path.exists():
            return
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
        if len(rows) - 1 > epochs:
            tmp = path.with_name(path.name + ".tmp")
            with tmp.open("w", newline="") as f:
                csv.writer(f).writerows(rows[: epochs + 1])
            os.replace(tmp, path)

    # -- checkpoints -------------------------------------------------------------
    def save_checkpoint(self, state: dict[str, Any], epochs_done: int) -> None:
        """Write ``state`` atomically, recording that ``epochs_done`` epochs are complete."""
        path = self.path / self.CHECKPOINT
        tmp = path.with_name(path.name + ".tmp")
        torch.save({"epochs_done": int(epochs_done), "state": state}, tmp)
        os.replace(tmp, path)

    def load_checkpoint(self) -> tuple[int, dict[str, Any]] | None:
        """``(epochs_done, state)`` of the last checkpoint, or ``None`` for a fresh run.

        Loads with ``weights_only=True`` and drops progress rows written after it.
        """
        path = self.path / self.CHECKPOINT
        if not path.exists():
            self._truncate_progress(0)
            return None
        blob = torch.load(path, weights_only=True)
        self._truncate_progress(blob["epochs_done"])
        return blob["epochs_done"], blob["state"]

    # -- one trainer at a time ----------------------------------------------------
    LOCK = ".lock"

    @contextlib.contextmanager
    def exclusive(self):
        """Hold this folder's lock while training in it; raise :class:`RunBusy` if another
        process holds it. Two trainers on one folder would interleave their progress rows
        and overwrite each other's checkpoints. The lock is an ``flock`` on ``.lock``, so
        the kernel releases it when its holder dies: a killed run never blocks its resume."""
        path = self.path / self.LOCK
        with path.open("a+") as f:
            try:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.seek(0)
                holder = f.read().strip() or "unknown"
                raise RunBusy(f"{self.path} is being trained by another process (pid {holder}); "
                              f"wait for it to finish or stop it") from None
            f.seek(0)
            f.truncate()
            f.write(f"{os.getpid()}\n")
            f.flush()
            try:
                yield self
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    # -- completion --------------------------------------------------------------
    def mark_done(self, summary: dict[str, Any] | None = None) -> None:
        """Record that the run finished (with an optional JSON summary)."""
        _atomic_write_text(self.path / self.DONE,
                           json.dumps(_jsonable(summary or {}), indent=2, sort_keys=True) + "\n")

    @property
    def done(self) -> bool:
        return (self.path / self.DONE).exists()


def _fmt(value: Any) -> Any:
    # repr-exact floats keep progress.csv bit-reproducible across identical runs.
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, (np.integer,)):
        return int(value)
    return value
