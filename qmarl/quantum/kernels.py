"""Compiled loops of the light cone's per-sample work: the same arithmetic as the tensor ops they
replace, in one pass over the batch.

The light cone's monomials (:mod:`qmarl.quantum.lightcone`) are products of rows gathered from
the chunks' Kronecker products; as tensor ops that is a gather per chunk, a product, and in the
backward a product and an ``index_add_`` per chunk, each a pass over ``(terms, batch)`` memory.
Here each is one loop over the terms with the batch innermost, reading the small Kronecker table
in place. Every value is computed by the same IEEE operations in the same order as the tensor
ops (a product per chunk from chunk 0 on; the gradient's products in autograd's order and its
sums in ``index_add_``'s order, term by term), and Numba never contracts ``a * b + c`` into an FMA
without ``fastmath``, so the results are the same bits (``tests/test_quantum.py``).
"""

from __future__ import annotations

import os

os.environ.setdefault("NUMBA_DISABLE_INTEL_SVML", "1")  # (as factory3d: no SVML in this process)

import numba  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["chunk_product", "chunk_product_grad", "chunk_product_grad_of_outputs"]


@numba.njit(cache=True, nogil=True)
def chunk_product(kron, gather, chunks, out):
    """``out[t] = kron[gather[t]] * kron[gather[N + t]] * ...`` (N, B) over ``chunks`` chunks,
    multiplied from chunk 0 on: the monomials ``m_t = prod_c kron_c[t]``."""
    n, b = out.shape
    for t in range(n):
        r = gather[t]
        for j in range(b):
            out[t, j] = kron[r, j]
        for ch in range(1, chunks):
            r = gather[ch * n + t]
            for j in range(b):
                out[t, j] = out[t, j] * kron[r, j]


@numba.njit(cache=True, nogil=True)
def chunk_product_grad(kron, gather, chunks, grad, out):
    """Add ``dL/d kron`` of :func:`chunk_product` to ``out`` (rows of ``kron``, B) for
    ``dL/dm = grad`` (N, B): chunk ``c``'s row gets ``grad * prefix_{c-1} * parts_{c+1..}``,
    the factors taken as autograd takes them through ``((p_0 p_1) p_2) ...``, summed term by term."""
    n, b = grad.shape
    pre = np.empty((max(chunks - 1, 1), b), dtype=kron.dtype)  # prefix products p_0 ... p_c
    g = np.empty(b, dtype=kron.dtype)
    for t in range(n):
        for j in range(b):
            g[j] = grad[t, j]
        _add_term_grad(kron, gather, chunks, n, t, g, pre, out)


@numba.njit(cache=True, nogil=True)
def chunk_product_grad_of_outputs(kron, gather, chunks, grad_out, term_output, coef, out):
    """:func:`chunk_product_grad` for ``dL/dm_t = coef_t * grad_out[term_output_t]``: the
    light cone's ``dense^T g`` for one parameter set, whose column ``t`` holds one entry that
    can be nonzero (term ``t``'s coefficient, in its output's row), so the GEMM's value is that
    one product (its others are exact zeros); taken per term here, never stored as (N, B)."""
    n = gather.shape[0] // chunks
    b = grad_out.shape[1]
    pre = np.empty((max(chunks - 1, 1), b), dtype=kron.dtype)
    g = np.empty(b, dtype=kron.dtype)
    for t in range(n):
        o, w = term_output[t], coef[t]
        for j in range(b):
            g[j] = w * grad_out[o, j]
        _add_term_grad(kron, gather, chunks, n, t, g, pre, out)


@numba.njit(cache=True, nogil=True, inline="always")
def _add_term_grad(kron, gather, chunks, n, t, g, pre, out):
    """Term ``t``'s share of ``dL/d kron`` for ``dL/dm_t = g`` (B,); ``g`` and ``pre`` are
    scratch."""
    b = g.shape[0]
    r = gather[t]
    for j in range(b):
        pre[0, j] = kron[r, j]
    for ch in range(1, chunks - 1):
        r = gather[ch * n + t]
        for j in range(b):
            pre[ch, j] = pre[ch - 1, j] * kron[r, j]
    for ch in range(chunks - 1, 0, -1):
        r = gather[ch * n + t]
        for j in range(b):
            out[r, j] += g[j] * pre[ch - 1, j]
        for j in range(b):
            g[j] = g[j] * kron[r, j]
    r = gather[t]
    for j in range(b):
        out[r, j] += g[j]
