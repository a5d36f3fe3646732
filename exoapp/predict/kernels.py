"""Compiled kernels of the diffusion predictor's sampling (float32, one thread).

A prediction runs the denoiser on 32 samples x 7 future steps = 224 tokens of width 64, five
times. The matrix products are a few µs of MKL each; what cost most in a prediction were the
small operations around them: the attention, whose 7 x 7 softmax per sample and head took
PyTorch's fast path about 0.3 ms a call (a last dimension of 7 defeats its vectorised softmax),
the GRU context encoder on one window (about 0.4 ms of ``nn.GRU``) and DDIM's few elementwise
updates (about 70 µs a step, all of it call overhead).

Sampling therefore keeps its tokens as *columns*, ``(features, step, sample)`` (see
:class:`exoapp.predict.diffusion.InferenceDenoiser`): a linear layer is one ``W @ h`` product, and
each head's attention between the 7 steps is computed for all samples at once, the samples
being the innermost, contiguous axis. Every loop below runs over that axis (or over the GRU's
gate rows), elementwise, so LLVM vectorises it without ``fastmath``: the kernels do the
operations in the order written, and agree with PyTorch's modules to float32 rounding
(tests/test_predictor.py checks them on random weights).

The kernels compile at import from explicit signatures and are cached (:mod:`exoapp.jit`).
"""

from __future__ import annotations

import math

import numpy as np

from exoapp.jit import njit


@njit("void(float32[:, :, ::1], int64, float32[:, :, ::1])")
def attention(qkv: np.ndarray, n_heads: int, out: np.ndarray) -> None:
    """Multi-head self-attention ``softmax(q kᵀ / √d_h) v`` between the steps of each sample.

    ``qkv`` (3D, L, S): the in-projection's output, rows q (D), k (D), v (D), each head's d_h = D /
    n_heads rows together, as ``nn.MultiheadAttention`` orders them; ``out`` (D, L, S) gets the
    heads' outputs in the same row order (the out-projection's input).
    """
    D3, L, S = qkv.shape
    D = D3 // 3
    hd = D // n_heads
    scale = np.float32(1.0 / math.sqrt(hd))
    s = np.empty((L, S), np.float32)  # scores, then weights, of one query step against every key
    m = np.empty(S, np.float32)
    z = np.empty(S, np.float32)
    for h in range(n_heads):
        qo = h * hd
        ko = D + qo
        vo = 2 * D + qo
        for i in range(L):
            for j in range(L):
                sj = s[j]
                q = qkv[qo, i]
                k = qkv[ko, j]
                for b in range(S):
                    sj[b] = q[b] * k[b]
                for d in range(1, hd):
                    q = qkv[qo + d, i]
                    k = qkv[ko + d, j]
                    for b in range(S):
                        sj[b] += q[b] * k[b]
            s0 = s[0]
            for b in range(S):
                m[b] = s0[b]
            for j in range(1, L):
                sj = s[j]
                for b in range(S):
                    m[b] = max(m[b], sj[b])
            z[:] = 0
            for j in range(L):
                sj = s[j]
                for b in range(S):
                    e = np.exp((sj[b] - m[b]) * scale)
                    sj[b] = e
                    z[b] += e
            for b in range(S):
                z[b] = np.float32(1.0) / z[b]
            for d in range(hd):
                o = out[qo + d, i]
                v = qkv[vo + d, 0]
                s0 = s[0]
                for b in range(S):
                    o[b] = s0[b] * v[b]
                for j in range(1, L):
                    sj = s[j]
                    v = qkv[vo + d, j]
                    for b in range(S):
                        o[b] += sj[b] * v[b]
                for b in range(S):
                    o[b] *= z[b]


