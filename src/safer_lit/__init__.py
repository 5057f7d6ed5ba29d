"""safer-lit: a literate reproduction of SAFER (Liu et al., ICML 2023).

"Towards Robust and Safe Reinforcement Learning with Benign Off-policy Data".
Modules are named after the paper's parts; see README.md for the map.
"""

__version__ = "0.1.0"
