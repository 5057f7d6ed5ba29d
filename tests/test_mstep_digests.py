"""safer_lit.mstep: the M-step's numbers, bit for bit, under each form of Eq. (62) and each
``loss_impl``.

``tests/test_mstep.py`` checks the M-step against hand-written references *to rounding*.
This file pins the exact bits: a refactor of the loss assembly (Eqs. 62-66) must keep the
floating-point order of every sum, and ``benchmarks/bitwise.py`` trains only the default
``loss_impl="terms"`` and the presets' forms of Eq. (8). Here each case runs three M-steps of
six iterations (Adam, multipliers moving) and hashes the actor's parameters, the multipliers,
every diagnostic of :meth:`MStep.update` and :meth:`MStep.terms` before the first update.

How ``DIGESTS`` was made: on commit cfa97fe (before the two loss assemblies of
``MStep._loss`` and ``MStep._fused_iterations`` were folded into ``_assemble``), on this
project's development machine (x86-64, torch as pinned in ``environment.lock``), with

    PYTHONPATH=src python -c "import sys; sys.path.insert(0, 'tests'); \\
        import test_mstep_digests as t; print(t.all_digests())"

The digests are exact, so another CPU or BLAS build may round differently and fail here
while the code is right: regenerate them there from cfa97fe's ``src/`` with the command above.
"""

import hashlib

import pytest
import torch

from safer_lit import machine
from safer_lit.mstep import MStep, MStepConfig
from safer_lit.networks import GaussianActor, make_target

PINNED_ON = {"cpu_capability": "AVX2", "torch_blas": "mkl 2024.2-Product", "torch": "2.13.0+cpu"}
"""The kernels the digests were taken with (:func:`safer_lit.machine.machine_info`); on
other kernels the bits may differ while the code is right, so the digest tests skip there."""
_HERE = {k: machine.machine_info()[k] for k in PINNED_ON}
pytestmark = pytest.mark.skipif(
    _HERE != PINNED_ON, reason=f"digests pinned on kernels {PINNED_ON}; this machine has {_HERE} "
                               "(regenerate them here from cfa97fe's src/, see the docstring)")

torch.set_num_threads(1)
N, K, D_S, D_A = 32, 8, 3, 2

CASES = {
    "cvpo-decoupled": MStepConfig.cvpo(),
    "cvpo-full": MStepConfig.cvpo(vanilla_kl="full"),
    "cvpo-clipped": MStepConfig.cvpo(max_grad_norm=0.05),
    "safer": MStepConfig.safer(beta_tilde_schedule="dual"),
    "safer-full-vanilla": MStepConfig.safer(vanilla_kl="full", beta_tilde_schedule="dual"),
    "safer-decoupled": MStepConfig.safer(adversarial_kl_form="decoupled",
                                         adversarial_mle_form="decoupled",
                                         beta_tilde_schedule="dual"),
    "safer-separate": MStepConfig.safer(adversarial_kl_form="separate", adversarial_mle_form="mean",
                                        beta_tilde_schedule="dual"),
    "safer-separate-fixed": MStepConfig.safer(adversarial_kl_form="separate",
                                              beta_tilde_schedule="fixed"),
    "safer-fixed": MStepConfig.safer(beta_tilde_schedule="fixed"),
    "safer-step": MStepConfig.safer(beta_tilde_schedule="step", beta_tilde_every=2),
    "safer-stop-gradient": MStepConfig.safer(stop_gradient=True, beta_tilde_schedule="dual"),
    "without_vm": MStepConfig.ablation("without_vm", beta_tilde_schedule="dual"),
    "without_kl": MStepConfig.ablation("without_kl", beta_tilde_schedule="dual"),
    "without_mle": MStepConfig.ablation("without_mle", beta_tilde_schedule="dual"),
    "without_mle-separate": MStepConfig.ablation("without_mle", adversarial_kl_form="separate",
                                                 beta_tilde_schedule="dual"),
}
"""Every branch of the assembly: vanilla KL decoupled / full, adversarial KL full / decoupled /
separate, beta-tilde dual / scheduled, with and without the adversarial MLE and the vanilla
step, gradient clipping. Every field a case relies on is spelled out (``beta_tilde_schedule``
among them), so that a change of a default does not move a pinned case."""

