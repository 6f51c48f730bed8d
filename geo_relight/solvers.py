"""Solver plumbing of the §3.2 energy: conjugate gradients, a two-grid preconditioner, threads.

Nothing here knows the energy: :func:`two_grid_solver` solves any SPD system
whose unknowns are interleaved 3 per pixel (``x[3 p + j]``), given its 3x3
diagonal blocks; :class:`RowSplitMatrix` multiplies a CSR matrix on a thread
pool; :func:`pool` is the process-wide pool (recreated after ``fork``) that
:func:`geo_relight.intrinsic.decompose` also uses to run the light fit beside
the assembly.

Why by hand: scipy's sparse product is single-threaded and pyamg's smoothed
aggregation was slower on these systems (measurements in
:func:`geo_relight.intrinsic.decompose`); the CG iteration itself is scipy's.
"""

from __future__ import annotations

import logging
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import cg as _scipy_cg

__all__ = ["cg", "n_threads", "pool", "row_slices", "in_parallel", "RowSplitMatrix", "two_grid_solver",
           "two_grid_solve"]

log = logging.getLogger("geo_relight.intrinsic")

def cg(a, b, x0, m, tol: float, maxiter: int, what: str) -> np.ndarray:
    """scipy's preconditioned CG (``rtol=tol``), logging the iteration count and a stop above ``tol``."""
    count = [0]

    def _count(_xk):
        count[0] += 1

    x, info = _scipy_cg(a, b, x0=x0, rtol=tol, maxiter=maxiter, M=m, callback=_count)
    log.info("%s: %d CG iterations", what, count[0])
    if info != 0:
        log.warning("%s: conjugate gradients stopped after %d iterations above rtol=%g", what, info, tol)
    return x


_COARSE_PIXELS = 20000.0
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def n_threads() -> int:
    """``GEO_RELIGHT_THREADS``, else the CPUs this process may run on; at most 4 (the products are memory-bound)."""
    from .threads import n_threads as _library_threads

    return _library_threads(cap=4)


def pool() -> ThreadPoolExecutor:
    """The process-wide thread pool (``n_threads()`` workers, created on first use)."""
    global _POOL
    with _POOL_LOCK:  # decompose may run on several threads at once (e.g. a threaded Dask scheduler)
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=n_threads(), thread_name_prefix="geo_relight-intrinsic")
        return _POOL


def _forget_pool() -> None:
    # a forked child (multiprocessing, Dask workers) has no threads behind the parent's pool
    global _POOL, _POOL_LOCK
    _POOL, _POOL_LOCK = None, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def row_slices(n_rows: int, parts: int) -> list[slice]:
    bounds = np.linspace(0, n_rows, parts + 1).astype(int)
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def in_parallel(fn, items) -> None:
    """Run ``fn(item)`` for every item, the first on this thread, the rest on the pool."""
    futures = [pool().submit(fn, it) for it in items[1:]]
    fn(items[0])
    for fut in futures:
        fut.result()


class RowSplitMatrix:
    """``A @ x`` of a CSR matrix with its row blocks multiplied on a thread pool.

    Written by hand because scipy's sparse product is single-threaded. Its C kernel
    releases the GIL, so row blocks run in parallel (921k unknowns on 2 cores: 26 ->
    16 ms per product). The result is bit-identical to ``A @ x``, because every row is
    computed exactly as before.
    """

    def __init__(self, a: sp.csr_matrix, parts: int):
        self.shape, self.dtype = a.shape, a.dtype
        self._parts = [(sl, a[sl]) for sl in row_slices(a.shape[0], parts)]

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        out = np.empty(self.shape[0], dtype=np.result_type(self.dtype, x.dtype))

        def part(item):
            sl, block = item
            out[sl] = block @ x

        in_parallel(part, self._parts)
        return out


def two_grid_solver(big: sp.csr_matrix, blocks: np.ndarray, shape):
    """PCG solver of the interleaved gray system, two-grid preconditioned.

    Preconditioner: symmetric two-grid cycle (damped 3x3 block-Jacobi pre- and
    post-smoothing around an exact coarse correction). The coarse space holds
    fields constant on ``f x f`` pixel blocks (piecewise-constant aggregation,
    one aggregate per block and unknown); its Galerkin operator ``P^T A P`` is
    factorised once with SuperLU. ``f`` keeps the coarse grid under ~20k pixels.

    Returns a function ``solve(rhs, x0=None, tol, maxiter)`` that reuses the
    factorisation, so the outer SH iterations of :func:`geo_relight.intrinsic.decompose` (same matrix,
    new right-hand side) pay the setup once.
    """
    import scipy.sparse.linalg as sla

    h, w = shape
    n = h * w
    f = max(2, int(np.ceil(np.sqrt(n / _COARSE_PIXELS))))
    hc, wcn = -(-h // f), -(-w // f)
    agg_idx = ((np.arange(h)[:, None] // f) * wcn + (np.arange(w)[None, :] // f)).ravel()
    col = (3 * agg_idx[:, None] + np.arange(3)[None, :]).ravel()
    p = sp.csr_matrix((np.ones(3 * n), (np.arange(3 * n), col)), shape=(3 * n, 3 * hc * wcn))
    pt = p.T.tocsr()
    ac = (pt @ big @ p).tocsc()  # assembled in float64
    lu = sla.splu(ac, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
    binv = (0.6 * np.linalg.inv(blocks)).astype(np.float32)  # damped 3x3 block-Jacobi, (n, 3, 3)
    # The iterations run in float32 (memory-bound matvecs, rtol >= 1e-5); the
    # assembly and the coarse factorisation stay in float64.
    threads = n_threads()
    big = RowSplitMatrix(big.astype(np.float32), threads)
    p = p.astype(np.float32)
    pt = pt.astype(np.float32)
    pixel_slices = row_slices(n, threads)

    def smooth(r):
        r3, out = r.reshape(n, 3), np.empty((n, 3), np.float32)

        def part(sl):
            np.einsum("nij,nj->ni", binv[sl], r3[sl], out=out[sl])

        in_parallel(part, pixel_slices)
        return out.ravel()

    def cycle(r):
        x = smooth(r)
        x += p @ lu.solve((pt @ (r - big @ x)).astype(np.float64)).astype(np.float32)
        x += smooth(r - big @ x)
        return x

    m = sla.LinearOperator(big.shape, matvec=cycle, dtype=np.float32)
    a_op = sla.LinearOperator(big.shape, matvec=big.__matmul__, dtype=np.float32)

    def solve(rhs, x0=None, tol=3e-4, maxiter=400, what="gray system"):
        rhs = np.asarray(rhs, dtype=np.float32)
        if x0 is None:
            x0 = p @ lu.solve((pt @ rhs).astype(np.float64)).astype(np.float32)
        return cg(a_op, rhs, np.asarray(x0, dtype=np.float32), m, tol, maxiter, what).astype(np.float64)

    return solve


def two_grid_solve(big: sp.csr_matrix, rhs: np.ndarray, blocks: np.ndarray, shape, tol, maxiter) -> np.ndarray:
    """One PCG solve with :func:`two_grid_solver` (coarse-grid initial guess)."""
    return two_grid_solver(big, blocks, shape)(rhs, None, tol, maxiter)
