"""Online residual model: independent SE-ARD Gaussian processes on one shared training set.

The residual h(z) = o_{k+1} - m(o_k, u_k) (DESIGN.md §2) has one zero-mean GP per output i, each
with its own kernel of eq. (17), phi_i(a, b) = sf2_i exp(-1/2 (a - b)^T Lambda_i (a - b)) with
Lambda_i = diag(ell_i)^-2, and Gaussian likelihood noise of variance sn2_i (DESIGN.md erratum 8).
All outputs share the training inputs Z, so K_i = Phi_i(Z, Z) + sn2_i I differs only by its
hyperparameters.

What is stored per output is the inverse Cholesky factor W_i = L_i^-1 (K_i = L_i L_i^T, so
K_i^-1 = W_i^T W_i, W_i lower triangular) and alpha_i = K_i^-1 y_i. Why W and not L or K^-1:

* prediction needs no triangular solve: v = W k gives the variance sf2 - |v|^2 (eq. 22) as a sum
  of squares, and beta = W^T v = K^-1 k (for the variance gradient) is accumulated in the same
  pass over W's rows, so ``posterior_into`` reads each stored number once, and takes the
  gradients from k and beta while they are in cache. Threads can share the outputs of one test
  input (``claim_outputs``), each output computed by one of them, as the forward pass of `dmpc` does;
* adding a point borders W (one new row, O(N^2)); removing point j compresses column j of W into
  one row by Givens rotations and drops that row (O(N^2)). Both are exact in exact arithmetic,
  and the rotations are orthogonal, so unlike partitioned-inverse updates of K^-1 the downdate
  does not amplify rounding; each hyperparameter fit refactorises from scratch anyway.

Budget rule (``keep``): the new point is appended first, then, if the set exceeds ``budget``,
``'informative'`` evicts the point the others explain best, i.e. the largest
sum_i sn2_i [K_i^-1]_jj = sum_i sn2_i / (leave-one-out predictive variance of y_ij), which lies in
(0, 1] per output and is 1 for a point whose value the rest of the set already pins down;
``'recent'`` evicts the oldest point (a sliding window).
"""
from __future__ import annotations

import math
import os
import zipfile
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
from scipy.linalg import lapack, solve_triangular
from scipy.optimize import minimize

from .checks import is_integer, is_real
from .kernels import fetch_add, njit, store_release, wait_for

KEEP_RULES = ('informative', 'recent')
#: Most training points a model holds: its factors are p (N + 1)^2 floats (5 outputs at 2000: 160 MB),
#: and each point adds O(N^2) to a control step.
MAX_BUDGET = 2000
NOISE_VAR_BOUNDS = (1e-8, 1.0)   # default box of the likelihood noise variance sn2
_LOG_2PI = math.log(2.0 * math.pi)
_ZIP_MAGIC = (b'PK\x03\x04', b'PK\x05\x06')   # how np.load tells an .npz (a zip, or an empty one)
# fastmath without 'reassoc' for every kernel that stores. With it LLVM vectorises loops that write
# behind runtime alias checks, and which version runs depends on where the arrays lie: a lock-step
# run and its replay in another process parted (measured twice, once in a fresh clone's CI at max
# |dw| 0.4). Pure reductions (`_dot`, `_block_dot`: they read and return, never store) carry
# 'reassoc' so that their sums vectorise; their order then depends only on the trip count.
FASTMATH = {'nnan', 'ninf', 'nsz', 'arcp', 'contract', 'afn'}
_REDUCTION = FASTMATH | {'reassoc'}


@njit(cache=True, fastmath=_REDUCTION)
def _dot(x: np.ndarray, y: np.ndarray, length: int) -> float:
    """sum_c x[c] y[c] over the first `length` entries."""
    s = 0.0
    for c in range(length):
        s += x[c] * y[c]
    return s


@njit(cache=True, fastmath=_REDUCTION)
def _block_dot(w0: np.ndarray, w1: np.ndarray, w2: np.ndarray, w3: np.ndarray, k: np.ndarray,
               length: int) -> tuple[float, float, float, float]:
    """Four rows' dot products with k over the first `length` entries, k read once."""
    s0 = s1 = s2 = s3 = 0.0
    for c in range(length):
        kc = k[c]
        s0 += w0[c] * kc
        s1 += w1[c] * kc
        s2 += w2[c] * kc
        s3 += w3[c] * kc
    return s0, s1, s2, s3


# exp(x) = 2^n exp(r), x = n ln2 + r, |r| <= ln2/2 (Cody and Waite's reduction; ln2 split as in fdlibm,
# so that n ln2_hi is exact). exp(r) by its Taylor series to r^13: the remainder is below 5e-18.
_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_ROUND = 6755399441055744.0   # 1.5 * 2^52: x + _ROUND rounds x to an integer n, held in the low mantissa bits
_EXP_FLOOR = -708.0           # below it 2^n leaves the normal range; exp(-708) = 3e-308, zero for a kernel value
_TAYLOR = tuple(1.0 / math.factorial(j) for j in range(14))   # 1/j!, j = 0..13


