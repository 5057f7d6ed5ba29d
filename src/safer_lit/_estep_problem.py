r"""The E-step's dual, Eq. (6), in normalised units, evaluated in one pass (private).

:class:`Problem` holds the data of one E-step and evaluates

$$g(\eta, \lambda) = \lambda\kappa + \eta\delta + \eta\,\mathbb{E}_s \log
\mathbb{E}_{\pi_{\theta_i}} \exp\big((Q_r - \lambda Q_c)/\eta\big), \qquad (6)$$

its gradient, the constraint slacks $(\delta - \mathrm{KL}(q\|\pi),\ \kappa -
\mathbb{E}_q Q_c)$, its Hessian $H = \eta^{-1}\,\mathbb{E}_s \mathrm{Cov}_q[(Q_r -
\lambda Q_c)/\eta,\; Q_c]$ and the weights $q$ of Eq. (5), all in one pass over the
N x K particles. :mod:`safer_lit.estep` states the E-step with it, and
:mod:`safer_lit._estep_newton` solves it.

Normalised form
---------------
$Q_r$ and $Q_c$ are centred per state on their prior mean and divided by one global
scale each, $\sigma_r$ and $\sigma_c$ (the root of the mean per-state prior
variance). Centring changes $g$ by a constant and $\kappa$ by the mean prior cost;
scaling maps $(\eta, \lambda)$ to $(\eta/\sigma_r, \lambda\sigma_c/\sigma_r)$ and $g$
to $g/\sigma_r$. All of it is exact, results are returned in the caller's units, and
the solver is scale-invariant: Q from 1e-3 to 1e4 take the same iterations. Centred,
$f = Q_r - \lambda Q_c$ has $E_\pi f = 0$ for every $\lambda$, so by Jensen $E_\pi
e^{f/\eta} \ge 1$: the log-mean-exp cannot underflow, and it needs the per-state max
shift of log-sum-exp only when a global bound says $f/\eta$ could overflow (small
eta, large lambda). Tolerances are in these normalised units ("cost units" =
$\sigma_c$).

One pass
--------
An evaluation is one pass of ``exp`` over the N x K particles plus a few BLAS
reductions over the contiguous K axis (``@``, ``np.vecdot``); the Hessian's sums are
only formed when asked for (:meth:`Problem.add_hessian`). The evaluation is bound by
memory traffic, so it makes few passes over few arrays: ``(Q_r - lam Q_c)/eta`` is
one BLAS product with the stacked ``[R; C]``, the per-state sums of ``q c`` and ``q
u`` one ``vecdot`` with the stacked ``[C; U]``, the Hessian reuses the weights'
buffer, the centring is a BLAS rank-1 update (numpy's row broadcast is slow for
short rows), and the finiteness check of the inputs rides on the row means the
centring needs anyway. Five (N, K) arrays (R, C, U, C2, W), cached per thread and
shape (training calls with one shape every step, and fresh 256 kB buffers cost page
faults). float64 numpy on one thread.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np

_ZERO_VAR = 64 * np.finfo(float).eps  # relative size below which a spread is 0


# ---------------------------------------------------------------------------
# The normalised problem and its one-pass evaluation
# ---------------------------------------------------------------------------

@dataclass
class Eval:
    g: float
    g_eta: float   # delta - KL
    g_lam: float   # kappa - E_q c
    h_ee: float
    h_el: float
    h_ll: float
    kl: float
    cost: float


def _largest_finite(name: str, row_means: np.ndarray) -> float:
    """max |row_means|, raising unless the prior means of the rows of ``name`` are finite.

    A row mean with prior weights summing to 1 is NaN or +-inf exactly when its
    row holds a NaN or an inf (a zero weight gives 0 * inf = NaN), and a mean of
    finite numbers cannot overflow; ``max`` propagates NaN.
    """
    top = float(np.abs(row_means).max())
    if not math.isfinite(top):
        raise ValueError(f"{name} must be finite; it holds NaN or inf")
    return top



_LOCAL = threading.local()


def _new_buffers(n: int, k: int) -> list[np.ndarray]:
    """Work arrays: a (3, n, k) stack holding R, C and U (so that [R; C] and [C; U]
    are each one contiguous block for BLAS), then C2 and W of shape (n, k)."""
    return [np.empty((3, n, k)), np.empty((n, k)), np.empty((n, k))]


def _buffers(n: int, k: int) -> list[np.ndarray]:
    """:func:`_new_buffers`, cached per thread for the last two shapes."""
    cache = getattr(_LOCAL, "cache", None)
    if cache is None:
        cache = _LOCAL.cache = {}
    bufs = cache.pop((n, k), None)
    if bufs is None:
        bufs = _new_buffers(n, k)
    cache[(n, k)] = bufs               # most recent last
    while len(cache) > 2:
        cache.pop(next(iter(cache)))
    return bufs


EXP_SAFE = 700.0   # exp(700) ~ 1e304: below it K such terms cannot overflow

_DGER: list[Callable[..., np.ndarray]] = []


def _centre_rows(out: np.ndarray, x: np.ndarray, m: np.ndarray, ones: np.ndarray,
                 scale: float = 1.0) -> None:
    """``out = scale * (x - m[:, None])`` for (N, K) arrays: a scaled copy plus one
    BLAS rank-1 update.

    numpy's broadcast over short rows (K = 32) runs at half the speed of a plain
    pass; BLAS ``dger`` on the transposed (Fortran-ordered) view does the same
    subtraction in place.
    """
    if not _DGER:
        from scipy.linalg.blas import dger
        _DGER.append(dger)
    if scale == 1.0:
        np.copyto(out, x)
    else:
        np.multiply(x, scale, out=out)
    a = out.T
    res = _DGER[0](-scale, ones, m, a=a, overwrite_a=1)
    if res is not a:                            # (f2py copied; not expected)
        np.copyto(out, res.T)


class Problem:
    """Eq. (6) in normalised units, (N, K) arrays with work buffers.

    Per state, Q_r and Q_c are centred on their prior mean and divided by a
    global scale (the normalised form above). Centred, f = Q_r - lam Q_c has E_pi[f] = 0, so
    by Jensen S0 = E_pi exp(f / eta) >= 1: the log-mean-exp can never
    underflow, and needs no per-state max shift unless f / eta could overflow,
    which a global bound rules out cheaply (then the usual max shift is used).
    Sums over the K actions of a state are BLAS matrix-vector products and
    ``np.vecdot``, fast on the contiguous last axis. ``R``, ``C`` and the
    exponent ``U`` are the three slices of one (3, N, K) buffer (one pass, above).
    """

    def __init__(self, r: np.ndarray, c: np.ndarray, kappa: float, delta: float,
                 w: np.ndarray | None, *, workspace: bool = False):
        n, k = r.shape
        self.n, self.k = n, k
        self.delta = delta
        # Five (N, K) arrays; a thread-local cache reuses them across calls of the
        # same shape (training calls the E-step with one shape every step), which
        # avoids page-faulting fresh memory each call. Only a short-lived problem
        # inside one public call may use it (a second one of the same shape would
        # overwrite the first); results handed to callers are always fresh arrays.
        RCU, C2, W = _buffers(n, k) if workspace else _new_buffers(n, k)
        R, C, U = RCU[0], RCU[1], RCU[2]
        RC = RCU[:2]
        self.ones = np.ones(k)
        self.uniform = w is None
        if self.uniform:
            self.P = None
            self.logP = None
            avg = np.full(k, 1.0 / k)
            mr, mc = r @ avg, c @ avg                      # prior means per state
        else:
            self.P = np.ascontiguousarray(w)
            with np.errstate(divide="ignore"):
                self.logP = np.log(self.P)
            mr, mc = np.vecdot(self.P, r), np.vecdot(self.P, c)
        top_r = _largest_finite("q_r", mr)
        top_c = _largest_finite("q_c", mc)
        moments = self._raw_moments(r, c, mr, mc) if self.uniform else None
        if moments is not None:
            # Spread well above the offsets: scale and centre in one go.
            var_r, var_c, cov_rc = moments
            self.flat_r = self.flat_c = False
            self.scale_r, self.scale_c = math.sqrt(var_r), math.sqrt(var_c)
            _centre_rows(R, r, mr, self.ones, 1.0 / self.scale_r)
            _centre_rows(C, c, mc, self.ones, 1.0 / self.scale_c)
        else:
            _centre_rows(R, r, mr, self.ones)
            _centre_rows(C, c, mc, self.ones)
            var_r, var_c, cov_rc = self._prior_moments(R, C, W)
            # A spread below the rounding of the centring (eps * |offset|) is no
            # spread: duplicate actions, K = 1.
            tiny_r = (_ZERO_VAR * top_r) ** 2
            tiny_c = (_ZERO_VAR * top_c) ** 2
            self.flat_r = var_r <= tiny_r
            self.flat_c = var_c <= tiny_c
            if self.flat_r:
                R.fill(0.0)
            if self.flat_c:
                C.fill(0.0)
            self.scale_c = math.sqrt(var_c) if not self.flat_c else 1.0
            self.scale_r = (math.sqrt(var_r) if not self.flat_r
                            else (self.scale_c if not self.flat_c else 1.0))
            np.multiply(RC, np.array([1.0 / self.scale_r, 1.0 / self.scale_c])[:, None, None],
                        out=RC)
        np.square(C, out=C2)
        self.R, self.C, self.C2, self.U, self.W = R, C, C2, U, W
        self.RC_flat, self.U_flat = RC.reshape(2, n * k), U.reshape(n * k)
        self.CU = RCU[1:]                  # [C; U]: both per-state sums in one call
        # For the overflow bound f / eta <= (max R + lam max(-C)) / eta. With a
        # uniform prior sum R^2 = N K var(R), which bounds max |R| without a
        # pass; the exact max and min are found only if that bound is too weak.
        self._exact_top = not self.uniform
        if self.uniform:
            v_r = 0.0 if self.flat_r else var_r / self.scale_r ** 2
            v_c = 0.0 if self.flat_c else var_c / self.scale_c ** 2
            self.r_top = 1.01 * math.sqrt(n * k * v_r)
            self.c_neg = 1.01 * math.sqrt(n * k * v_c)
        else:
            self.r_top = float(R.max())
            self.c_neg = float(-C.min())
        # Q_r = scale_r R + offset_r + (a per-state constant averaging to 0); same for Q_c
        self.offset_r = float(mr.sum()) / n
        self.offset_c = float(mc.sum()) / n
        self.prior_reward = 0.0            # E_s E_pi[R]: centred
        self.prior_cost = 0.0              # E_s E_pi[C]
        self.var_r = 0.0 if self.flat_r else var_r / self.scale_r ** 2
        self.var_c = 0.0 if self.flat_c else 1.0
        self.cov_rc = (0.0 if (self.flat_r or self.flat_c)
                       else cov_rc / (self.scale_r * self.scale_c))
        self.kappa = ((kappa - self.offset_c) / self.scale_c) if math.isfinite(kappa) else math.inf
        self.log_k = math.log(k)
        self.S0 = np.ones(n)
        self._moments = None
        self._w_stale = False      # add_hessian reuses W; weights() then recomputes it

    def _raw_moments(self, r, c, mr, mc) -> tuple[float, float, float] | None:
        """Prior moments of :meth:`_prior_moments` from the raw (uncentred) Q,
        uniform prior: E[x y] - E_s[m_x m_y]. None when the offsets dwarf the
        spread (a variance under 1e-6 of the mean square would lose digits),
        then the data are centred first."""
        m, n = r.size, self.n
        rr, cc = float(np.vdot(r, r)) / m, float(np.vdot(c, c)) / m
        var_r = rr - float(mr @ mr) / n
        var_c = cc - float(mc @ mc) / n
        if not (var_r > 1e-6 * rr and var_c > 1e-6 * cc):
            return None
        return var_r, var_c, float(np.vdot(r, c)) / m - float(mr @ mc) / n

    def _prior_moments(self, R, C, T):
        """Mean over states of Var_pi(Q_r), Var_pi(Q_c), Cov_pi(Q_r, Q_c) (centred R, C)."""
        if self.uniform:
            m = R.size
            return (float(np.vdot(R, R)) / m, float(np.vdot(C, C)) / m,
                    float(np.vdot(R, C)) / m)
        n, P = self.n, self.P
        np.multiply(P, R, out=T)
        rr, rc = float(np.vdot(T, R)) / n, float(np.vdot(T, C)) / n
        np.multiply(P, C, out=T)
        return rr, float(np.vdot(T, C)) / n, rc

    # -- units ---------------------------------------------------------------
    def to_norm(self, eta: float, lam: float) -> tuple[float, float]:
        return eta / self.scale_r, lam * self.scale_c / self.scale_r

    def from_norm(self, eta: float, lam: float) -> tuple[float, float]:
        return eta * self.scale_r, lam * self.scale_r / self.scale_c

    def value_from_norm(self, g: float) -> float:
        return self.scale_r * g + self.offset_r

    def cost_from_norm(self, cost: float) -> float:
        return self.scale_c * cost + self.offset_c

    # -- one pass --------------------------------------------------------------
    def evaluate(self, eta: float, lam: float, R: np.ndarray | None = None,
                 hessian: bool = True) -> Eval:
        """g, gradient (and Hessian) at (eta > 0, lam >= 0); leaves q's numerator in ``W``.

        With u = (Q_r - lam Q_c)/eta - m (m a per-state shift, 0 unless
        overflow threatens) and S0 = sum_a pi exp(u), the per-state
        log E_pi exp(f/eta) is m + log S0, the KL is E_q[u] - log S0, and
        q = pi exp(u) / S0 (for uniform pi the 1/K is carried as log K).
        ``R`` replaces the normalised Q_r (the least-cost problem passes -C).
        """
        C, U, W, n = self.C, self.U, self.W, self.n
        inv_eta = 1.0 / eta
        if R is None:
            R, r_top = self.R, self.r_top
            if lam != 0.0:                               # f / eta = [1/eta, -lam/eta] @ [R; C]
                np.matmul(np.array([inv_eta, -lam * inv_eta]), self.RC_flat, out=self.U_flat)
            else:
                np.multiply(R, inv_eta, out=U)
        else:
            r_top = float(R.max())
            np.multiply(R, inv_eta, out=U)
            if lam != 0.0:
                np.multiply(C, lam * inv_eta, out=W)
                np.subtract(U, W, out=U)                 # f / eta
        Z = U if self.uniform else np.add(U, self.logP, out=W)   # log pi + f/eta
        m_sum = 0.0
        if (r_top + lam * self.c_neg) * inv_eta >= EXP_SAFE and not self._exact_top:
            self.r_top, self.c_neg, self._exact_top = float(self.R.max()), float(-C.min()), True
            if R is self.R:
                r_top = self.r_top
        if (r_top + lam * self.c_neg) * inv_eta < EXP_SAFE:
            np.exp(Z, out=W)
        else:                                            # log-sum-exp with a max shift
            m = Z.max(axis=1)
            np.subtract(U, m[:, None], out=U)
            if Z is not U:
                np.subtract(Z, m[:, None], out=Z)
            np.exp(Z, out=W)
            m_sum = float(m.sum())
        S0 = W @ self.ones
        inv = 1.0 / S0
        self.S0 = S0
        S = np.vecdot(W, self.CU)                        # per state: S0 E_q[c], S0 E_q[u]
        sum_c, sum_u = (S @ inv).tolist()                # sums over states of E_q[c], E_q[u]
        log_s0 = float(np.log(S0).sum())
        kl = (sum_u - log_s0) / n
        lse = (m_sum + log_s0) / n                       # E_s log E_pi exp(f / eta)
        if self.uniform:
            kl += self.log_k
            lse -= self.log_k
        cost = sum_c / n
        g = eta * (self.delta + lse)
        if lam != 0.0:
            g += lam * self.kappa
        self._moments = (eta, inv, S)
        self._w_stale = False
        ev = Eval(g=g, g_eta=self.delta - kl, g_lam=self.kappa - cost,
                   h_ee=math.nan, h_el=math.nan, h_ll=math.nan, kl=kl, cost=cost)
        if hessian:
            self.add_hessian(ev)
        return ev

    def add_hessian(self, ev: Eval) -> Eval:
        """Fill in the Hessian of the *last* evaluation (its buffers are still in place).

        H = eta^-1 E_s Cov_q[(u, c)] with u = f/eta (any per-state shift), from
        the weighted sums of u^2, u c and c^2 per state. The product W u is
        formed in place of W (no further work array); :meth:`weights` recomputes
        W from ``U`` if it is asked for afterwards (the solvers never do: a
        Hessian is formed only to take a step, and the step evaluates anew).
        """
        eta, inv, S = self._moments
        W, n = self.W, self.n
        E = S * inv                                      # per state E_q[c], E_q[u]
        (cc, cu), (_, uu) = (E @ E.T).tolist()           # sums over states of their products
        with np.errstate(over="ignore", invalid="ignore"):
            var_c = float(np.vecdot(W, self.C2) @ inv) - cc
            np.multiply(W, self.U, out=W)
            self._w_stale = True
            sum_uc, sum_uu = (np.vecdot(W, self.CU) @ inv).tolist()
        if not (math.isfinite(var_c) and math.isfinite(sum_uc) and math.isfinite(sum_uu)):
            # Unshifted exp(u) may reach exp(700) ~ 1e304 (EXP_SAFE), and times u^2 that
            # overflows. The same sums from q = exp(u) / S0 (entries <= 1) cannot.
            q = np.exp(self.U if self.uniform else np.add(self.U, self.logP)) * inv[:, None]
            var_c = float(np.vecdot(q, self.C2).sum()) - cc
            sum_uc, sum_uu = np.vecdot(q * self.U, self.CU).sum(axis=1).tolist()
        var_u = sum_uu - uu
        cov_uc = sum_uc - cu
        ev.h_ee = max(var_u, 0.0) / (n * eta)
        ev.h_el = cov_uc / (n * eta)
        ev.h_ll = max(var_c, 0.0) / (n * eta)
        return ev

    def weights(self) -> np.ndarray:
        """q of the last :meth:`evaluate`, a fresh (N, K) array."""
        if self._w_stale:                   # W was reused by add_hessian: exp(u) again
            np.exp(self.U if self.uniform else np.add(self.U, self.logP, out=self.W), out=self.W)
            self._w_stale = False
        return np.einsum("sa,s->sa", self.W, 1.0 / self.S0)

    def max_kl(self) -> float:
        """Largest mean KL(q || pi) any q can have: E_s max_a log(1 / pi(a|s))."""
        if self.uniform:
            return self.log_k
        return float(np.where(self.P > 0, -self.logP, -np.inf).max(axis=1).mean())

    def kl_and_cost(self, q: np.ndarray) -> tuple[float, float]:
        """Mean KL(q || pi) and mean E_q[C] (normalised) of weights q, shape (N, K), directly."""
        p = (1.0 / self.k) if self.uniform else self.P
        with np.errstate(divide="ignore", invalid="ignore"):
            terms = np.where(q > 0, q * np.log(q / p), 0.0)
        return float(terms.sum()) / self.n, float(np.vdot(q, self.C)) / self.n

    def limit(self, lam: float) -> tuple[float, float, float, np.ndarray]:
        """eta = 0 limit at lam: (g, KL, cost, q) in normalised units.

        g(0, lam) = lam kappa + E_s max_a (r - lam c); q puts the prior's mass
        on the maximisers (ties within 1e-12 of the spread count as ties).
        """
        f = self.R - lam * self.C
        if not self.uniform:
            f = np.where(self.P > 0, f, -np.inf)
        m = f.max(axis=1)
        tol = 1e-12 * (1.0 + np.abs(m))
        top = f >= (m - tol)[:, None]
        mass = top if self.uniform else top * self.P
        total = mass.sum(axis=1)
        q = mass / total[:, None]
        prior_mass = total / self.k if self.uniform else total
        kl = float(-np.log(prior_mass).mean())
        cost = float((q * self.C).sum(axis=1).mean())
        g = lam * self.kappa + float(m.mean()) if lam > 0 else float(m.mean())
        return g, kl, cost, q