IMPLS = ("terms", "fused")
DTYPES = {"float64": torch.float64, "float32": torch.float32}


def _problem(dtype):
    """An actor moved off its snapshot (every KL has a gradient) and an E-step batch whose q*
    favours a large first action: ``tests/test_mstep.py``'s ``problem`` with shift 0.05, copied
    so that the pinned bits do not move with that file."""
    torch.manual_seed(0)
    actor = GaussianActor(D_S, D_A, hidden_sizes=(32, 32)).to(dtype)
    old = make_target(actor)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
    states = torch.randn(N, D_S, dtype=dtype)
    actions = old.sample(states, K)
    weights = torch.softmax(3.0 * actions[..., 0], dim=-1)
    perturbed = states + 0.3 * torch.randn(N, D_S, dtype=dtype)
    return actor, old, states, actions, weights, perturbed


def digest(name: str, impl: str, dtype: str, adversarial: bool = True) -> str:
    """SHA-256 (first 16 hex digits) of case ``name``'s M-steps under ``loss_impl=impl``."""
    cfg = MStepConfig(**{**CASES[name].to_dict(), "iterations": 6, "loss_impl": impl})
    actor, old, states, actions, weights, perturbed = _problem(DTYPES[dtype])
    nu = perturbed if cfg.robust and adversarial else None
    m = MStep(cfg)
    m.schedule_beta_tilde(3)   # beta_tilde > 0 from the start under "fixed" / "step"
    h = hashlib.sha256()

    def add(out: dict[str, float]) -> None:
        h.update(repr(sorted((k, float(v).hex()) for k, v in out.items())).encode())

    add(m.terms(actor, old, states, actions, weights, nu, adversarial=adversarial))
    opt = torch.optim.Adam(actor.parameters(), lr=2e-3)
    for _ in range(3):
        add(m.update(actor, old, opt, states, actions, weights, nu, adversarial=adversarial))
    for p in actor.parameters():
        h.update(p.detach().numpy().tobytes())
    for key, value in m.state_dict().items():
        h.update(key.encode() + value.numpy().tobytes())
    return h.hexdigest()[:16]


def _keys():
    for name, cfg in CASES.items():
        for impl in IMPLS:
            if impl == "fused" and cfg.stop_gradient:
                continue   # rejected by MStepConfig
            for dtype in DTYPES:
                yield name, impl, dtype, True
                if cfg.robust and name == "safer":   # the update before the attack starts
                    yield name, impl, dtype, False


def all_digests() -> dict[str, str]:
    """``{"name/impl/dtype[/vanilla]": digest}`` of every case, the form of ``DIGESTS``."""
    return {"/".join([n, i, d] + ([] if a else ["vanilla"])): digest(n, i, d, a)
            for n, i, d, a in _keys()}