@njit(cache=True)
def _scaled_exp(x: np.ndarray, n: int, scale: float, shifted: np.ndarray, out: np.ndarray) -> None:
    """out[:n] = scale exp(x[:n]) for x <= 0, within 2 ulp of math.exp (NaN stays NaN).

    math.exp is a libm call per element (numba has no SVML here); these loops vectorise: 1.6
    against 5 ns per value, ~3.4 us of each posterior's 5 x 200 kernel values. No fastmath:
    contraction into FMAs may differ between a loop's vector body and its remainder, and these
    bits feed a chaotic loop. `shifted` (n,) is scratch.
    """
    c = _TAYLOR
    for j in range(n):
        xj = x[j] if not x[j] < _EXP_FLOOR else _EXP_FLOOR
        t = xj * _LOG2E + _ROUND
        shifted[j] = t
        nf = t - _ROUND
        r = (xj - nf * _LN2_HI) - nf * _LN2_LO
        r2 = r * r
        r4 = r2 * r2
        # Estrin's scheme: four levels deep instead of Horner's thirteen (1.6 against 2.5 ns per value)
        s0 = (c[0] + c[1] * r) + (c[2] + c[3] * r) * r2
        s1 = (c[4] + c[5] * r) + (c[6] + c[7] * r) * r2
        s2 = (c[8] + c[9] * r) + (c[10] + c[11] * r) * r2
        s3 = c[12] + c[13] * r
        out[j] = scale * ((s0 + s1 * r4) + (s2 + s3 * r4) * (r4 * r4))
    bits = shifted.view(np.int64)
    for j in range(n):
        bits[j] = (bits[j] + 1023) << 52    # 2^n: the low bits of t hold n, exponent bias 1023
    for j in range(n):
        out[j] *= shifted[j]


@njit(cache=True, fastmath=FASTMATH)
def _inverse_factor_pass(W: np.ndarray, k: np.ndarray, n: int, beta: np.ndarray,
                         with_beta: bool) -> float:
    """|W k|^2 and, if ``with_beta``, beta = W^T W k = K^-1 k, in one pass over W's rows.

    Rows go in blocks of four, so the block's rows are still in L1 for the beta update.
    Relies on W being exactly zero above its diagonal.
    """
    norm_sq = 0.0
    beta[:n] = 0.0
    r = 0
    while r + 4 <= n:
        w0, w1, w2, w3 = W[r], W[r + 1], W[r + 2], W[r + 3]
        s0, s1, s2, s3 = _block_dot(w0, w1, w2, w3, k, r + 4)
        norm_sq += s0 * s0 + s1 * s1 + s2 * s2 + s3 * s3
        if with_beta:
            for c in range(r + 4):
                beta[c] += s0 * w0[c] + s1 * w1[c] + s2 * w2[c] + s3 * w3[c]
        r += 4
    for r in range(r, n):
        w = W[r]
        s = _dot(w, k, r + 1)
        norm_sq += s * s
        if with_beta:
            for c in range(r + 1):
                beta[c] += s * w[c]
    return norm_sq


@njit(cache=True, fastmath=FASTMATH)
def differences(z: np.ndarray, Z: np.ndarray, diff: np.ndarray) -> None:
    """diff[:, j] = z - Z[j], input-major (d, >= n), so that the loops over points vectorise."""
    n, d = Z.shape
    for j in range(n):
        for a in range(d):
            diff[a, j] = z[a] - Z[j, a]


@njit(cache=True, fastmath=FASTMATH)
def _output(i: int, Z: np.ndarray, W: np.ndarray, alpha: np.ndarray, inv_sq_lengthscales: np.ndarray,
            signal_var: np.ndarray, scratch: tuple, moments: tuple, order: int) -> None:
    """Posterior moments of output i at the test input whose differences are in scratch[2]."""
    n, d = Z.shape
    kernel, solved, diff, weighted = scratch
    mean, dmean, d2mean, var, dvar = moments
    lam = inv_sq_lengthscales[i]
    k = kernel[i]
    k[:n] = 0.0
    for a in range(d):
        for j in range(n):
            k[j] += lam[a] * diff[a, j] * diff[a, j]
    for j in range(n):
        k[j] *= -0.5
    beta = solved[i]
    _scaled_exp(k, n, signal_var[i], beta, k)   # eq. (17); beta is free until the variance
    mean[i] = _dot(k, alpha[i], n)   # eq. (21)
    # eq. (22): phi(z, z) - k^T K^-1 k with k^T K^-1 k = |W k|^2; below 0 by rounding only
    var[i] = max(signal_var[i] - _inverse_factor_pass(W[i], k, n, beta, order >= 1), 0.0)
    if order == 0:
        return
    # dk_j/dz_a = -k_j lam_a (z - z_j)_a; dvar = -2 (dk/dz)^T K^-1 k, with beta = K^-1 k
    for j in range(n):
        beta[j] *= k[j]
        k[j] *= alpha[i, j]          # from here k holds alpha_j k_j
    for a in range(d):
        dmean[i, a] = -lam[a] * _dot(k, diff[a], n)
        # the clipped variance is flat where it was clipped: its gradient there is 0
        dvar[i, a] = 2.0 * lam[a] * _dot(beta, diff[a], n) if var[i] > 0.0 else 0.0
    if order >= 2:
        # d2k_j/dz_a dz_b = k_j (lam_a diff_a lam_b diff_b - lam_a delta_ab)
        for a in range(d):            # weighted: alpha_j k_j diff_aj
            for j in range(n):
                weighted[a, j] = k[j] * diff[a, j]
        ak_sum = 0.0
        for j in range(n):
            ak_sum += k[j]
        for a in range(d):
            for b in range(a + 1):
                d2mean[i, a, b] = d2mean[i, b, a] = lam[a] * lam[b] * _dot(weighted[a], diff[b], n)
            d2mean[i, a, a] -= lam[a] * ak_sum


