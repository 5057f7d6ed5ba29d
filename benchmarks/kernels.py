"""Pinned float kernels: does pinning a library's dispatch change a run's numbers, and what does it cost?

    .venv/bin/python benchmarks/kernels.py                 # every setting, 2 timing rounds
    .venv/bin/python benchmarks/kernels.py --rounds 3 --epochs 2
    .venv/bin/python benchmarks/kernels.py --settings unset ATEN_CPU_CAPABILITY=default \
        --runs smoke:cvpo-vanilla smoke:safer --timed smoke:safer --rounds 3   # a quick look

A run's numbers depend on the float kernels that computed them (``safer_lit.machine``):
torch dispatches its vectorised kernels by CPU capability (``ATEN_CPU_CAPABILITY`` pins it:
``default``, ``avx2``, ``avx512``), its matrix products run in the MKL it links
(``MKL_CBWR`` pins MKL's code path: ``COMPATIBLE``, ``AVX2``, ...), and numpy's OpenBLAS picks
a core type (``OPENBLAS_CORETYPE``). For each setting this trains the same short runs in a
fresh subprocess (``bitwise.py --one``: the progress rows without timing columns, and the
SHA-256 of every tensor of the final checkpoint) and compares them with the run without
any pin. Timing: the matched CVPO-vanilla run (``_common.MATCHED``), its training wall time
(``progress.csv``), the settings interleaved in each round so that the machine's load falls
on all of them alike.

What this can show is limited to this machine: a pin that changes nothing here may still be
the one that makes two different CPUs agree, and only a run on the other CPU can tell.
"""

from __future__ import annotations

import _common  # noqa: F401  (threads, quiet progress bars)

import argparse  # noqa: E402
import csv  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from bitwise import RUNS  # noqa: E402

from safer_lit.machine import PINS  # noqa: E402

HERE = Path(__file__).resolve().parent
SETTINGS: dict[str, dict[str, str]] = {
    "unset": {},
    "ATEN_CPU_CAPABILITY=default": {"ATEN_CPU_CAPABILITY": "default"},
    "ATEN_CPU_CAPABILITY=avx2": {"ATEN_CPU_CAPABILITY": "avx2"},
    "MKL_CBWR=COMPATIBLE": {"MKL_CBWR": "COMPATIBLE"},
    "MKL_CBWR=AVX2": {"MKL_CBWR": "AVX2"},
    "OPENBLAS_CORETYPE=Prescott": {"OPENBLAS_CORETYPE": "Prescott"},
    "avx2+COMPATIBLE+Haswell": {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "COMPATIBLE",
                                "OPENBLAS_CORETYPE": "Haswell"},
    "default+COMPATIBLE+Prescott": {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE",
                                    "OPENBLAS_CORETYPE": "Prescott"},
    # what `import safer_lit` sets (safer_lit.machine.PINS)
    "pins": dict(PINS),
}
"""Environment settings tried; ``unset`` is the reference: no pin at all, the package's own
(``safer_lit.machine.PINS``) switched off by ``SAFER_LIT_PIN_KERNELS=0``."""
_PIN_VARIABLES = ("ATEN_CPU_CAPABILITY", "MKL_CBWR", *PINS)
DIGEST_RUNS = ("smoke:cvpo-vanilla", "smoke:safer", "matched:cvpo-vanilla")
TIMED_RUN = "matched:cvpo-vanilla"


def child(run: str, epochs: int, out: Path) -> None:
    """In the subprocess: train ``run`` (bitwise.one), report its digests and what dispatched."""
    import torch
    from threadpoolctl import threadpool_info

    from bitwise import one

    result = one(run, epochs, out)
    with open(out / "progress.csv", newline="") as f:
        result["train_seconds"] = sum(float(r["wall_time"]) for r in csv.DictReader(f))
    result["capability"] = torch.backends.cpu.get_cpu_capability()
    result["coretype"] = sorted({str(lib.get("architecture")) for lib in threadpool_info()
                                 if lib.get("user_api") == "blas"})
    print(json.dumps(result))


