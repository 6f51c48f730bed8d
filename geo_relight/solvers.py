"""Solver plumbing of the §3.2 energy: conjugate gradients, a two-grid preconditioner, threads.

Nothing here knows the energy: :func:`two_grid_solver` solves any SPD system
whose unknowns are interleaved 3 per pixel (``x[3 p + j]``), given its 3x3
diagonal blocks, either assembled (:func:`interleave3`) or as the operator of
its three blocks (:class:`Interleaved3`, what the intrinsic stage uses: no
assembly); :class:`RowSplitMatrix` multiplies a CSR matrix on a thread
pool; :func:`pool` is the process-wide pool (recreated after ``fork``) that
:func:`geo_relight.intrinsic.decompose` also uses to run the light fit beside
the assembly.

Why by hand: scipy's sparse product is single-threaded and pyamg's smoothed
aggregation was slower on these systems (measurements in
:func:`geo_relight.intrinsic.decompose`); the CG iteration itself is scipy's.
"""

from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import cg as _scipy_cg

__all__ = ["cg", "n_threads", "pool", "row_slices", "in_parallel", "RowSplitMatrix", "Interleaved3", "interleave3",
           "plus_diagonal", "aggregation_matrix", "split_blocks", "two_grid_solver", "grid_multigrid"]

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
_COARSE_SINGLE = True  # the coarse LU in float32: half the memory, same iterations (a preconditioner)
_CHUNK = 1 << 19  # entries per piece of interleave3 (its int64 temporaries: ~6 x 4 MB at a time)


def n_threads() -> int:
    """``GEO_RELIGHT_THREADS``, else the CPUs this process may run on; at most 4 (the products are memory-bound)."""
    from .threads import n_threads as _library_threads

    return _library_threads(cap=4)


def pool():
    """The process-wide thread pool (:func:`geo_relight.threads.pool`)."""
    from .threads import pool as _pool

    return _pool()


def row_slices(n_rows: int, parts: int) -> list[slice]:
    bounds = np.linspace(0, n_rows, parts + 1).astype(int)
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:], strict=True) if b > a]


def in_parallel(fn, items) -> None:
    """Run ``fn(item)`` for every item, the first on this thread, the rest on the pool (:mod:`geo_relight.threads`)."""
    from .threads import in_parallel as _in_parallel

    _in_parallel(fn, items)


class RowSplitMatrix:
    """``A @ x`` of a CSR matrix with its row blocks multiplied on a thread pool.

    Written by hand because scipy's sparse product is single-threaded. Its C kernel
    releases the GIL, so row blocks run in parallel (921k unknowns on 2 cores: 26 ->
    16 ms per product). The result is bit-identical to ``A @ x``, because every row is
    computed exactly as before.
    """

    def __init__(self, a: sp.csr_matrix, parts: int, dtype=None):
        dtype = a.dtype if dtype is None else np.dtype(dtype)
        self.shape, self.dtype = a.shape, dtype
        self._parts = [(sl, _row_block(a, sl, dtype)) for sl in row_slices(a.shape[0], parts)]

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        out = np.empty(self.shape[0], dtype=np.result_type(self.dtype, x.dtype))

        def part(item):
            sl, block = item
            out[sl] = block @ x

        in_parallel(part, self._parts)
        return out


def _row_block(a: sp.csr_matrix, sl: slice, dtype) -> sp.csr_matrix:
    """Rows ``sl`` of a CSR matrix: views of its arrays when the dtype matches (no copy), else a cast copy."""
    s, e = int(a.indptr[sl.start]), int(a.indptr[sl.stop])
    data = a.data[s:e] if a.data.dtype == dtype else a.data[s:e].astype(dtype)
    block = sp.csr_matrix((data, a.indices[s:e], a.indptr[sl.start:sl.stop + 1] - s),
                          shape=(sl.stop - sl.start, a.shape[1]), copy=False)
    block.has_sorted_indices = a.has_sorted_indices
    return block


