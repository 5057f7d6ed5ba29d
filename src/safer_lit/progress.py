"""Progress bars that are informative at a terminal and quiet under CI.

Long loops (episodes, instances, training epochs, sweep jobs) go through
:func:`progress`. Set ``CI=true`` or ``SAFER_LIT_QUIET=1`` to silence them;
CI sets the former. Text bars are used in notebooks too, so executed copies
under ``build/`` stay readable without widget state.
"""

from __future__ import annotations

import os
from typing import Iterable, TypeVar

from tqdm import tqdm

__all__ = ["quiet", "progress"]

T = TypeVar("T")
_TRUE = {"1", "true", "yes", "on"}


def quiet() -> bool:
    """True when progress output should be suppressed (``CI`` or ``SAFER_LIT_QUIET``)."""
    return any(os.environ.get(k, "").strip().lower() in _TRUE for k in ("CI", "SAFER_LIT_QUIET"))


def progress(iterable: Iterable[T], desc: str = "", total: int | None = None, **kwargs) -> Iterable[T]:
    """``tqdm`` over ``iterable`` unless :func:`quiet`; extra keywords go to ``tqdm``."""
    return tqdm(iterable, desc=desc, total=total, disable=quiet(), dynamic_ncols=True, **kwargs)
