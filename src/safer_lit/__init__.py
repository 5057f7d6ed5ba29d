"""safer-lit: a literate reproduction of SAFER (Liu et al., ICML 2023).

"Towards Robust and Safe Reinforcement Learning with Benign Off-policy Data".
Modules are named after the paper's parts; see README.md for the map.
"""

__version__ = "0.1.0"

# Float kernels of an AVX2 machine, set before numpy loads (this package's first import does
# it; sweep workers and notebook kernels inherit it): README, "What reproducible means here".
from .machine import pin_kernels as _pin_kernels  # noqa: E402  (imports no numpy)

_pin_kernels()
