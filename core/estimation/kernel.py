"""Compiled kernels of the estimators: numba's ``njit`` with an on-disk cache, typed for mypy.

A step of the e-scooter EKF is a few hundred floating-point operations on 7 x 7
matrices; as ~25 numpy calls it cost ~70 µs of call overhead, compiled it is a few
microseconds. The segway's pitch filter (3 states) took ~14 µs in Python floats, ~3
compiled. ``compiled`` is ``numba.njit(cache=True)``:

- The first call of a kernel in a process compiles it (all of ``escooter_kf``'s kernels
  together: ~3-5 s of CPU) unless numba's cache has it: the machine code is written to
  ``__pycache__`` beside the module (or numba's user-wide cache directory where that is
  not writable, or ``NUMBA_CACHE_DIR``) and loaded by every later process, ~0.1 s, plus
  ~0.4 s to import numba. A change to the module's source invalidates the cache (numba
  keys it on the file's time stamp and size), so an edit costs one compile, once.
- Process-isolated loops, sweeps on a process pool and the test suite therefore load the
  cache. ``EscooterKfParams`` and ``PitchFilterParams`` call their kernel once when they
  are made (a pipeline's construction), so the load or compile never lands in a control
  cycle; the callers pass every argument with the types of that call (floats, tuples of
  floats, C-contiguous float64 arrays), so no second signature is compiled later (tests:
  ``test_the_compiled_step_never_compiles_in_a_cycle``).
- A kernel writes into arrays its caller made (``np.empty``) rather than returning new
  ones: numba's boxing of a returned array costs more than the allocation.
- ``NUMBA_DISABLE_JIT=1`` runs the same functions as plain Python (slow, for debugging a
  kernel with pdb); the results are the same up to round-off.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

_F = TypeVar("_F", bound=Callable[..., Any])


def compiled(fn: _F) -> _F:
    """``fn`` compiled by numba in nopython mode, cached on disk, with its own signature for mypy."""
    return cast(_F, numba.njit(cache=True, nogil=True)(fn))
