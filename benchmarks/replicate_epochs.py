"""Re-train the first epochs of a recorded off-policy run here and compare its progress rows bit for bit.

    .venv/bin/python benchmarks/replicate_epochs.py RUN_DIR [--epochs 12]
    SAFER_LIT_PIN_KERNELS=0 .venv/bin/python benchmarks/replicate_epochs.py RUN_DIR   # unpinned

``RUN_DIR`` is any finished run folder with ``config.json`` and ``progress.csv`` (a record, an
archived run). Its config is read as today's code reads it (``configs.normalize``), trained
for ``--epochs`` epochs in a temporary folder, and the rows compared column by column (the
timing columns aside; NaN equals NaN). This is the check behind README's "Pinned kernels give
identity across AVX2 and AVX-512": a run recorded on one machine, its first epochs on another,
without waiting for the whole run (``safer-lit replicate`` does the whole run).
"""

from __future__ import annotations

import safer_lit  # noqa: F401  (the kernel pins, before numpy loads)

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from safer_lit import configs, machine, offpolicy, training  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--epochs", type=int, default=12)
    args = ap.parse_args()
    os.environ.setdefault("SAFER_LIT_QUIET", "1")
    values = configs.normalize(offpolicy.OffPolicyConfig,
                               json.loads((args.run / "config.json").read_text()))
    cfg = training.config_from_dict(offpolicy.OffPolicyConfig, values)
    out = Path(tempfile.mkdtemp()) / "run"
    offpolicy.train(cfg, out, stop_after=args.epochs)
    a = pd.read_csv(args.run / "progress.csv").head(args.epochs)
    b = pd.read_csv(out / "progress.csv").head(args.epochs)
    here = machine.machine_info()
    done = args.run / "done.json"
    there = json.loads(done.read_text()).get("machine") if done.exists() else None
    print(f"record {args.run} ({machine.machine_tag(there)}); here {here['tag']}, "
          f"pinned {here['pinned'] or 'nothing'}, numpy SIMD {here['numpy_simd']}, "
          f"BLAS core types {sorted({str(x.get('architecture')) for x in here['blas'] if x.get('user_api') == 'blas'})}")
    differ = []
    for c in (c for c in a.columns if c not in ("wall_time", "steps_per_s")):
        x, y = a[c].to_numpy(), b[c].to_numpy()
        same = (x == y) | (pd.isna(x) & pd.isna(y))
        if not same.all():
            i = int(np.flatnonzero(~same)[0])
            differ.append(f"{c} (epoch {int(a.epoch.iloc[i])}: {x[i]!r} here {y[i]!r})")
    print(f"epochs 1-{args.epochs} bitwise identical: {'yes' if not differ else 'no'}")
    for line in differ:
        print("  differs:", line)


if __name__ == "__main__":
    main()