def plus_diagonal(m, d, *, inplace: bool = False) -> sp.csr_matrix:
    """``m + diag(d)`` for a CSR matrix, added into its stored diagonal entries.

    The same values as scipy's ``m + sp.diags(d)`` (each diagonal entry is one
    addition either way), without its general sparse merge, which costs as
    much as a product on the intrinsic and depth systems (0.3-0.4 s per stage at
    640x480). Falls back to the merge when some diagonal entry is not stored.
    ``inplace=True`` adds into ``m``'s own values (for a temporary such as
    ``lambda * L``) when ``m`` is a canonical float64 CSR matrix.
    """
    n = m.shape[0]
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"plus_diagonal needs a square matrix, got {m.shape}")
    d = np.broadcast_to(np.asarray(d, dtype=np.float64), (n,))
    if not (sp.isspmatrix_csr(m) or isinstance(m, sp.csr_array)) or not m.has_canonical_format:
        m, inplace = sp.csr_matrix(m, copy=True), True
        m.sum_duplicates()
    rows = np.repeat(np.arange(n), np.diff(m.indptr))
    pos = np.flatnonzero(m.indices == rows)
    if pos.size != n:
        return (m + sp.diags(d)).tocsr()
    out = m if inplace and m.dtype == np.float64 else m.astype(np.result_type(m.dtype, np.float64), copy=True)
    out.data[pos] += d
    return out


