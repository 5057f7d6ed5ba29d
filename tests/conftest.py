"""Test-suite settings shared by every test file."""

import os

import torch
from hypothesis import settings

# CI runs the same examples every time (a failure there is reproducible, never a fluke);
# locally hypothesis explores new examples on each run.
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("dev", deadline=None)
settings.load_profile("ci" if os.environ.get("CI", "").lower() in {"1", "true", "yes"} else "dev")

# One torch thread: the numbers do not depend on the machine's core count, and the
# two cores of CI are not oversubscribed by tests that run beside notebook kernels.
torch.set_num_threads(1)