DIGESTS: dict[str, str] = {
    "cvpo-decoupled/terms/float64": "d3b821af88df2ec0",
    "cvpo-decoupled/terms/float32": "f3467d2268d01be4",
    "cvpo-decoupled/fused/float64": "1842de0ff8df2a66",
    "cvpo-decoupled/fused/float32": "fa9fc0bdaf1db545",
    "cvpo-full/terms/float64": "ef601a9f68d52f66",
    "cvpo-full/terms/float32": "5fb6e0be3c44ae5f",
    "cvpo-full/fused/float64": "e482fdb4815e1302",
    "cvpo-full/fused/float32": "e58bb2de2e91de99",
    "cvpo-clipped/terms/float64": "f7461ea6fa9e871f",
    "cvpo-clipped/terms/float32": "7e938b6a29e4e0ce",
    "cvpo-clipped/fused/float64": "1071504e28f2373b",
    "cvpo-clipped/fused/float32": "196b44df4e6d2e8b",
    "safer/terms/float64": "c4430f8d82982061",
    "safer/terms/float64/vanilla": "d3b821af88df2ec0",
    "safer/terms/float32": "b0a10c25e10a99af",
    "safer/terms/float32/vanilla": "f3467d2268d01be4",
    "safer/fused/float64": "e8ed9a01496864eb",
    "safer/fused/float64/vanilla": "1842de0ff8df2a66",
    "safer/fused/float32": "0011d28d30043eb5",
    "safer/fused/float32/vanilla": "fa9fc0bdaf1db545",
    "safer-full-vanilla/terms/float64": "2b8d1967e0d8382a",
    "safer-full-vanilla/terms/float32": "47e1f81bba410579",
    "safer-full-vanilla/fused/float64": "854c6a64e9fdd105",
    "safer-full-vanilla/fused/float32": "2f944440d6e86a9c",
    "safer-decoupled/terms/float64": "62bcf3fd8f8ff5d8",
    "safer-decoupled/terms/float32": "4247a5112967b6f3",
    "safer-decoupled/fused/float64": "09aeb3a878f0d4e9",
    "safer-decoupled/fused/float32": "64188568d280f836",
    "safer-separate/terms/float64": "4e1567a6bd771385",
    "safer-separate/terms/float32": "5532260d1d526072",
    "safer-separate/fused/float64": "c0c1e46fa26f26bc",
    "safer-separate/fused/float32": "e8549f235c3fd073",
    "safer-separate-fixed/terms/float64": "c71d4543c7df1f61",
    "safer-separate-fixed/terms/float32": "3c53bfa7d6e7b0fc",
    "safer-separate-fixed/fused/float64": "0a65089916bc4125",
    "safer-separate-fixed/fused/float32": "ff142fca4ffc2504",
    "safer-fixed/terms/float64": "9b3e1d34f2799552",
    "safer-fixed/terms/float32": "d40e7c3c906e19e3",
    "safer-fixed/fused/float64": "000b0dde0e51acf6",
    "safer-fixed/fused/float32": "1d91156e88ffbb42",
    "safer-step/terms/float64": "fc5b418014ef245e",
    "safer-step/terms/float32": "d7be2ad126454545",
    "safer-step/fused/float64": "4f3c5c717e846f70",
    "safer-step/fused/float32": "88a37200639e25df",
    "safer-stop-gradient/terms/float64": "f319ba7c468311dd",
    "safer-stop-gradient/terms/float32": "fdd6c0bd68b31931",
    "without_vm/terms/float64": "053698e531abb7f6",
    "without_vm/terms/float32": "ec1d143ea89ca3aa",
    "without_vm/fused/float64": "2c54ed19587bf1f6",
    "without_vm/fused/float32": "b646fd3adc3cb40d",
    "without_kl/terms/float64": "547991c0aec87a00",
    "without_kl/terms/float32": "d594e759c85ff049",
    "without_kl/fused/float64": "c42330402bfedb80",
    "without_kl/fused/float32": "fc82d297d0ae4d7a",
    "without_mle/terms/float64": "4151ce204c8a143f",
    "without_mle/terms/float32": "39fc6b7bfcf08854",
    "without_mle/fused/float64": "eaa2bc1dd799f671",
    "without_mle/fused/float32": "b04a71a269d96fa9",
    "without_mle-separate/terms/float64": "a69266f8fa557f0c",
    "without_mle-separate/terms/float32": "9052359734cb4208",
    "without_mle-separate/fused/float64": "453e3f55d53fec88",
    "without_mle-separate/fused/float32": "25b0278289aa4463",
}
"""Made from commit cfa97fe's ``src/`` (the module docstring says how)."""


@pytest.mark.parametrize("key", list(DIGESTS))
def test_m_step_numbers_are_the_pinned_bits(key):
    """The M-step's parameters, multipliers and diagnostics are those of the pre-fold code."""
    name, impl, dtype, *vanilla = key.split("/")
    assert digest(name, impl, dtype, adversarial=not vanilla) == DIGESTS[key]


def test_every_case_is_pinned():
    assert set(DIGESTS) == {"/".join([n, i, d] + ([] if a else ["vanilla"]))
                            for n, i, d, a in _keys()}