def run_child(run: str, epochs: int, setting: str, tmp: Path, tag: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in _PIN_VARIABLES}
    env["SAFER_LIT_PIN_KERNELS"] = "0"           # only the setting's own pins
    env.update(SETTINGS[setting])
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent / "src"), str(HERE)])
    out = tmp / f"{setting.replace(' ', '_').replace(',', '')}-{run.replace(':', '-')}-{tag}"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", run, "--epochs",
           str(epochs), "--out", str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    if res.returncode != 0:
        raise RuntimeError(f"{run} under {setting} failed:\n{res.stderr[-3000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--epochs", type=int, default=2, help="epochs of each run (default 2)")
    parser.add_argument("--rounds", type=int, default=2, help="interleaved timing rounds")
    parser.add_argument("--settings", nargs="+", choices=list(SETTINGS), default=list(SETTINGS),
                        metavar="SETTING", help=f"settings to try, of {list(SETTINGS)} "
                        "(default all; unset, the reference, is always run)")
    parser.add_argument("--runs", nargs="+", choices=RUNS, default=list(DIGEST_RUNS),
                        metavar="RUN", help=f"runs compared bitwise, of {list(RUNS)} "
                        f"(default {list(DIGEST_RUNS)})")
    parser.add_argument("--timed", choices=RUNS, default=TIMED_RUN, metavar="RUN",
                        help=f"the run timed in every round (default {TIMED_RUN})")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--out", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        child(args.child, args.epochs, Path(args.out))
        return
    settings = ["unset", *(s for s in args.settings if s != "unset")]
    digest_runs = tuple(dict.fromkeys([*args.runs, args.timed]))
    t0 = time.perf_counter()
    digests: dict[tuple[str, str], dict] = {}
    seconds: dict[str, list[float]] = {s: [] for s in settings}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for round_ in range(args.rounds):
            for setting in settings:
                runs = digest_runs if round_ == 0 else (args.timed,)
                for run in runs:
                    r = run_child(run, args.epochs, setting, tmp, f"r{round_}")
                    digests.setdefault((setting, run), r)
                    if run == args.timed:
                        seconds[setting].append(r["train_seconds"])
    print(f"{'setting':30s} {'capability':>10s} {'openblas':>9s}  "
          + "  ".join(f"{r:>20s}" for r in digest_runs) + f"  {'s (median)':>10s} {'ratio':>6s}")
    base_time = statistics.median(seconds["unset"])
    for setting in settings:
        cells = []
        for run in digest_runs:
            a, b = digests[setting, run], digests["unset", run]
            differ = sum(a["tensors"].get(k) != b["tensors"].get(k)
                         for k in set(a["tensors"]) | set(b["tensors"]))
            same = a["progress"] == b["progress"] and differ == 0
            cells.append("identical" if same else f"DIFFERS ({differ} tensors)")
        t = statistics.median(seconds[setting])
        d = digests[setting, args.timed]
        print(f"{setting:30s} {d['capability']:>10s} {','.join(d['coretype']):>9s}  "
              + "  ".join(f"{c:>20s}" for c in cells) + f"  {t:10.1f} {t / base_time:6.2f}")
    from safer_lit.machine import machine_info

    m = machine_info()
    print(_common.machine_line(f"{args.epochs}-epoch runs vs unset; timing: {args.timed}, "
                               f"{args.rounds} interleaved rounds", t0))
    print(f"# cpu {m['cpu']} | torch capability {m['cpu_capability']} | torch BLAS "
          f"{m['torch_blas']} | " + ", ".join(f"{b.get('internal_api')} {b.get('version')} "
                                              f"{b.get('architecture', '')}".strip()
                                              for b in m["blas"]))


if __name__ == "__main__":
    main()