def interleave3(mats, coupling: np.ndarray, dtype=np.float64):
    """The (3n, 3n) CSR matrix with ``mats[j]`` on unknowns ``3 p + j`` and ``coupling`` between a pixel's three.

    Entry ``(3 p + i, 3 q + i)`` is ``mats[i][p, q]``, entry ``(3 p + i, 3 p + j)``
    for ``i != j`` is ``coupling[p]``: the matrix
    ``sum_j kron(mats[j], e_j e_j^T) + kron(diag(coupling), 1 1^T - I)`` entry
    for entry, written straight into its CSR arrays (rows sorted), one block
    at a time (the Kronecker products and their sums held several copies of
    the matrix at once). ``dtype`` is that of the values. The intrinsic
    system itself is never assembled (:class:`Interleaved3`); this builds
    its small Galerkin matrix (:meth:`Interleaved3.galerkin`).
    """
    mats = [sp.csr_matrix(m_) for m_ in mats]
    n = mats[0].shape[0]
    c = np.asarray(coupling, dtype=np.float64)
    if len(mats) != 3 or any(m_.shape != (n, n) for m_ in mats) or c.shape != (n,):
        raise ValueError("interleave3 needs three (n, n) matrices and an (n,) coupling")
    for m_ in mats:
        if not m_.has_canonical_format:
            m_.sum_duplicates()
    pix = np.arange(n, dtype=np.int64)
    rl = np.stack([np.diff(m_.indptr) for m_ in mats], 1)  # (n, 3)
    indptr = np.zeros(3 * n + 1, dtype=np.int64)
    np.cumsum((rl + 2).ravel(), out=indptr[1:])
    nnz = int(indptr[-1])
    idx = np.int32 if nnz < 2**31 and 3 * n < 2**31 else np.int64
    indices = np.empty(nnz, dtype=idx)
    data = np.empty(nnz, dtype=dtype)
    for j, m_ in enumerate(mats):
        lower = np.zeros(n, dtype=np.int64)  # entries left of the pixel's own 3x3 block
        has_diag = np.zeros(n, dtype=bool)
        step = max(1, _CHUNK // max(1, int(rl[:, j].mean())))  # _CHUNK entries at a time: bounded temporaries
        for r0 in range(0, n, step):
            r1 = min(n, r0 + step)
            e0, e1 = int(m_.indptr[r0]), int(m_.indptr[r1])
            row = np.repeat(pix[r0:r1], rl[r0:r1, j])
            col = m_.indices[e0:e1].astype(np.int64)
            lower[r0:r1] = np.bincount(row[col < row] - r0, minlength=r1 - r0)
            has_diag[r0:r1] = np.bincount(row[col == row] - r0, minlength=r1 - r0) > 0
            # slot of an entry: its rank in the row, shifted past the couplings that sort before it
            dest = (indptr[3 * row + j] + (np.arange(e0, e1) - m_.indptr[row])
                    + np.where(col > row, 2, np.where(col == row, j, 0)))
            indices[dest] = 3 * col + j
            data[dest] = m_.data[e0:e1]
        for i in range(3):
            if i != j:
                slot = indptr[3 * pix + j] + lower + (i if i < j else i - 1 + has_diag)
                indices[slot] = 3 * pix + i
                data[slot] = c
    out = sp.csr_matrix((data, indices, indptr.astype(idx)), shape=(3 * n, 3 * n))
    out.has_sorted_indices = True
    return out


class Interleaved3:
    """The matrix of :func:`interleave3` as an operator: its three blocks and the coupling, never assembled.

    ``(A @ x)[3 p + j] = (mats[j] @ x_j)[p] + coupling[p] sum_{i != j} x[3 p + i]``
    with ``x_j = x[j::3]``: the same (3n, 3n) matrix as
    ``interleave3(mats, coupling)``, multiplied without building its CSR
    arrays (at 640x480 the intrinsic system's 10 M entries took 1.2-1.9 s to
    interleave, more than a third of its assembly) and with the three
    products on row blocks of a thread pool. Values are kept in ``dtype``
    (float32: the solver iterates in float32); the result equals the
    assembled matrix's product up to the order of the float32 sums.

    Parameters
    ----------
    mats : sequence of three (n, n) sparse matrices
    coupling : (n,) float
    parts : int, optional
        Row blocks per matrix (default :func:`n_threads`).
    dtype : numpy dtype
    """

    def __init__(self, mats, coupling: np.ndarray, parts: int | None = None, dtype=np.float32):
        mats = [sp.csr_matrix(m_) for m_ in mats]
        n = mats[0].shape[0]
        c = np.asarray(coupling, dtype=np.float64)
        if len(mats) != 3 or any(m_.shape != (n, n) for m_ in mats) or c.shape != (n,):
            raise ValueError("Interleaved3 needs three (n, n) matrices and an (n,) coupling")
        self.n, self.dtype = n, np.dtype(dtype)
        self.shape = (3 * n, 3 * n)
        self.coupling = c.astype(self.dtype)
        self._parts_per = n_threads() if parts is None else max(1, int(parts))
        self.mats = [m_.astype(self.dtype) for m_ in mats]
        self._split()

    def _split(self):
        self._parts = [(j, sl, _row_block(m_, sl, self.dtype))
                       for j, m_ in enumerate(self.mats) for sl in row_slices(self.n, self._parts_per)]

    def add_diagonal(self, j: int, d: np.ndarray) -> None:
        """``mats[j] += diag(d)`` (a term that arrives after the assembly, e.g. the shadow prior)."""
        self.mats[j] = (self.mats[j] + sp.diags(np.asarray(d, dtype=np.float64))).astype(self.dtype).tocsr()
        self._split()

    def matvec_planar(self, x: np.ndarray) -> np.ndarray:
        """The product on planar vectors ``[x_0, x_1, x_2]`` (each (n,), contiguous): what the solver iterates on."""
        n = self.n
        x3 = np.asarray(x).reshape(3, n)
        out = np.empty((3, n), dtype=np.result_type(self.dtype, x3.dtype))
        c = self.coupling
        c_total = c * (x3[0] + x3[1] + x3[2])

        def part(item):
            j, sl, block = item
            o = out[j, sl]
            o[:] = block @ x3[j]
            o += c_total[sl]
            o -= c[sl] * x3[j, sl]

        in_parallel(part, self._parts)
        return out.ravel()

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        """The product on interleaved vectors (``x[3 p + j]``), as :func:`interleave3`'s matrix."""
        x = np.asarray(x)
        return self.matvec_planar(np.ascontiguousarray(x.reshape(self.n, 3).T).ravel()).reshape(3, self.n).T.ravel()

    def galerkin(self, aggregates: np.ndarray, n_coarse: int, dtype=None) -> sp.csr_matrix:
        """``P^T A P`` for ``P = kron(Q, I_3)``, ``Q`` the (n, n_coarse) 0/1 map of pixels to ``aggregates``.

        ``P^T A P = interleave3([Q^T mats[j] Q], Q^T coupling)``, because ``Q^T diag(c) Q`` is the
        diagonal of the aggregates' summed couplings.
        """
        return self.galerkin_and_prolonged(aggregates, n_coarse, dtype)[0]

    def galerkin_and_prolonged(self, aggregates: np.ndarray, n_coarse: int, dtype=None):
        """:meth:`galerkin` and the three ``mats[j] @ Q`` it is made of, ``(n, n_coarse)`` CSR each.

        ``A P e`` is then ``mats[j] Q e_j + coupling * sum_{i != j} (Q e)_i`` per block ``j``: the
        two-grid cycle updates ``A x`` after its coarse correction with these (a third to a sixth
        of the fine blocks' nonzeros) instead of a second product with ``A``.
        """
        dtype = self.dtype if dtype is None else np.dtype(dtype)
        q = aggregation_matrix(aggregates, n_coarse, dtype)
        qt = q.T.tocsr()
        mq = [(m_.astype(dtype, copy=False) @ q).tocsr() for m_ in self.mats]
        coarse = [(qt @ m_).tocsr() for m_ in mq]
        c_sum = np.bincount(aggregates, weights=self.coupling.astype(np.float64), minlength=n_coarse)
        return interleave3(coarse, c_sum, dtype=dtype), mq


def aggregation_matrix(aggregates: np.ndarray, n_coarse: int, dtype=np.float64) -> sp.csr_matrix:
    """The (n, n_coarse) 0/1 CSR matrix ``Q[p, aggregates[p]] = 1``, written straight into its arrays."""
    aggregates = np.asarray(aggregates)
    n = aggregates.size
    return sp.csr_matrix((np.ones(n, dtype=dtype), aggregates.astype(np.int32), np.arange(n + 1, dtype=np.int32)),
                         shape=(n, n_coarse))


def split_blocks(strong_x: np.ndarray, strong_y: np.ndarray, factor: int) -> tuple[int, np.ndarray]:
    """Aggregates of a pixel grid: ``factor x factor`` blocks split into the components of their strong links.

    ``strong_x`` (H, W - 1) and ``strong_y`` (H - 1, W) mark the strong couplings of each pixel to its
    right and lower neighbour; a link counts only inside one block, so that no aggregate straddles an
    edge of the image where the couplings are weak. Returns ``(n_aggregates, label per pixel (H W,))``
    (scipy's ``connected_components``). Used by the two-grid cycles of LIME
    (:func:`geo_relight.baselines.lime_two_grid_solve`) and of refine's rho solve.
    """
    from scipy.sparse.csgraph import connected_components

    h, w = strong_x.shape[0], strong_y.shape[1]
    n = h * w
    block = (np.arange(h)[:, None] // factor) * (-(-w // factor)) + np.arange(w)[None, :] // factor
    sx = strong_x & (block[:, :-1] == block[:, 1:])
    sy = strong_y & (block[:-1] == block[1:])
    pix = np.arange(n).reshape(h, w)
    g = sp.csr_matrix((np.ones(int(sx.sum() + sy.sum()), np.int8),
                       (np.concatenate([pix[:, :-1][sx], pix[:-1][sy]]),
                        np.concatenate([pix[:, 1:][sx], pix[1:][sy]]))), shape=(n, n))
    return connected_components(g, directed=False)


def _inverse_3x3(b: np.ndarray) -> np.ndarray:
    """Inverses of (n, 3, 3) matrices by the adjugate over the determinant.

    By hand because ``numpy.linalg.inv`` loops LAPACK over the stack: 0.3 s for the
    307k blocks of a 640x480 frame, about ten times this vectorised formula. The
    blocks it serves (the two-grid smoother's diagonal blocks) are SPD and diagonally
    dominant, so the determinant is far from 0.
    """
    a00, a01, a02 = b[:, 0, 0], b[:, 0, 1], b[:, 0, 2]
    a10, a11, a12 = b[:, 1, 0], b[:, 1, 1], b[:, 1, 2]
    a20, a21, a22 = b[:, 2, 0], b[:, 2, 1], b[:, 2, 2]
    out = np.empty_like(b)
    out[:, 0, 0] = a11 * a22 - a12 * a21
    out[:, 1, 0] = a12 * a20 - a10 * a22
    out[:, 2, 0] = a10 * a21 - a11 * a20
    out[:, 0, 1] = a02 * a21 - a01 * a22
    out[:, 1, 1] = a00 * a22 - a02 * a20
    out[:, 2, 1] = a01 * a20 - a00 * a21
    out[:, 0, 2] = a01 * a12 - a02 * a11
    out[:, 1, 2] = a02 * a10 - a00 * a12
    out[:, 2, 2] = a00 * a11 - a01 * a10
    det = a00 * out[:, 0, 0] + a01 * out[:, 1, 0] + a02 * out[:, 2, 0]
    out /= det[:, None, None]
    return out


def two_grid_solver(big: Interleaved3, blocks: np.ndarray, shape):
    """PCG solver of the interleaved gray system, two-grid preconditioned.

    Preconditioner: symmetric two-grid cycle (damped 3x3 block-Jacobi pre- and
    post-smoothing around an exact coarse correction). The coarse space holds
    fields constant on ``f x f`` pixel blocks (piecewise-constant aggregation,
    one aggregate per block and unknown); its Galerkin operator ``P^T A P`` is
    factorised once with SuperLU. ``f`` keeps the coarse grid under ~20k pixels.
    After the coarse correction ``x += P e`` the cycle updates ``A x`` by
    ``A P e`` (:meth:`Interleaved3.galerkin_and_prolonged`: the blocks times
    the aggregation, a third to a sixth of their nonzeros) instead of
    multiplying by ``A`` again: two products with ``A`` per CG iteration, not
    three, with the same iterates up to float32 rounding.

    Parameters
    ----------
    big : Interleaved3
        The system's operator (its three blocks and their coupling).
    blocks : (n, 3, 3) float
        Each pixel's 3x3 diagonal block of the matrix.
    shape : (H, W)
        The pixel grid (``n = H W``).

    Returns a function ``solve(rhs, x0=None, tol, maxiter)`` on interleaved
    vectors (``x[3 p + j]``) that reuses the factorisation, so the outer SH
    iterations of :func:`geo_relight.intrinsic.decompose` (same matrix, new
    right-hand side) pay the setup once. CG itself iterates on planar vectors
    (``x_0, x_1, x_2``): contiguous products, no gathers.
    """
    import scipy.sparse.linalg as sla

    if not isinstance(big, Interleaved3):
        raise TypeError(f"two_grid_solver: big must be an Interleaved3 operator, got {type(big).__name__}")
    h, w = shape
    n = h * w
    f = max(2, int(np.ceil(np.sqrt(n / _COARSE_PIXELS))))
    hc, wcn = -(-h // f), -(-w // f)
    agg_idx = ((np.arange(h)[:, None] // f) * wcn + (np.arange(w)[None, :] // f)).ravel()
    # planar fine unknowns j n + p -> interleaved coarse unknowns 3 agg(p) + j
    nc = hc * wcn
    lu_dtype = np.float32 if _COARSE_SINGLE else np.float64
    # P^T: P's rows j n + p hold one 1 each, at column 3 agg(p) + j (the prolongation itself is a gather)
    pt = aggregation_matrix((3 * agg_idx[None, :] + np.arange(3)[:, None]).ravel(), 3 * nc, np.float32).T.tocsr()
    ac, mq = big.galerkin_and_prolonged(agg_idx, nc, lu_dtype)
    ac = ac.tocsc()
    lu = sla.splu(ac, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
    log.debug("two-grid: coarse %d unknowns, %d nonzeros, LU %d + %d", ac.shape[0], ac.nnz, lu.L.nnz, lu.U.nnz)
    mq = [m_.astype(np.float32, copy=False) for m_ in mq]
    coupling = big.coupling.astype(np.float32, copy=False)
    # damped 3x3 block-Jacobi as (3, 3, n): the smoothing is nine contiguous multiply-adds (3x faster
    # than an einsum over (n, 3, 3)). The iterations run in float32 (memory-bound products, rtol >=
    # 1e-5), and so does the coarse factorisation (a preconditioner: same iteration counts, half the
    # memory).
    binv = np.ascontiguousarray((0.6 * _inverse_3x3(blocks)).astype(np.float32).transpose(1, 2, 0))
    matvec = big.matvec_planar
    pixel_slices = row_slices(n, n_threads())

    def smooth(r):
        r3, out = r.reshape(3, n), np.empty((3, n), np.float32)

        def part(sl):
            tmp = np.empty(sl.stop - sl.start, np.float32)
            for i in range(3):
                o = out[i, sl]
                np.multiply(binv[i, 0, sl], r3[0, sl], out=o)
                for j in (1, 2):
                    np.multiply(binv[i, j, sl], r3[j, sl], out=tmp)
                    o += tmp

        in_parallel(part, pixel_slices)
        return out.ravel()

    def prolong(e):  # P e on planar vectors: each pixel takes its aggregate's three values
        return np.ascontiguousarray(e.reshape(nc, 3)[agg_idx].T)  # (3, n)

    def coarse_solve(r):
        return lu.solve((pt @ r).astype(lu_dtype)).astype(np.float32)

    def cycle(r):
        x = smooth(r)
        ax = matvec(x)
        e = coarse_solve(r - ax)
        pe = prolong(e)
        x += pe.ravel()
        # A x after the correction: A x_s + A P e, with A P e from the blocks' M_j Q (no second product with A)
        ax3, e3, pe_total = ax.reshape(3, n), e.reshape(nc, 3), pe[0] + pe[1] + pe[2]

        def part(j):
            ax3[j] += mq[j] @ np.ascontiguousarray(e3[:, j])
            ax3[j] += coupling * (pe_total - pe[j])

        in_parallel(part, range(3))
        x += smooth(r - ax)
        return x

    m = sla.LinearOperator((3 * n, 3 * n), matvec=cycle, dtype=np.float32)
    a_op = sla.LinearOperator((3 * n, 3 * n), matvec=matvec, dtype=np.float32)

    def planar(v):  # interleaved -> planar
        return np.ascontiguousarray(np.asarray(v, dtype=np.float32).reshape(n, 3).T).ravel()

    def solve(rhs, x0=None, tol=3e-4, maxiter=400, what="gray system"):
        rhs = planar(rhs)
        x0 = prolong(coarse_solve(rhs)).ravel() if x0 is None else planar(x0)
        x = cg(a_op, rhs, x0, m, tol, maxiter, what).astype(np.float64)
        return x.reshape(3, n).T.ravel()

    return solve


def _bilinear_1d(n: int) -> sp.csr_matrix:
    """(n, n // 2 + 1) linear interpolation from every other sample (the last coarse node may lie past the end)."""
    nc = n // 2 + 1
    x = np.arange(n) / 2.0
    i0 = np.minimum(np.floor(x).astype(np.int64), nc - 2)
    t = x - i0
    rows = np.concatenate([np.arange(n), np.arange(n)])
    m = sp.csr_matrix((np.concatenate([1.0 - t, t]), (rows, np.concatenate([i0, i0 + 1]))), shape=(n, nc))
    m.eliminate_zeros()
    return m


def _jacobi_radius(a: sp.csr_matrix, diag: np.ndarray, n_iter: int = 12) -> float:
    """Spectral radius of ``D^-1 A`` by power iteration (overestimated by 5 %: a smoother must not amplify)."""
    x = np.random.default_rng(0).standard_normal(a.shape[0])
    rho = 1.0
    for _ in range(n_iter):
        y = (a @ x) / diag
        rho = float(np.linalg.norm(y) / max(np.linalg.norm(x), 1e-300))
        x = y / max(np.linalg.norm(y), 1e-300)
    return 1.05 * rho


def grid_multigrid(a: sp.csr_matrix, shape, *, coarse_pixels: int = 20000, sweeps: int = 2):
    """V-cycle preconditioner of an SPD system with one unknown per pixel of an (H, W) grid (row-major).

    Levels: bilinear interpolation ``P`` from every other row and column,
    Galerkin operators ``P^T A P``, down to at most ``coarse_pixels``
    unknowns, factorised there with SuperLU. Smoother: ``sweeps`` damped
    Jacobi steps before and after the coarse correction (symmetric, so the
    cycle is an SPD preconditioner for CG), damping ``1.6 / rho(D^-1 A)``
    (power iteration), which damps the upper three quarters of the
    spectrum; a fixed 0.6 is unstable on a biharmonic stencil, whose
    ``rho(D^-1 A)`` is about 3.2. The cycles run in float32, with the
    fine-level products threaded (:class:`RowSplitMatrix`).

    Built for the §3.1 depth system (data + fidelity + biharmonic
    smoothness: Jacobi-CG iterations there grow ~4x per doubling of the
    grid); the hierarchy of one matrix stays a good preconditioner for a
    matrix of the same structure with other weights (the next Gauss-Newton
    step), so build it once. Why by hand: pyamg's smoothed aggregation
    took longer to set up (1.4-1.6 s at 640x480) than the whole Jacobi-CG
    solve, and needed 11-35 iterations as well (notes/speed.md).

    Returns
    -------
    scipy.sparse.linalg.LinearOperator
        ``M`` with ``M @ r`` one V-cycle (float32).
    """
    import scipy.sparse.linalg as sla

    h, w = (int(v) for v in shape)
    a = sp.csr_matrix(a, dtype=np.float64)
    if a.shape != (h * w, h * w):
        raise ValueError(f"grid_multigrid: matrix {a.shape} does not match the grid {h}x{w}")
    threads = n_threads()
    levels = []
    while h * w > coarse_pixels and min(h, w) > 4:
        diag = a.diagonal()
        omega = 1.6 / _jacobi_radius(a, diag)
        p = sp.kron(_bilinear_1d(h), _bilinear_1d(w), format="csr")
        pt = p.T.tocsr()
        a_next = (pt @ (a @ p)).tocsr()
        op = RowSplitMatrix(a, threads, np.float32) if not levels else a.astype(np.float32)
        levels.append((op, (omega / diag).astype(np.float32), p.astype(np.float32), pt.astype(np.float32)))
        a, h, w = a_next, h // 2 + 1, w // 2 + 1
    lu = sla.splu(a.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
    log.debug("grid multigrid: %d levels, coarse %d unknowns", len(levels), a.shape[0])

    def vcycle(r, k=0):
        if k == len(levels):
            return lu.solve(r.astype(np.float64)).astype(np.float32)
        op, dinv, p, pt = levels[k]
        x = dinv * r
        for _ in range(sweeps - 1):
            x += dinv * (r - op @ x)
        x += p @ vcycle(pt @ (r - op @ x), k + 1)
        for _ in range(sweeps):
            x += dinv * (r - op @ x)
        return x

    n = levels[0][1].size if levels else a.shape[0]
    return sla.LinearOperator((n, n), matvec=lambda r: vcycle(np.asarray(r, np.float32).ravel()), dtype=np.float32)