@njit(cache=True, nogil=True)
def claim_outputs(Z: np.ndarray, W: np.ndarray, alpha: np.ndarray, inv_sq_lengthscales: np.ndarray,
                  signal_var: np.ndarray, scratch: tuple, moments: tuple, order: int, claimed: np.ndarray,
                  done: np.ndarray, descending: bool, most: int) -> int:
    """Up to `most` outputs at the test input of `scratch` that no other thread has claimed, each
    claimed on its counter in `claimed` (p,) before it is computed; done[0] counts the outputs
    written. Returns how many this call computed.

    Threads that share a test input go through the outputs from opposite ends (`descending`), so each
    keeps reading the same outputs' W from its own cache, and computes each output once.
    """
    p = signal_var.shape[0]
    computed = 0
    for r in range(p):
        if computed == most:
            break
        i = p - 1 - r if descending else r
        if fetch_add(claimed[i:], 1) == 0:
            _output(i, Z, W, alpha, inv_sq_lengthscales, signal_var, scratch, moments, order)
            fetch_add(done, 1)
            computed += 1
    return computed


@njit(cache=True)
def scratch_buffers(n: int, d: int, p: int) -> tuple:
    """A thread's room for the kernel rows k_i, K_i^-1 k_i (p, n), the differences z - Z_j (d, n), and
    the mean's Hessian's weighted differences (d, n). Allocated before any output is claimed, so that
    a thread that has claimed one cannot fail before it is written: the others would wait for it."""
    return np.empty((p, n)), np.empty((p, n)), np.empty((d, n)), np.empty((d, n))


@njit(cache=True)
def moment_buffers(slots: int, d: int, p: int) -> tuple:
    """Room for the posterior moments at `slots` test inputs: mean (slots, p), dmean (slots, p, d),
    d2mean (slots, p, d, d), var (slots, p), dvar (slots, p, d)."""
    return (np.zeros((slots, p)), np.zeros((slots, p, d)), np.zeros((slots, p, d, d)), np.zeros((slots, p)),
            np.zeros((slots, p, d)))


@njit(cache=True)
def moment_slot(moments: tuple, t: int) -> tuple:
    """Test input t's slot of `moment_buffers`: its own if every input has one, else the one all share."""
    c = t % moments[0].shape[0]
    return moments[0][c], moments[1][c], moments[2][c], moments[3][c], moments[4][c]


@njit(cache=True)
def alone() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The `posterior_into` crew of a thread that computes every output itself."""
    return np.zeros(1, dtype=np.int64), np.zeros((0, 0)), np.zeros((0, 0), dtype=np.int64), np.zeros(0, dtype=np.int64)


def crew(stages: int, inputs: int, outputs: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The `posterior_into` crew of threads that share `stages` test inputs: (opened (1,), inputs
    (stages, d), claimed (stages, p), done (stages,))."""
    return (np.zeros(1, dtype=np.int64), np.zeros((stages, inputs)), np.zeros((stages, outputs), dtype=np.int64),
            np.zeros(stages, dtype=np.int64))


@njit(cache=True, fastmath=FASTMATH)
def posterior_into(z: np.ndarray, Z: np.ndarray, W: np.ndarray, alpha: np.ndarray,
                   inv_sq_lengthscales: np.ndarray, signal_var: np.ndarray, scratch: tuple, moments: tuple,
                   order: int, crew: tuple, stage: int) -> None:
    """`posterior` at one test input, into `moments`, with `scratch` for the kernel rows.

    Args:
        z: test input (d,).
        Z, W, alpha, inv_sq_lengthscales, signal_var: the tuple of ``ResidualGP.kernel_arrays()``.
        scratch: `scratch_buffers`. moments: one slot of `moment_buffers` (mean, dmean, d2mean,
            var, dvar); what is beyond ``order`` is not written.
        order: as in `posterior`.
        crew, stage: `alone()`, or a `crew` of threads that share the outputs: then z goes to
            inputs[stage] and stage + 1 to opened[0], this thread claims outputs from the first
            (`claim_outputs`) while the others claim from the last, and it returns when all are written.
    """
    p = signal_var.shape[0]
    differences(z, Z, scratch[2])
    opened, inputs, claimed, done = crew
    if inputs.shape[0] == 0:
        for i in range(p):
            _output(i, Z, W, alpha, inv_sq_lengthscales, signal_var, scratch, moments, order)
        return
    inputs[stage] = z
    store_release(opened, stage + 1)
    claim_outputs(Z, W, alpha, inv_sq_lengthscales, signal_var, scratch, moments, order, claimed[stage],
                  done[stage:], False, p)
    wait_for(done[stage:], p)


