"""Bitwise identity of training across an optimisation: this tree's ``src/`` against a git revision's.

    .venv/bin/python benchmarks/bitwise.py --baseline HEAD                 # the working tree vs HEAD
    .venv/bin/python benchmarks/bitwise.py --baseline aea888c --epochs 4
    .venv/bin/python benchmarks/bitwise.py --baseline 1422b45 --set anchor=update \
        --set mstep.beta_tilde_schedule=dual --set mstep.loss_impl=terms --set fused_adam=false

Issue 8's acceptance: an optimisation keeps training results bitwise identical for a
fixed seed, or its change in numbers is explained. For each learner this trains the
same short run twice, once with this checkout's ``src/`` and once with ``REV``'s
(``git archive``, as ``benchmarks/training.py --baseline`` does), each in a fresh
subprocess, and compares

* ``progress.csv`` without its timing columns (``wall_time``, ``steps_per_s``);
* the SHA-256 of every tensor of the final checkpoint (weights, targets, optimizer
  state, multipliers, RNG states, replay buffer), leaf by leaf.

Runs: ``smoke``-budget CVPO-vanilla, SAFER, PPOL and SA-PPOL(MC) on Ball-Circle, and
CVPO-vanilla and SAFER at the peer's matched settings (``_common.MATCHED``) for
``--epochs`` epochs of 1000 env steps. Prints one line per run and exits 1 on any
difference. Not a timing benchmark (``make bench`` skips it: it takes minutes).

``--set PATH=VALUE`` (repeatable) sets a config field on both sides, in every run whose config
class has it (``anchor`` only in the off-policy runs). A baseline from before a change of
defaults (``safer_lit.configs.ADOPTED``) trains other numbers by design; the runs agree again
with the old values set (``safer_lit.configs.PREDATED``), as in the third line above, for
the commit that adopted issue 20's and 24's defaults against its parent 1422b45.
"""

from __future__ import annotations

import _common  # noqa: F401  (threads, quiet progress bars)

import argparse  # noqa: E402
import csv  # noqa: E402
import hashlib  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

from training import export_src  # noqa: E402

RUNS = ("smoke:cvpo-vanilla", "smoke:safer", "smoke:ppol", "smoke:sa-ppol-mc",
        "matched:cvpo-vanilla", "matched:safer")
TIMING_COLUMNS = {"wall_time", "steps_per_s"}


def _digest_tree(obj, prefix: str, out: dict[str, str]) -> None:
    import numpy as np
    import torch

    if isinstance(obj, torch.Tensor):
        t = obj.detach().contiguous()
        out[prefix] = hashlib.sha256(t.numpy().tobytes() + str(t.dtype).encode()).hexdigest()
    elif isinstance(obj, np.ndarray):
        out[prefix] = hashlib.sha256(np.ascontiguousarray(obj).tobytes()).hexdigest()
    elif isinstance(obj, dict):
        for k in sorted(obj, key=str):
            if k == "foreach":   # an optimizer flag, not a number
                continue
            _digest_tree(obj[k], f"{prefix}/{k}", out)
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _digest_tree(v, f"{prefix}/{i}", out)
    else:
        out[prefix] = repr(obj)


def _for(cls, overrides: dict) -> dict:
    """The ``overrides`` whose paths ``cls`` has (``configs.resolve``)."""
    if not overrides:
        return {}
    from safer_lit import configs

    out = {}
    for key, value in overrides.items():
        try:
            configs.resolve(cls, key)
        except ValueError:
            continue
        out[key] = value
    return out


