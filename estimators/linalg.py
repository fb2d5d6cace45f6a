"""Small dense matrices as nested lists of batched scalars, with structural zeros skipped.

A filter's matrices are tiny (6x6, 4x4) and there are many of them (one per track), so
batched matrix kernels spend their time on per-matrix overhead. Here a matrix is a list of
rows, each entry either a tensor of shape ``[*B]`` (one number per track) or a Python
number that is the same for every track. Products skip the entries that are exactly 0 and
pass through those that are 1, so the structure of ``F``, ``Q`` and ``H = [I₄ 0]`` costs
nothing, and every operation is elementwise over the tracks: fast in eager mode and fused
into one loop by ``torch.compile``.

Example:
    >>> import torch
    >>> dt = torch.tensor([0.1, 0.2])
    >>> F = [[1, dt], [0, 1]]
    >>> P = unpack(torch.eye(2).expand(2, 2, 2))
    >>> pack(sandwich(F, P), like=dt)[1]
    tensor([[1.0400, 0.2000],
            [0.2000, 1.0000]])
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor

Entry = Tensor | float
Matrix = list[list[Entry]]
Vector = list[Entry]


def _is(value, constant: float) -> bool:
    # Concrete types: isinstance against the numbers ABC costs several times more, and the
    # unrolled algebra asks this millions of times per sequence.
    return isinstance(value, (float, int)) and value == constant


def mul(a: Entry, b: Entry) -> Entry:
    if _is(a, 0) or _is(b, 0):
        return 0.0
    if _is(a, 1):
        return b
    if _is(b, 1):
        return a
    return a * b


def add(a: Entry, b: Entry) -> Entry:
    if _is(a, 0):
        return b
    if _is(b, 0):
        return a
    return a + b


def sub(a: Entry, b: Entry) -> Entry:
    if _is(b, 0):
        return a
    if _is(a, 0):
        return -b
    return a - b


def dot(a: Vector, b: Vector) -> Entry:
    total: Entry = 0.0
    for x, y in zip(a, b):
        total = add(total, mul(x, y))
    return total


def matvec(A: Matrix, x: Vector) -> Vector:
    return [dot(row, x) for row in A]


def matmul(A: Matrix, B: Matrix) -> Matrix:
    columns = list(zip(*B))
    return [[dot(row, col) for col in columns] for row in A]


def madd(A: Matrix, B: Matrix) -> Matrix:
    return [[add(a, b) for a, b in zip(ra, rb)] for ra, rb in zip(A, B)]


def sandwich(A: Matrix, P: Matrix) -> Matrix:
    """``A P Aᵀ`` for symmetric ``P``: the upper triangle computed, mirrored exactly."""
    AP = matmul(A, P)
    n = len(A)
    out: Matrix = [[0.0] * n for _ in range(n)]
    for i in range(n):
        for j in range(i, n):
            out[i][j] = out[j][i] = dot(AP[i], A[j])
    return out


def cholesky(S: Matrix) -> Matrix:
    """Lower-triangular ``L`` with ``L Lᵀ = S`` (no pivoting; ``S`` symmetric positive definite).

    A non-positive pivot gives NaN, as ``torch.linalg.cholesky_ex`` would report an error.
    """
    n = len(S)
    L: Matrix = [[0.0] * n for _ in range(n)]
    for j in range(n):
        pivot = S[j][j]
        for k in range(j):
            pivot = sub(pivot, mul(L[j][k], L[j][k]))
        L[j][j] = torch.sqrt(pivot)
        inverse = 1.0 / L[j][j]
        for i in range(j + 1, n):
            total = S[i][j]
            for k in range(j):
                total = sub(total, mul(L[i][k], L[j][k]))
            L[i][j] = mul(total, inverse)
    return L


def is_positive_definite(matrix: Tensor) -> Tensor:
    """``[*B, n, n] -> [*B]`` bool: the unrolled Cholesky succeeds (every pivot positive)."""
    L = cholesky(unpack(matrix))
    ok = torch.ones(matrix.shape[:-2], dtype=torch.bool, device=matrix.device)
    for i in range(len(L)):
        ok = ok & (L[i][i] > 0)  # NaN (a negative pivot's sqrt) compares False
    return ok


def solve_lower(L: Matrix, b: Vector) -> Vector:
    """``L⁻¹ b`` by forward substitution."""
    y: Vector = []
    for i, row in enumerate(L):
        total = b[i]
        for k in range(i):
            total = sub(total, mul(row[k], y[k]))
        y.append(total / row[i])
    return y


def solve_lower_transposed(L: Matrix, y: Vector) -> Vector:
    """``L⁻ᵀ y`` by back substitution."""
    n = len(L)
    x: Vector = [0.0] * n
    for i in reversed(range(n)):
        total = y[i]
        for k in range(i + 1, n):
            total = sub(total, mul(L[k][i], x[k]))
        x[i] = total / L[i][i]
    return x


def cholesky_solve(L: Matrix, b: Vector) -> Vector:
    """``S⁻¹ b`` given ``S = L Lᵀ``: two triangular solves, no inverse."""
    return solve_lower_transposed(L, solve_lower(L, b))


class Unfactorable(RuntimeError):
    """A covariance a fast path needed to factorise was not positive definite: the estimator
    redoes the work on its reference step, which repairs such tracks in float64."""


def select(value: Tensor, index: Tensor) -> Tensor:
    """``value[..., index[...], ...]``: one entry of dim ``index.ndim`` per leading position,
    ``[*L, P, *rest] -> [*L, *rest]``. A gather over explicit expands (``take_along_dim``'s
    broadcast fixes the batch size under ``torch.export``)."""
    lead = index.ndim
    expanded = index.reshape(*index.shape, *[1] * (value.ndim - lead)).expand(*index.shape, 1, *value.shape[lead + 1:])
    return value.gather(lead, expanded).squeeze(lead)


def symmetrise(matrix: Tensor) -> Tensor:
    """``(M + Mᵀ) / 2`` of a dense ``[*B, n, n]`` tensor."""
    return 0.5 * (matrix + matrix.mT)


def where(condition: Tensor, a, b):
    """Entrywise ``torch.where`` over a vector or matrix (nested lists)."""
    if isinstance(a, list):
        return [where(condition, x, y) for x, y in zip(a, b)]
    return torch.where(condition, a, b)


def unpack(t: Tensor) -> Matrix:
    """``[*B, n, m]`` -> matrix of contiguous ``[*B]`` entries (one copy, tracks innermost)."""
    rows, cols = t.shape[-2:]
    flat = unpack_vector(t.flatten(-2))
    return [flat[i * cols : (i + 1) * cols] for i in range(rows)]


def unpack_vector(t: Tensor) -> Vector:
    """``[*B, n]`` -> vector of contiguous ``[*B]`` entries (one copy, tracks innermost)."""
    return list(t.movedim(-1, 0).contiguous().unbind(0))


def pack(entries, like: Tensor) -> Tensor:
    """Nested lists back to a tensor ``[*B, n]`` or ``[*B, n, m]``; constants and smaller
    entries broadcast to the common shape of the entries and ``like``."""
    nested = isinstance(entries[0], list)
    flat = [e for row in entries for e in row] if nested else list(entries)
    tensors = {i: e for i, e in enumerate(flat) if isinstance(e, Tensor)}
    shape = torch.broadcast_shapes(like.shape, *(e.shape for e in tensors.values()))
    dtype = functools.reduce(torch.promote_types, (e.dtype for e in tensors.values()), like.dtype)
    # The constants in one copy, then the tensor entries written in (differentiable):
    # a model's F or Q is mostly constants, and one stack of 36 expanded entries costs
    # several times more.
    constants = torch.tensor([0.0 if i in tensors else float(e) for i, e in enumerate(flat)], dtype=dtype, device=like.device)
    out = constants.expand(*shape, len(flat)).clone()
    for i, e in tensors.items():
        out[..., i] = e
    return out.unflatten(-1, (len(entries), len(entries[0]))) if nested else out


def point_information(z: Tensor, R: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """A step's points in information form: ``Σ R⁻¹ [*B, 4, 4]``, ``Σ R⁻¹ z [*B, 4]`` over the
    real points (0 where none) and where any point was real."""
    eye = torch.eye(R.shape[-1], dtype=R.dtype, device=R.device)
    information = torch.linalg.inv(torch.where(mask[..., None, None], R, eye)) * mask[..., None, None]
    return information.sum(-3), (information @ z.unsqueeze(-1)).sum(-3).squeeze(-1), mask.any(-1)


def fused_measurement(z: Tensor, R: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The information-weighted fusion of a step's points: ``z̄ [*B, 4]``, ``R̄ [*B, 4, 4]`` and
    where any point was real. One linear update with them equals the sequential updates."""
    information, vector, any_point = point_information(z, R, mask)
    eye = torch.eye(R.shape[-1], dtype=R.dtype, device=R.device)
    fused_cov = torch.linalg.inv(torch.where(any_point[..., None, None], information, eye))
    fused_z = (fused_cov @ vector.unsqueeze(-1)).squeeze(-1)
    return fused_z, 0.5 * (fused_cov + fused_cov.mT), any_point