@njit(cache=True, fastmath=FASTMATH)
def posterior(z: np.ndarray, Z: np.ndarray, W: np.ndarray, alpha: np.ndarray,
              inv_sq_lengthscales: np.ndarray, signal_var: np.ndarray, order: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Posterior of every output at one test input, with derivatives w.r.t. the input.

    Args:
        z: test input (d,).
        Z, W, alpha, inv_sq_lengthscales, signal_var: the tuple of ``ResidualGP.kernel_arrays()``.
        order: 0 mean and variance; 1 also their gradients; 2 also the mean's Hessian.

    Returns:
        mean (p,), dmean (p, d), d2mean (p, d, d), var (p,), dvar (p, d); derivatives beyond
        ``order`` are zero. var is the latent variance (without sn2), clipped at 0.
    """
    n, d = Z.shape
    p = signal_var.shape[0]
    one = moment_slot(moment_buffers(1, d, p), 0)
    posterior_into(z, Z, W, alpha, inv_sq_lengthscales, signal_var, scratch_buffers(n, d, p), one, order, alone(), 0)
    return one


@njit(cache=True)
def _remove_from_inverse_factor(W: np.ndarray, n: int, j: int) -> None:
    """Turn W = L^-1 of an n-point K into that of K without point j, in place.

    K'^-1 = W_{:,-j}^T (I - w w^T / |w|^2) W_{:,-j} with w = W[:, j]; Givens rotations of rows j..n-1
    gather w into one carrier row, which is dropped. Row r, rotated against the carrier, becomes
    row r-1 of the result and stays lower triangular with a positive diagonal.
    """
    carrier = np.zeros(n)
    carrier[:j + 1] = W[j, :j + 1]
    for r in range(j + 1, n):
        a_w = carrier[j]
        b_w = W[r, j]
        h = math.hypot(a_w, b_w)
        cs = a_w / h
        sn = b_w / h
        for c in range(r + 1):
            a_c = carrier[c]
            b_c = W[r, c]
            carrier[c] = cs * a_c + sn * b_c
            out = cs * b_c - sn * a_c
            if c < j:
                W[r - 1, c] = out
            elif c > j:
                W[r - 1, c - 1] = out
    W[n - 1, :n] = 0.0


@njit(cache=True, fastmath=FASTMATH, nogil=True)
def _se_gram(Z: np.ndarray, inv_sq_lengthscales: np.ndarray, signal_var: float) -> np.ndarray:
    """Phi(Z, Z) of eq. (17) for one output, (n, n)."""
    n, d = Z.shape
    Phi = np.empty((n, n))
    for j in range(n):
        Phi[j, j] = signal_var
        for m in range(j):
            q = 0.0
            for a in range(d):
                q += inv_sq_lengthscales[a] * (Z[j, a] - Z[m, a]) ** 2
            Phi[j, m] = Phi[m, j] = signal_var * math.exp(-0.5 * q)
    return Phi


@njit(cache=True, fastmath=FASTMATH, nogil=True)
def _weighted_sq_diff_sum(Z: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """sum_jm weights_jm (Z_ja - Z_ma)^2 per input a, for a symmetric (n, n) ``weights``."""
    n, d = Z.shape
    out = np.zeros(d)
    for j in range(n):
        for m in range(j):
            for a in range(d):
                out[a] += 2.0 * weights[j, m] * (Z[j, a] - Z[m, a]) ** 2
    return out


def _broadcast_positive(value, shape: tuple[int, ...], name: str) -> np.ndarray:
    # numpy reads the string '1e-3' as a number, and True as 1: neither is one here
    if np.asarray(value).dtype.kind not in 'iuf':
        raise ValueError(f'{name} must be a number or an array of numbers, got {value!r}')
    arr = np.asarray(value, dtype=float)
    try:
        arr = np.broadcast_to(arr, shape).copy()
    except ValueError:
        raise ValueError(f'{name} must be a scalar or broadcast to shape {shape}, '
                         f'got shape {np.shape(value)}') from None
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0.0):
        raise ValueError(f'{name} must be finite and > 0, got {value!r}')
    return arr


def _check_bounds(bounds, name: str) -> tuple[float, float]:
    try:
        low, high = (float(b) for b in bounds)
    except (TypeError, ValueError):
        raise ValueError(f'{name} must be a pair (low, high), got {bounds!r}') from None
    if not (0.0 < low <= high < math.inf):
        raise ValueError(f'{name} must satisfy 0 < low <= high < inf, got {bounds!r}')
    return low, high


def _check_within(values: np.ndarray, bounds: tuple[float, float], name: str,
                  bounds_name: str) -> None:
    if np.any(values < bounds[0]) or np.any(values > bounds[1]):
        raise ValueError(f'{name} must lie within {bounds_name} = {bounds}, got {values.tolist()}')


def _check_positive_int(value, name: str) -> None:
    if not is_integer(value) or value < 1:
        raise ValueError(f'{name} must be an integer >= 1, got {value!r}')


def _finite_vector(value, size: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (size,):
        raise ValueError(f'{name} must have shape ({size},), got {arr.shape}')
    if not np.all(np.isfinite(arr)):
        raise ValueError(f'{name} must be finite, got {arr.tolist()}')
    return arr


def gram(Z: np.ndarray, log_params_row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K = Phi + sn2 I of one output on inputs Z (n, d), and Phi; log_params_row = [log ell, log sf2, log sn2]."""
    d = Z.shape[1]
    Phi = _se_gram(Z, np.exp(-2.0 * log_params_row[:d]), math.exp(log_params_row[d]))
    return Phi + math.exp(log_params_row[d + 1]) * np.eye(len(Z)), Phi


def log_marginal_likelihood_one(Z: np.ndarray, y: np.ndarray,
                                log_params_row: np.ndarray) -> tuple[float, np.ndarray]:
    """LML of erratum 1 for one output and its gradient w.r.t. [log ell, log sf2, log sn2]."""
    n, d = Z.shape
    K, Phi = gram(Z, log_params_row)
    L = np.linalg.cholesky(K)
    K_inv = lapack.dpotri(L, lower=1)[0]   # lower triangle of K^-1 from the factor
    K_inv = K_inv + np.tril(K_inv, -1).T
    alpha = K_inv @ y
    lml = -0.5 * y @ alpha - np.log(np.diag(L)).sum() - 0.5 * n * _LOG_2PI
    # d LML / d theta = 1/2 tr((alpha alpha^T - K^-1) dK/dtheta)
    A = np.outer(alpha, alpha) - K_inv
    APhi = A * Phi
    grad = np.empty(d + 2)
    # dPhi/dlog ell_a = Phi * (z_a - z'_a)^2 / ell_a^2
    grad[:d] = 0.5 * _weighted_sq_diff_sum(Z, APhi) * np.exp(-2.0 * log_params_row[:d])
    grad[d] = 0.5 * APhi.sum()
    grad[d + 1] = 0.5 * math.exp(log_params_row[d + 1]) * np.trace(A)
    return float(lml), grad


def fit_log_params(Z: np.ndarray, Y: np.ndarray, *, initial: np.ndarray, log_bounds: list[tuple[float, float]],
                   learn_noise: bool, max_iter: int = 50) -> np.ndarray:
    """Maximise each output's LML by bounded L-BFGS-B from `initial` (p, d + 2); never returns a worse row.

    A plain function of arrays, so a refit can run in another process (`ResidualGP.optimise_log_params`).
    """
    fitted = np.array(initial, dtype=float)
    if Z.shape[0] == 0:
        return fitted
    for i in range(fitted.shape[0]):
        y = Y[:, i]
        bounds = list(log_bounds)
        if not learn_noise:   # equal bounds pin the variable in L-BFGS-B
            bounds[-1] = (fitted[i, -1], fitted[i, -1])
        x0 = np.clip(fitted[i], [b[0] for b in bounds], [b[1] for b in bounds])

        def negative_lml(x, y=y):
            lml, grad = log_marginal_likelihood_one(Z, y, x)
            return -lml, -grad

        result = minimize(negative_lml, x0, jac=True, method='L-BFGS-B', bounds=bounds,
                          options={'maxiter': int(max_iter)})
        if -result.fun >= -negative_lml(x0)[0]:   # never accept a worse point
            fitted[i] = result.x
    return fitted


def _check_finite(**arrays: np.ndarray) -> None:
    """A ValueError naming those of a model's `arrays` that are not all finite."""
    bad = [name for name, array in arrays.items() if not np.all(np.isfinite(array))]
    if bad:
        raise ValueError(f'non-finite values in {", ".join(bad)}')


class ResidualGP:
    """Independent SE-ARD GPs, one per residual output, on a bounded online training set.

    Hyperparameters are handled as log-parameters, one row per output:
    [log ell_1 .. log ell_d, log sf2, log sn2] (ell: lengthscales in the units of z, sf2: signal
    variance, sn2: likelihood noise variance, both in the squared units of the output).
    """

    def __init__(self, *, n_inputs: int = 7, n_outputs: int = 5, budget: int = 200,
                 noise_var: float | np.ndarray = 1e-3, signal_var: float | np.ndarray = 1e-2,
                 lengthscales: float | np.ndarray = 1.0, refit_every: int = 10,
                 keep: str = 'informative', learn_noise: bool = False,
                 lengthscale_bounds: tuple[float, float] = (0.05, 100.0),
                 signal_var_bounds: tuple[float, float] = (1e-8, 10.0),
                 noise_var_bounds: tuple[float, float] = NOISE_VAR_BOUNDS,
                 sample_period: float | None = None) -> None:
        """Create an empty model.

        Args:
            n_inputs: dimension d of z (>= 1).
            n_outputs: number of outputs p (>= 1).
            budget: maximum number of training points kept (1 to `MAX_BUDGET`).
            noise_var: likelihood noise variance sn2, scalar or (p,); Table 1: 1e-3.
            signal_var: initial signal variance sf2, scalar or (p,).
            lengthscales: initial lengthscales, scalar, (d,) or (p, d).
            refit_every: ``maybe_refit`` refits after this many ``add`` calls (>= 1).
            keep: budget rule, 'informative' or 'recent' (see module docstring).
            learn_noise: whether ``fit_hyperparameters`` also fits sn2 (default: fixed).
            lengthscale_bounds, signal_var_bounds, noise_var_bounds: (low, high) boxes for the fit;
                the initial values must lie inside them.
            sample_period: [s] the step of the transitions it learns, saved with the model so that a
                controller stepping at another one refuses it (None: not recorded).
        """
        for name, value in (('n_inputs', n_inputs), ('n_outputs', n_outputs), ('budget', budget)):
            _check_positive_int(value, name)
        if budget > MAX_BUDGET:
            raise ValueError(f'budget must be <= {MAX_BUDGET}, got {budget!r}')
        if sample_period is not None and not (is_real(sample_period) and 0.0 < sample_period < math.inf):
            raise ValueError(f'sample_period must be a finite number > 0 or None, got {sample_period!r}')
        self.sample_period = None if sample_period is None else float(sample_period)
        self._d, self._p, self._budget = int(n_inputs), int(n_outputs), int(budget)
        self.set_learning_rules(refit_every=refit_every, keep=keep, learn_noise=learn_noise)
        self._bounds = {
            'lengthscale_bounds': _check_bounds(lengthscale_bounds, 'lengthscale_bounds'),
            'signal_var_bounds': _check_bounds(signal_var_bounds, 'signal_var_bounds'),
            'noise_var_bounds': _check_bounds(noise_var_bounds, 'noise_var_bounds'),
        }
        ell = _broadcast_positive(lengthscales, (self._p, self._d), 'lengthscales')
        sf2 = _broadcast_positive(signal_var, (self._p,), 'signal_var')
        sn2 = _broadcast_positive(noise_var, (self._p,), 'noise_var')
        _check_within(ell, self._bounds['lengthscale_bounds'], 'lengthscales', 'lengthscale_bounds')
        _check_within(sf2, self._bounds['signal_var_bounds'], 'signal_var', 'signal_var_bounds')
        _check_within(sn2, self._bounds['noise_var_bounds'], 'noise_var', 'noise_var_bounds')
        self._initial_log_params = np.column_stack([np.log(ell), np.log(sf2), np.log(sn2)])
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Forget all data and return to the initial hyperparameters."""
        capacity = self._budget + 1   # one slot for the point appended before an eviction
        self._Z = np.zeros((capacity, self._d))
        self._Y = np.zeros((capacity, self._p))
        self._W = np.zeros((self._p, capacity, capacity))
        self._alpha = np.zeros((self._p, capacity))
        self._n = 0
        self._adds_since_fit = 0
        self._set_log_params(self._initial_log_params)

    def _set_log_params(self, log_params: np.ndarray) -> None:
        self._log_params = np.array(log_params, dtype=float)
        self._inv_sq_ell = np.ascontiguousarray(np.exp(-2.0 * self._log_params[:, :self._d]))
        self._sf2 = np.exp(self._log_params[:, self._d])
        self._sn2 = np.exp(self._log_params[:, self._d + 1])

    def set_learning_rules(self, *, refit_every: int, keep: str, learn_noise: bool) -> None:
        """How it learns from now on (see `__init__`); its data and hyperparameters stay as they are."""
        _check_positive_int(refit_every, 'refit_every')
        if keep not in KEEP_RULES:
            raise ValueError(f'keep must be one of {KEEP_RULES}, got {keep!r}')
        if not isinstance(learn_noise, (bool, np.bool_)):   # bool('false') is True: the noise was learnt
            raise ValueError(f'learn_noise must be true or false, got {learn_noise!r}')
        self._refit_every, self._keep, self._learn_noise = int(refit_every), keep, bool(learn_noise)

    @property
    def learning_rules(self) -> dict:
        """{'refit_every', 'keep', 'learn_noise'}: how it learns (`set_learning_rules`)."""
        return {'refit_every': self._refit_every, 'keep': self._keep, 'learn_noise': self._learn_noise}

    @property
    def n_points(self) -> int:
        """Number of training points held."""
        return self._n

    @property
    def budget(self) -> int:
        """Maximum number of training points held."""
        return self._budget

    @property
    def log_params(self) -> np.ndarray:
        """(p, d + 2) copy of [log ell, log sf2, log sn2] per output."""
        return self._log_params.copy()

    @property
    def lengthscales(self) -> np.ndarray:
        """(p, d) lengthscales, units of z."""
        return np.exp(self._log_params[:, :self._d])

    @property
    def signal_var(self) -> np.ndarray:
        """(p,) signal variances sf2."""
        return self._sf2.copy()

    @property
    def noise_var(self) -> np.ndarray:
        """(p,) likelihood noise variances sn2."""
        return self._sn2.copy()

    @property
    def training_data(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the inputs (n, d) and targets (n, p), oldest first."""
        return self._Z[:self._n].copy(), self._Y[:self._n].copy()

    def kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """Arrays for ``posterior`` (contiguous float64): (Z, W, alpha, Lambda diagonals, sf2).

        Z is (n, d); W (p, budget + 1, budget + 1) holds each output's inverse Cholesky factor in
        its leading n x n block, exactly zero elsewhere and above the diagonal; alpha (p, budget + 1)
        is K^-1 y padded with zeros; Lambda diagonals (p, d) = ell^-2; sf2 (p,). These are views
        of the live state, valid until the next ``add``, fit, ``load`` or ``reset``.
        """
        return self._Z[:self._n], self._W, self._alpha, self._inv_sq_ell, self._sf2

    # ------------------------------------------------------------------ data
    def add(self, z: np.ndarray, y: np.ndarray) -> None:
        """Add one transition (z (d,), residual y (p,)) in O(N^2); evicts per ``keep`` when full."""
        z = _finite_vector(z, self._d, 'z')
        y = _finite_vector(y, self._p, 'y')
        n = self._n
        self._Z[n] = z
        self._Y[n] = y
        k = self._cross_kernel(z)   # (p, n)
        for i in range(self._p):
            W = self._W[i]
            ell_k = W[:n, :n] @ k[i]   # L^-1 k
            # Schur complement c - k^T K^-1 k >= sn2 exactly; the floor only undoes rounding
            schur = max(self._sf2[i] + self._sn2[i] - ell_k @ ell_k, self._sn2[i])
            d = math.sqrt(schur)
            # [L 0; l^T d]^-1 = [W 0; -l^T W / d, 1/d]
            W[n, :n] = -(ell_k @ W[:n, :n]) / d
            W[n, n] = 1.0 / d
        self._n = n + 1
        if self._n > self._budget:
            self._evict(self._eviction_index())
        self._update_alpha()
        self._adds_since_fit += 1

    def _cross_kernel(self, z: np.ndarray) -> np.ndarray:
        """(p, n) kernel values phi_i(z, Z_j) of eq. (17) against the stored inputs."""
        sq = (self._Z[:self._n] - z) ** 2
        return self._sf2[:, None] * np.exp(-0.5 * sq @ self._inv_sq_ell.T).T

    def _eviction_index(self) -> int:
        if self._keep == 'recent':
            return 0
        n = self._n
        # [K^-1]_jj = squared norm of column j of W
        kinv_diag = np.einsum('irc,irc->ic', self._W[:, :n, :n], self._W[:, :n, :n])
        return int(np.argmax(self._sn2 @ kinv_diag))

    def _evict(self, j: int) -> None:
        n = self._n
        for i in range(self._p):
            _remove_from_inverse_factor(self._W[i], n, j)
        self._Z[j:n - 1] = self._Z[j + 1:n]
        self._Y[j:n - 1] = self._Y[j + 1:n]
        self._Z[n - 1] = 0.0
        self._Y[n - 1] = 0.0
        self._n = n - 1

    def _update_alpha(self) -> None:
        n = self._n
        for i in range(self._p):
            W = self._W[i, :n, :n]
            self._alpha[i, :n] = W.T @ (W @ self._Y[:n, i])
            self._alpha[i, n:] = 0.0

    def _refactorise(self) -> None:
        """Rebuild W and alpha from scratch (after a hyperparameter change; removes drift)."""
        n = self._n
        self._W[:] = 0.0
        Z = self._Z[:n]
        for i in range(self._p):
            L = np.linalg.cholesky(gram(Z, self._log_params[i])[0])
            self._W[i, :n, :n] = solve_triangular(L, np.eye(n), lower=True)
        self._update_alpha()

    # ------------------------------------------------------------------ prediction
    def predict(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and latent variance (eqs. 21-22) at z (d,) -> (p,), (p,) or (m, d) -> (m, p)."""
        arr = np.asarray(z, dtype=float)
        if arr.ndim not in (1, 2) or arr.shape[-1] != self._d:
            raise ValueError(f'z must have shape ({self._d},) or (m, {self._d}), got {arr.shape}')
        if not np.all(np.isfinite(arr)):
            raise ValueError('z must be finite')
        arrays = self.kernel_arrays()
        rows = np.atleast_2d(arr)
        mean = np.empty((rows.shape[0], self._p))
        var = np.empty((rows.shape[0], self._p))
        for r, row in enumerate(rows):
            mean[r], _, _, var[r], _ = posterior(np.ascontiguousarray(row), *arrays, 0)
        if arr.ndim == 1:
            return mean[0], var[0]
        return mean, var

    # ------------------------------------------------------------------ hyperparameters

    def log_marginal_likelihood(self, log_params: np.ndarray | None = None
                                ) -> tuple[float, np.ndarray]:
        """Sum over outputs of -1/2 y^T K^-1 y - 1/2 log|K| - n/2 log 2 pi (eq. 18, erratum 1).

        Args:
            log_params: (p, d + 2) log-parameters (see the class docstring); default: current.

        Returns:
            The LML and its gradient, shaped like ``log_params``.
        """
        shape = (self._p, self._d + 2)
        if log_params is None:
            log_params = self._log_params
        log_params = np.asarray(log_params, dtype=float)
        if log_params.shape != shape or not np.all(np.isfinite(log_params)):
            raise ValueError(f'log_params must be finite with shape {shape}, got {log_params.shape}')
        grad = np.zeros(shape)
        if self._n == 0:
            return 0.0, grad
        Z = self._Z[:self._n]
        total = 0.0
        for i in range(self._p):
            lml, grad[i] = log_marginal_likelihood_one(Z, self._Y[:self._n, i], log_params[i])
            total += lml
        return total, grad

    def _log_bounds(self) -> list[tuple[float, float]]:
        ell_b = np.log(self._bounds['lengthscale_bounds'])
        return ([tuple(ell_b)] * self._d + [tuple(np.log(self._bounds['signal_var_bounds']))]
                + [tuple(np.log(self._bounds['noise_var_bounds']))])

    def refit_job(self, *, max_iter: int = 50) -> Callable[[], np.ndarray]:
        """The refit of ``optimise_log_params`` on a snapshot of the training set, as a picklable call
        (it can run in another process while points keep arriving); its result goes to ``set_log_params``."""
        _check_positive_int(max_iter, 'max_iter')
        Z, Y = self.training_data
        return partial(fit_log_params, Z, Y, initial=self._log_params.copy(), log_bounds=self._log_bounds(),
                       learn_noise=self._learn_noise, max_iter=max_iter)

    def optimise_log_params(self, *, max_iter: int = 50) -> np.ndarray:
        """Maximise the LML by bounded L-BFGS-B on log-parameters, warm-started; the model is unchanged.

        The outputs are independent, so each is fitted on its own (d + 1 or d + 2 parameters).
        The noise variance stays fixed unless ``learn_noise``.

        Args:
            max_iter: L-BFGS-B iterations per output.

        Returns:
            (p, d + 2) fitted log-parameters, for ``set_log_params``.
        """
        return self.refit_job(max_iter=max_iter)()

    def set_log_params(self, log_params: np.ndarray) -> None:
        """Adopt hyperparameters (e.g. from ``optimise_log_params``); W and alpha are rebuilt from scratch."""
        log_params = self._checked_log_params(log_params)
        self._adds_since_fit = 0
        self._set_log_params(log_params)
        self._refactorise()

    def _checked_log_params(self, log_params: np.ndarray) -> np.ndarray:
        """`log_params` as floats, or a ValueError if they are not finite, of this model's shape and in its bounds."""
        log_params = np.asarray(log_params, dtype=float)
        if log_params.shape != self._log_params.shape or not np.all(np.isfinite(log_params)):
            raise ValueError(f'log_params must be finite with shape {self._log_params.shape}, '
                             f'got {log_params.shape}')
        low, high = np.array(self._log_bounds()).T
        if np.any(log_params < low - 1e-9) or np.any(log_params > high + 1e-9):
            # beyond the bounds the Gram matrix over- or underflows (exp(710) = inf)
            raise ValueError(f'log_params must lie within the log of lengthscale_bounds, signal_var_bounds '
                             f'and noise_var_bounds (columns: {self._d} lengthscales, signal, noise), '
                             f'got {log_params.tolist()}')
        return log_params

    def fit_hyperparameters(self, *, max_iter: int = 50) -> float:
        """Optimise and adopt the hyperparameters on the current training set; returns the LML."""
        self.set_log_params(self.optimise_log_params(max_iter=max_iter))
        return self.log_marginal_likelihood()[0]

    @property
    def refit_due(self) -> bool:
        """Whether ``refit_every`` points were added since the last fit."""
        return self._adds_since_fit >= self._refit_every

    def maybe_refit(self) -> bool:
        """Fit the hyperparameters if ``refit_every`` points were added since the last fit."""
        if not self.refit_due:
            return False
        self.fit_hyperparameters()
        return True

    # ------------------------------------------------------------------ persistence
    def _options(self) -> dict:
        return dict(n_inputs=self._d, n_outputs=self._p, budget=self._budget,
                    refit_every=self._refit_every, keep=self._keep, learn_noise=self._learn_noise,
                    **self._bounds)

    def save(self, path: str | Path) -> None:
        """Write data, factors and hyperparameters to an .npz file (exact round trip).

        Written beside `path` and renamed over it, so a process killed mid-save leaves the previous
        model, never a truncated one.

        Raises:
            ValueError: naming `path`, when the data, factors or hyperparameters are not all finite (a
                model that cannot predict is not saved over one that can), `path` is a directory or its
                directory does not exist, or the file cannot be written (a full disk, no permission).
        """
        n = self._n
        opts = self._options()
        path = Path(path)
        try:
            _check_finite(Z=self._Z[:n], Y=self._Y[:n], W=self._W[:, :n, :n], log_params=self._log_params)
        except ValueError as exc:
            raise ValueError(f'{path}: GP not saved: {exc}') from None
        if path.is_dir():   # else found only by the rename, after a full copy was staged beside it
            raise ValueError(f'{path}: GP not saved: a directory, not a file')
        if not path.parent.is_dir():   # else named by the staged file's error, a name never given
            raise ValueError(f'{path}: GP not saved: no directory {path.parent}')
        staged = path.with_name(f'.{path.name}.{os.getpid()}.partial')
        try:
            with open(staged, 'wb') as f:
                np.savez(f, Z=self._Z[:n], Y=self._Y[:n], W=self._W[:, :n, :n],
                         log_params=self._log_params, initial_log_params=self._initial_log_params,
                         adds_since_fit=self._adds_since_fit, keep=opts.pop('keep'),
                         sample_period=np.nan if self.sample_period is None else self.sample_period,
                         **{name: np.asarray(value) for name, value in opts.items()})
                f.flush()
                os.fsync(f.fileno())
            os.replace(staged, path)
        except BaseException as exc:   # a full disk, a rename refused, Ctrl-C: no staged copy is left behind
            staged.unlink(missing_ok=True)
            if isinstance(exc, OSError):   # its file name may be the staged copy's: name the path given
                raise ValueError(f'{path}: GP not saved: {exc.strerror or exc}') from exc
            raise

    @classmethod
    def load(cls, path: str | Path) -> ResidualGP:
        """Read a model written by ``save``; a ValueError naming `path` if it is not one."""
        try:
            return cls._read(path)
        except (OSError, EOFError, KeyError, ValueError, zipfile.BadZipFile) as exc:
            raise ValueError(f'{path}: not a GP model saved by gpmpc_ros ({type(exc).__name__}: {exc})') from exc

    @classmethod
    def _read(cls, path: str | Path) -> ResidualGP:
        # np.load takes any file that is neither a zip nor an .npy for a pickle, and its refusal advised
        # loading it with allow_pickle: what it is, then, is told here, and np.load gets archives only.
        with open(path, 'rb') as f:
            magic = f.read(len(np.lib.format.MAGIC_PREFIX))
        if not magic.startswith(_ZIP_MAGIC):
            what = 'a single .npy array' if magic == np.lib.format.MAGIC_PREFIX else 'not a zip file'
            raise ValueError(f'not an .npz archive ({what})')
        with np.load(path) as f:
            initial = f['initial_log_params']
            d = initial.shape[1] - 2
            period = float(f['sample_period']) if 'sample_period' in f.files else math.nan  # older files: none
            gp = cls(n_inputs=d, n_outputs=initial.shape[0], budget=int(f['budget']),
                     refit_every=int(f['refit_every']), keep=str(f['keep']),
                     learn_noise=bool(f['learn_noise']),
                     lengthscale_bounds=tuple(f['lengthscale_bounds']),
                     signal_var_bounds=tuple(f['signal_var_bounds']),
                     noise_var_bounds=tuple(f['noise_var_bounds']),
                     lengthscales=np.exp(initial[:, :d]), signal_var=np.exp(initial[:, d]),
                     noise_var=np.exp(initial[:, d + 1]), sample_period=None if math.isnan(period) else period)
            n = f['Z'].shape[0]
            W = f['W']
            _check_finite(Z=f['Z'], Y=f['Y'], W=W, log_params=f['log_params'])
            if f['Z'].shape != (n, gp._d) or f['Y'].shape != (n, gp._p):
                raise ValueError(f'data of shapes {f["Z"].shape} and {f["Y"].shape} for {gp._d} inputs and '
                                 f'{gp._p} outputs')
            diagonal = np.diagonal(W, axis1=1, axis2=2)
            if n > gp.budget or W.shape != (gp._p, n, n) or not np.all(diagonal > 0):
                raise ValueError(f'inconsistent factors: {n} points for a budget of {gp.budget}, W of shape '
                                 f'{W.shape}, smallest diagonal {float(diagonal.min()) if diagonal.size else 0.0}')
            gp._Z[:n] = f['Z']
            gp._Y[:n] = f['Y']
            gp._W[:, :n, :n] = W
            gp._n = n
            gp._adds_since_fit = int(f['adds_since_fit'])
            gp._set_log_params(gp._checked_log_params(f['log_params']))
        gp._update_alpha()
        return gp