def one(run: str, epochs: int, out_dir: Path, overrides: dict | None = None) -> dict:
    """Train ``run`` into ``out_dir`` in this process, with the ``overrides`` its config class
    has; return its digests."""
    import torch

    from safer_lit import offpolicy
    from safer_lit.budgets import get_budget
    from safer_lit.runs import RunDir
    try:                # the on-policy learner's module was `safer_lit.agents` before the rename
        from safer_lit import onpolicy
    except ImportError:
        from safer_lit import agents as onpolicy

    budget_name, method = run.split(":")
    task = _common.TASK
    overrides = overrides or {}

    def kw(cls) -> dict:    # no keyword without overrides: an old baseline may not take it
        mine = _for(cls, overrides)
        return {"overrides": mine} if mine else {}

    if method in onpolicy.METHODS:
        config = onpolicy.make_config(method, task, 0, get_budget("smoke"),
                                      **kw(onpolicy.OnPolicyConfig))
        onpolicy.train(config, out_dir)
    elif budget_name == "smoke":
        offpolicy.train(offpolicy.make_config(method, task, 0, get_budget("smoke"),
                                              **kw(offpolicy.OffPolicyConfig)), out_dir)
    else:
        config = offpolicy.make_config(method, task, 0, get_budget("small"), epochs=epochs,
                                       **_common.MATCHED, **kw(offpolicy.OffPolicyConfig))
        offpolicy.train(config, out_dir)
    with open(out_dir / "progress.csv", newline="") as f:
        rows = [{k: v for k, v in row.items() if k not in TIMING_COLUMNS} for row in csv.DictReader(f)]
    state = torch.load(out_dir / RunDir.CHECKPOINT, weights_only=True)
    tensors: dict[str, str] = {}
    _digest_tree(state, "checkpoint", tensors)
    return {"progress": hashlib.sha256(json.dumps(rows).encode()).hexdigest(),
            "epochs": len(rows), "tensors": tensors}


def run_subprocess(run: str, epochs: int, src: Path, tmp: Path, overrides: dict) -> dict:
    env = {**os.environ, "PYTHONPATH": str(src)}
    out_dir = tmp / f"{src.parent.name}-{run.replace(':', '-')}"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--one", run, "--epochs", str(epochs),
           "--out", str(out_dir), "--overrides", json.dumps(overrides)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise RuntimeError(f"{run} with {src} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def _parse_set(items: list[str]) -> dict:
    """``--set`` items as ``{path: value}`` (``notebooks.parse_parameter``); a path that neither
    learner's config has is refused, naming the config classes."""
    from safer_lit import configs, offpolicy, onpolicy
    from safer_lit.notebooks import parse_parameter

    out = {}
    for item in items:
        try:
            key, value = parse_parameter(item)
        except ValueError as err:
            raise SystemExit(f"--set {item!r}: {err}") from None
        classes = (offpolicy.OffPolicyConfig, onpolicy.OnPolicyConfig)
        if not any(_for(cls, {key: value}) for cls in classes):
            raise SystemExit(f"--set {item!r}: {key!r} is a field of neither OffPolicyConfig nor "
                             f"OnPolicyConfig")
        out[key] = value
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="HEAD", help="git revision to compare against")
    parser.add_argument("--epochs", type=int, default=4, help="epochs of the matched runs")
    parser.add_argument("--only", default=None, help="comma-separated subset of " + ",".join(RUNS))
    parser.add_argument("--set", action="append", default=[], metavar="PATH=VALUE",
                        help="a config field set on both sides (repeatable), e.g. anchor=update")
    parser.add_argument("--one", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--out", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--overrides", default="{}", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one(args.one, args.epochs, Path(args.out), json.loads(args.overrides))))
        return
    runs = RUNS if args.only is None else tuple(args.only.split(","))
    unknown = sorted(set(runs) - set(RUNS))
    if unknown:
        raise SystemExit(f"unknown runs {unknown}; choose from {list(RUNS)}")
    overrides = _parse_set(args.set)
    root = Path(__file__).resolve().parents[1]
    rev = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", args.baseline],
                         capture_output=True, text=True, check=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "src"],
                           capture_output=True, text=True, check=True).stdout.strip()
    print(f"this tree ({'uncommitted changes in src/' if dirty else 'clean src/'}) vs {rev}"
          + (f", both with {overrides}" if overrides else ""))
    failed = False
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        base_src = export_src(rev, tmp / f"rev-{rev}")
        for run in runs:
            now = run_subprocess(run, args.epochs, root / "src", tmp, overrides)
            base = run_subprocess(run, args.epochs, base_src, tmp, overrides)
            differ = sorted(k for k in set(now["tensors"]) | set(base["tensors"])
                            if now["tensors"].get(k) != base["tensors"].get(k))
            same = now["progress"] == base["progress"] and not differ
            failed |= not same
            print(f"{run:24s} {now['epochs']} epochs  progress.csv "
                  f"{'same' if now['progress'] == base['progress'] else 'DIFFERS'}  "
                  f"checkpoint tensors {len(now['tensors']) - len(differ)}/{len(now['tensors'])} same"
                  + (f"  (first differing: {differ[:3]})" if differ else ""))
    print("bitwise identical" if not failed else "DIFFERENCES FOUND")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
