"""safer-lit: a literate reproduction of SAFER (Liu et al., ICML 2023).

"Towards Robust and Safe Reinforcement Learning with Benign Off-policy Data".
Modules are named after the paper's parts; see README.md for the map.
"""

import os as _os

__version__ = "0.1.0"

# Float kernels of an AVX2 machine, set before numpy loads (this package's first import does
# it; child processes, i.e. sweep workers and notebook kernels, inherit it): numpy's OpenBLAS
# core type and numpy's own SIMD loops are what made an AVX-512 run differ from an AVX2 one.
# README, "What reproducible means here"; safer_lit.machine.PINS. SAFER_LIT_PIN_KERNELS=0
# keeps the machine's own kernels; a variable the caller set is kept as it is.
if _os.environ.get("SAFER_LIT_PIN_KERNELS", "1") != "0":
    for _name, _value in (("OPENBLAS_CORETYPE", "Haswell"),
                          ("NPY_DISABLE_CPU_FEATURES", "X86_V4,AVX512_ICL,AVX512_SPR")):
        _os.environ.setdefault(_name, _value)
