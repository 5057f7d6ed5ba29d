"""The machine a run was trained on: what its numbers depend on besides the seed.

The same seed on the same machine gives the same numbers bit for bit. On another machine
the float kernels may differ: torch dispatches its vectorised kernels by the CPU's
instruction set (``torch.backends.cpu.get_cpu_capability()``: ``AVX2``, ``AVX512``, ...;
``ATEN_CPU_CAPABILITY`` pins it), its matrix products go through the MKL it is built with
(``MKL_CBWR`` pins MKL's code path), and numpy's OpenBLAS picks a core type
(``OPENBLAS_CORETYPE`` pins it). A summed float depends on the order of its terms, so two
kernels give different last bits, and a training run amplifies them epoch by epoch.

:func:`machine_info` records all of that in ``done.json`` and in the shipped ``agent.pt``:
the CPU model, torch's CPU capability, the BLAS libraries with their core types
(``threadpoolctl``) and torch's own BLAS, the versions of torch, numpy and pybullet, and the
kernel-pinning variables that were set. :func:`machine_tag` derives a short name from it
(``amd-epyc-avx2``, ``intel-xeon-avx512``): the folder of a replication under
``results/<budget>/replications/``. :func:`same_kernels` says whether two records ran the
same kernels, i.e. whether they must agree bit for bit.
"""

from __future__ import annotations

import platform
import re
from importlib import metadata
from pathlib import Path
from typing import Any, Mapping

__all__ = ["PINNING_VARIABLES", "PINS", "pin_kernels", "numpy_simd", "machine_info",
           "machine_tag", "cpu_model", "same_kernels", "kernels", "UNKNOWN_TAG"]

PINNING_VARIABLES: tuple[str, ...] = ("ATEN_CPU_CAPABILITY", "MKL_CBWR", "OPENBLAS_CORETYPE",
                                      "ONEDNN_MAX_CPU_ISA", "NPY_DISABLE_CPU_FEATURES")
"""Environment variables that pin a library's kernel dispatch (recorded when set)."""
PINS: dict[str, str] = {"OPENBLAS_CORETYPE": "Haswell",
                        "NPY_DISABLE_CPU_FEATURES": "X86_V4,AVX512_ICL,AVX512_SPR"}
"""The pins ``import safer_lit`` sets (:func:`pin_kernels`). With them, a run on an AVX-512
machine gives the bits of the same run on an AVX2 one (README, "What reproducible means here")."""
UNKNOWN_TAG = "unrecorded-machine"
"""Tag of a record that names no machine (written before records carried one)."""


def pin_kernels() -> None:
    """Set :data:`PINS` in the environment, each unless the caller set it, all unless
    ``SAFER_LIT_PIN_KERNELS=0``. Only libraries loaded afterwards see them: ``import safer_lit``
    calls this before numpy loads, and child processes inherit the environment."""
    import os

    if os.environ.get("SAFER_LIT_PIN_KERNELS", "1") != "0":
        for name, value in PINS.items():
            os.environ.setdefault(name, value)


def numpy_simd() -> list[str]:
    """numpy's SIMD dispatch targets in use in this process (``numpy.show_runtime``'s
    ``found``): what ``NPY_DISABLE_CPU_FEATURES`` leaves of the CPU's."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]


def cpu_model(cpuinfo: str | None = None) -> str:
    """The CPU's model name: ``/proc/cpuinfo``'s first ``model name`` (or ``cpuinfo``, its
    text), else :func:`platform.processor`, else ``"unknown"``."""
    if cpuinfo is None:
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            cpuinfo = ""
    match = re.search(r"^model name\s*:\s*(.+)$", cpuinfo, flags=re.M)
    if match:
        return match.group(1).strip()
    return platform.processor() or platform.machine() or "unknown"


def _version(package: str) -> str | None:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return None


def _torch_blas() -> str | None:
    """torch's own BLAS (linked into libtorch, so threadpoolctl cannot see it)."""
    import torch

    text = torch.__config__.show()
    match = re.search(r"Math Kernel Library Version ([^\s]+)", text)
    if match:
        return f"mkl {match.group(1)}"
    match = re.search(r"BLAS_INFO=([^,\s]+)", text)
    return match.group(1) if match else None


def run_libraries() -> list[dict[str, Any]]:
    """The BLAS and OpenMP libraries of ``threadpoolctl.threadpool_info()`` that a run computes
    with: the OpenMP runtimes, and the BLAS copies of numpy and scipy (the E-step's), both
    imported first. Other packages bring their own copies (cvxpy's SCS an older OpenBLAS,
    which names the same CPU's core type differently), so the whole list depends on what the
    process happened to import; the BLAS copies of numpy and scipy do not. Where neither ships
    its own (a system or conda BLAS), every BLAS loaded is kept."""
    from pathlib import Path

    import numpy
    import scipy.linalg  # noqa: F401  (loads scipy's BLAS)
    from threadpoolctl import threadpool_info

    libs = threadpool_info()
    homes = [Path(numpy.__file__).parent, Path(scipy.linalg.__file__).parent.parent]
    # numpy/, numpy.libs/, scipy/, scipy.libs/ beside them in site-packages
    owned = [lib for lib in libs if lib.get("user_api") == "blas" and any(
        Path(lib.get("filepath", "")).is_relative_to(home.parent)
        and Path(lib["filepath"]).relative_to(home.parent).parts[0].split(".")[0] == home.name
        for home in homes)]
    blas = owned or [lib for lib in libs if lib.get("user_api") == "blas"]
    return [lib for lib in libs if lib.get("user_api") != "blas"] + blas


