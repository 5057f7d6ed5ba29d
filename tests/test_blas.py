"""safer_lit.blas: the E-step solve runs on one BLAS thread whatever the caller set, with the
numbers of one thread."""

import json
import os
import subprocess
import sys

import numpy as np

from safer_lit import blas, estep

_CHILD = """
import hashlib, json
from safer_lit import estep
from safer_lit.blas import blas_libraries
inst = estep.random_instance(64, 32, seed=3)
seen = []
orig = estep._solve
def spy(*a, **k):
    seen.append([lib.get_num_threads() for lib in blas_libraries()])
    return orig(*a, **k)
estep._solve = spy
sol = estep.solve_dual(*inst.args())
print(json.dumps({"inside": seen[0], "after": [lib.get_num_threads() for lib in blas_libraries()],
                  "q": hashlib.sha256(sol.q.tobytes()).hexdigest(), "eta": sol.eta.hex()}))
"""


def _child(threads):
    env = {k: v for k, v in os.environ.items()
           if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    if threads is not None:
        env.update(OPENBLAS_NUM_THREADS=str(threads), OMP_NUM_THREADS=str(threads),
                   MKL_NUM_THREADS=str(threads))
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, env=env,
                         check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_solve_dual_limits_its_pool_and_restores_it():
    two, one = _child(2), _child(1)
    assert two["inside"] == [1] * len(two["inside"]) and len(two["inside"]) >= 1
    assert two["after"] == [2] * len(two["after"])          # the caller's setting is restored
    assert one["inside"] == one["after"] == [1] * len(one["after"])
    assert (two["q"], two["eta"]) == (one["q"], one["eta"])  # the numbers of one thread


def test_limiter_restores_the_pool_after_an_exception():
    libs = blas.blas_libraries()
    before = [lib.get_num_threads() for lib in libs]

    @blas.one_blas_thread
    def boom():
        assert all(lib.get_num_threads() == 1 for lib in libs)
        raise RuntimeError("inside")

    try:
        boom()
    except RuntimeError:
        pass
    assert [lib.get_num_threads() for lib in libs] == before


def test_decorated_solve_dual_keeps_its_signature_and_result():
    inst = estep.random_instance(16, 8, seed=1)
    a, b = estep.solve_dual(*inst.args()), estep.solve_dual.__wrapped__(*inst.args())
    assert np.array_equal(a.q, b.q) and a.eta == b.eta and a.lam == b.lam
    assert estep.solve_dual.__name__ == "solve_dual"