@njit("void(float32[:, ::1], float32[::1], float32[::1], float64, float32[:, ::1])")
def layer_norm(x: np.ndarray, weight: np.ndarray, bias: np.ndarray, eps: float, out: np.ndarray) -> None:
    """``nn.LayerNorm`` over the features of every column: x (D, N) -> out (D, N)."""
    D, N = x.shape
    mean = np.zeros(N, np.float32)
    var = np.zeros(N, np.float32)
    for d in range(D):
        xd = x[d]
        for n in range(N):
            mean[n] += xd[n]
    for n in range(N):
        mean[n] /= D
    for d in range(D):
        xd = x[d]
        for n in range(N):
            c = xd[n] - mean[n]
            var[n] += c * c
    e = np.float32(eps)
    for n in range(N):
        var[n] = np.float32(1.0) / np.sqrt(var[n] / D + e)  # now the inverse std
    for d in range(D):
        xd = x[d]
        od = out[d]
        w = weight[d]
        c0 = bias[d]
        for n in range(N):
            od[n] = (xd[n] - mean[n]) * var[n] * w + c0


_GRU_SIGNATURE = (
    "void(float32[:, :, ::1], float32[:, ::1], float32[:, ::1], float32[::1], float32[::1], float32[:, ::1])"
)


@njit(_GRU_SIGNATURE)
def gru_last(
    x: np.ndarray, w_ih_t: np.ndarray, w_hh_t: np.ndarray, b_ih: np.ndarray, b_hh: np.ndarray, out: np.ndarray
) -> None:
    """The last hidden state of a one-layer ``nn.GRU`` from h₀ = 0: x (B, T, I) -> out (B, H).

    ``w_ih_t`` (I, 3H) and ``w_hh_t`` (H, 3H) are the module's ``weight_ih_l0`` and ``weight_hh_l0``
    transposed, so that every product runs over the gate rows (gates r, z, n, PyTorch's order):

        r = σ(W_ir x + b_ir + W_hr h + b_hr),   z = σ(W_iz x + b_iz + W_hz h + b_hz)
        n = tanh(W_in x + b_in + r ⊙ (W_hn h + b_hn)),   h' = (1 - z) ⊙ n + z ⊙ h
    """
    B, T, n_in = x.shape
    H = out.shape[1]
    gi = np.empty(3 * H, np.float32)
    gh = np.empty(3 * H, np.float32)
    h = np.empty(H, np.float32)
    one = np.float32(1.0)
    for b in range(B):
        h[:] = 0
        for t in range(T):
            gi[:] = b_ih
            xt = x[b, t]
            for k in range(n_in):
                xk = xt[k]
                row = w_ih_t[k]
                for r in range(3 * H):
                    gi[r] += row[r] * xk
            gh[:] = b_hh
            for k in range(H):
                hk = h[k]
                row = w_hh_t[k]
                for r in range(3 * H):
                    gh[r] += row[r] * hk
            for u in range(H):
                rg = one / (one + np.exp(-(gi[u] + gh[u])))
                zg = one / (one + np.exp(-(gi[H + u] + gh[H + u])))
                ng = np.tanh(gi[2 * H + u] + rg * gh[2 * H + u])
                h[u] = (one - zg) * ng + zg * h[u]
        out[b] = h


@njit("void(float32[::1], float32[::1], float64, float64, float64)")
def ddim_update(x: np.ndarray, eps: np.ndarray, a: float, a_prev: float, clip: float) -> None:
    """One DDIM step (η = 0) in place: x_t -> x_{t'} for ᾱ_t = ``a``, ᾱ_{t'} = ``a_prev``.

    x̂₀ = clip((x - √(1-a) ε̂) / √a, ±clip), ε̂' = (x - √a x̂₀) / √(1-a) and
    x' = √a_prev x̂₀ + √(1-a_prev) ε̂'; with a_prev = 1 (the last step) x' = x̂₀.
    """
    sa = np.float32(math.sqrt(a))
    s1a = np.float32(math.sqrt(1.0 - a))
    sp = np.float32(math.sqrt(a_prev))
    s1p = np.float32(math.sqrt(1.0 - a_prev))
    c = np.float32(clip)
    last = a_prev >= 1.0
    for n in range(x.size):
        x0 = min(max((x[n] - s1a * eps[n]) / sa, -c), c)
        if last:
            x[n] = x0
        else:
            x[n] = sp * x0 + s1p * ((x[n] - sa * x0) / s1a)
