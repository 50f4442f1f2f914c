"""Linear state-feedback design: python-control's ``lqr`` and ``acker`` on NumPy/SciPy alone.

``import control`` costs about 2 s of CPU (it loads matplotlib's pyplot), which every loop
process, ``scooterdeck`` command and console start paid only to call these two functions
while building a pipeline. They are the same computations python-control does without
slycot (its default here): ``lqr`` solves the continuous algebraic Riccati equation with
SciPy's ``solve_continuous_are`` and returns K = R^-1 B^T X (``control.care``, method
"scipy"); ``acker`` is Ackermann's formula K = e_n^T C^-1 p(A), with C the controllability
matrix and p the desired characteristic polynomial (``control.place_acker``).
tests/core/control/test_linear.py checks both against python-control.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from core.control.balance import FloatArray


def lqr(
    A: FloatArray, B: FloatArray, Q: FloatArray, R: FloatArray
) -> tuple[FloatArray, FloatArray, NDArray[np.complex128]]:
    """(K, X, E) of the LQR for dx/dt = A x + B u, cost x^T Q x + u^T R u: u = -K x.

    X solves the Riccati equation, E are the closed-loop eigenvalues eig(A - B K); as
    ``control.lqr(A, B, Q, R)``. Raises ValueError on shapes that do not fit or a Q or R
    that is not symmetric.
    """
    A, B, Q, R = (np.atleast_2d(np.asarray(m, dtype=np.float64)) for m in (A, B, Q, R))
    n, m = A.shape[0], B.shape[1]
    for name, mat, shape in (("A", A, (n, n)), ("B", B, (n, m)), ("Q", Q, (n, n)), ("R", R, (m, m))):
        if mat.shape != shape:
            raise ValueError(f"lqr: {name} is {mat.shape}, expected {shape}")
    for name, mat in (("Q", Q), ("R", R)):
        if not np.allclose(mat, mat.T):
            raise ValueError(f"lqr: {name} is not symmetric")
    X: FloatArray = scipy.linalg.solve_continuous_are(A, B, Q, R)
    K = np.asarray(np.linalg.solve(R, B.T @ X), dtype=np.float64)
    E = np.linalg.eigvals(A - B @ K).astype(np.complex128)
    return K, X, E


def acker(A: FloatArray, B: FloatArray, poles: Sequence[complex]) -> FloatArray:
    """K (n,) with eig(A - B K) = poles for a single-input (A, B), by Ackermann's formula.

    As ``control.acker``; raises ValueError when (A, B) is not controllable.
    """
    A = np.atleast_2d(np.asarray(A, dtype=np.float64))
    B = np.asarray(B, dtype=np.float64).reshape(A.shape[0], -1)
    n = A.shape[0]
    ctrb = np.hstack([np.linalg.matrix_power(A, i) @ B for i in range(n)])
    if np.linalg.matrix_rank(ctrb) != n:
        raise ValueError("System not reachable; pole placement invalid")
    p = np.real(np.poly(poles))
    pmat = sum((p[n - i] * np.linalg.matrix_power(A, i) for i in range(n + 1)), np.zeros((n, n)))
    K: FloatArray = np.linalg.solve(ctrb, pmat)[-1, :]
    return K