def machine_info() -> dict[str, Any]:
    """What the numbers of a run on this machine depend on, as plain JSON data.

    ``blas`` lists the BLAS/OpenMP libraries a run computes with
    (``threadpoolctl.threadpool_info()``: API, library, version, core type and threading
    layer; not the thread counts or file paths): :func:`run_libraries`. ``pinned`` holds the
    :data:`PINNING_VARIABLES` that are set. ``tag`` is :func:`machine_tag` of the rest.
    """
    import os

    import torch

    blas = [{k: lib.get(k) for k in ("user_api", "internal_api", "prefix", "version",
                                     "architecture", "threading_layer") if lib.get(k) is not None}
            for lib in run_libraries()]
    info = {
        "cpu": cpu_model(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "machine": platform.machine(),
        "blas": sorted(blas, key=lambda d: (d.get("user_api", ""), d.get("prefix", ""))),
        "torch_blas": _torch_blas(),
        "torch": torch.__version__,
        "numpy": _version("numpy"),
        "numpy_simd": numpy_simd(),
        "pybullet": _version("pybullet"),
        "python": platform.python_version(),
        "pinned": {k: os.environ[k] for k in PINNING_VARIABLES if os.environ.get(k)},
    }
    info["tag"] = machine_tag(info)
    return info


_NOISE = re.compile(r"\((?:r|tm)\)|\b(?:cpu|processor|\d+-core)\b", flags=re.I)


def machine_tag(info: Mapping[str, Any] | None) -> str:
    """A short folder name for a machine: vendor, family and CPU capability, lower case.

    ``AMD EPYC 7B13`` with ``AVX2`` -> ``amd-epyc-avx2``; ``Intel(R) Xeon(R) Platinum 8375C
    CPU @ 2.90GHz`` with ``AVX512`` -> ``intel-xeon-avx512``. A record without a machine
    (``None`` or ``{}``) is :data:`UNKNOWN_TAG`.
    """
    if not info:
        return UNKNOWN_TAG
    if info.get("tag"):
        return str(info["tag"])
    words = re.sub(r"[^a-z0-9]+", " ", _NOISE.sub(" ", str(info.get("cpu", "")).split("@")[0])
                   .lower()).split()
    name = words[:2] if words else ["unknown"]
    capability = re.sub(r"[^a-z0-9]+", "", str(info.get("cpu_capability") or "").lower())
    return "-".join(name + ([capability] if capability else []))


_EFFECT_RECORDED = ("ATEN_CPU_CAPABILITY", "OPENBLAS_CORETYPE", "NPY_DISABLE_CPU_FEATURES")
"""Pins whose effect the record states itself (``cpu_capability``, the BLAS core types,
``numpy_simd``): compared by that effect, so a pin that changes nothing on a machine (Haswell
on an AVX2 CPU) does not make its runs another machine's."""


def kernels(info: Mapping[str, Any] | None) -> tuple | None:
    """What decides the numbers of a run besides its seed: CPU capability, BLAS core types,
    torch's BLAS, the torch, numpy and pybullet versions, numpy's SIMD targets (records from
    before the field: ``None``), the pins whose effect is not recorded otherwise. ``None`` for
    a record without a machine."""
    if not info:
        return None
    # core types only: numpy's and scipy's copies may be one library or two
    blas = tuple(sorted({str(b.get("architecture")) for b in info.get("blas", ())
                         if b.get("user_api") == "blas"}))
    simd = info.get("numpy_simd")
    return (info.get("cpu_capability"), blas, info.get("torch_blas"), info.get("torch"),
            info.get("numpy"), info.get("pybullet"),
            tuple(sorted((k, v) for k, v in (info.get("pinned") or {}).items()
                         if k not in _EFFECT_RECORDED)),
            None if simd is None else tuple(simd))


def same_kernels(a: Mapping[str, Any] | None, b: Mapping[str, Any] | None) -> bool | None:
    """Whether two machine records ran the same kernels (so their runs must agree bit for
    bit); ``None`` when either names no machine."""
    ka, kb = kernels(a), kernels(b)
    if ka is None or kb is None:
        return None
    if ka[-1] is None or kb[-1] is None:     # a record from before numpy_simd: the rest decides
        ka, kb = ka[:-1], kb[:-1]
    return ka == kb
