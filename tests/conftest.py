"""Test-suite settings shared by every test file."""

import os
import sys

# Before torch and numpy load: the package's kernel pins (safer_lit.machine.PINS) in this
# process too, as in the workers and kernels it starts (they inherit the environment).
if "numpy" in sys.modules:                                           # pragma: no cover
    raise RuntimeError("numpy was imported before tests/conftest.py: the kernel pins of "
                       "safer_lit cannot apply to this process (see safer_lit/__init__.py)")
import safer_lit  # noqa: E402,F401  (sets the pins)
import torch  # noqa: E402
from hypothesis import settings

# CI runs the same examples every time (a failure there is reproducible, never a fluke);
# locally hypothesis explores new examples on each run.
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("dev", deadline=None)
settings.load_profile("ci" if os.environ.get("CI", "").lower() in {"1", "true", "yes"} else "dev")

# One torch thread: the numbers do not depend on the machine's core count, and the
# two cores of CI are not oversubscribed by tests that run beside notebook kernels.
torch.set_num_threads(1)


# The slowest files first: `make test` runs two xdist workers, one file each at a time
# (--dist loadfile), and a long file scheduled last would leave one worker idle while the
# other runs it (docs/CONVENTIONS.md, "Tests"). The sort is stable: the rest keep pytest's order.
SLOW_FIRST = ("test_notebooks.py", "test_sweep.py", "test_zoo.py", "test_evaluate.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))


# -- one real smoke-budget run, shared by the agent-file and replication tests -------------

import importlib.util  # noqa: E402
from pathlib import Path as _Path  # noqa: E402

import pytest  # noqa: E402


def load_script(relpath: str):
    """A script of the repository that is not in the package (``tools/``, ``benchmarks/``),
    imported as a module from its path relative to the repository root."""
    path = _Path(__file__).resolve().parents[1] / relpath
    spec = importlib.util.spec_from_file_location(path.stem + "_script", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="session")
def script():
    """:func:`load_script`, for the tests of ``tools/`` and ``benchmarks/``."""
    return load_script


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """A finished smoke-budget CVPO-vanilla run (Ball-Circle, seed 0), trained and evaluated
    (natural, MC, MR) through the sweep's own job (:func:`safer_lit.sweep.run_job`: the
    evaluations are of the agent in memory), in a session folder: ``(live run dir, job)``.
    Tests copy it before changing anything."""
    from safer_lit import sweep

    root = tmp_path_factory.mktemp("smoke-run")
    old = {k: os.environ.get(k) for k in ("SAFER_LIT_RUNS", "SAFER_LIT_RESULTS", "SAFER_LIT_QUIET")}
    os.environ.update(SAFER_LIT_RUNS=str(root / "runs"), SAFER_LIT_RESULTS=str(root / "results"),
                      SAFER_LIT_QUIET="1")
    try:
        job = sweep.Job("ball-circle", "cvpo-vanilla", 0, "smoke")
        result = sweep.run_job(job, root / "runs" / "smoke")
        assert result.status == "done", result.error
    finally:
        for k, v in old.items():
            os.environ.pop(k, None) if v is None else os.environ.__setitem__(k, v)
    from pathlib import Path

    return Path(result.path), job
