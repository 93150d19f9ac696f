"""The problem contract of the solver, and the binding of its kernels to a problem.

Problem, for a horizon of T steps, stage data s_k (one row per step) and parameters P::

    min_U  sum_k l(x_k, u_k; s_k, P) + l_T(x_T; P)
    s.t.   x_{k+1} = f(x_k, u_k; s_k, P),   c(x_k, u_k; s_k, P) <= 0   (k = 0..T-1).

States may live on a manifold: the problem gives a ``difference`` x_a (-) x_b in the tangent space
(dimension ndx), and its Jacobians are taken in that tangent space.

Each step also has an auxiliary row (``naux`` numbers) that ``stage`` writes and ``derivatives``
reads: what the step computed on its way to x_{k+1} (Crocoddyl's action data). The solver
linearizes at the trajectory it just rolled out, so derivatives need not re-run the model.

Binding: each kernel is re-created with the problem's functions as its globals and compiled
under a name of its own, so calls are direct, the kernels are cached on disk per problem, and
they run without the GIL. (Passing the functions as numba first-class function values instead
makes every call go through a wrapper that takes the GIL; passing them as dispatcher arguments
embeds object pointers, which cannot be cached.)
"""

from __future__ import annotations

import hashlib
import re
import types as pytypes
from dataclasses import dataclass
from pathlib import Path

from numba import njit, types

from flightstack.jit import PLANNER_KERNEL

_f8v = types.float64[::1]
_f8m = types.float64[:, ::1]
_JIT = PLANNER_KERNEL

#: stage(x, u, k, s, P, c_out, aux_out, x_next_out, work) -> l; writes x_{k+1} into x_next_out (nx,),
#: the constraints into c_out (nc,) (feasible: c <= 0) and what derivatives will need into aux_out
#: (naux,). work (nwork,) is scratch the caller owns, so that a step need allocate nothing.
STAGE_SIG = types.float64(_f8v, _f8v, types.int64, _f8v, _f8v, _f8v, _f8v, _f8v, _f8v)
#: derivatives(x, u, k, s, P, aux, fx (ndx, ndx), fu (ndx, nu), lx (ndx,), lu (nu,), lxx, luu (nu, nu),
#: lux (nu, ndx), cx (nc, ndx), cu (nc, nu), work (nwork,)) at (x, u), with aux as stage wrote it there;
#: l's Hessians may be Gauss-Newton approximations.
DERIVATIVES_SIG = types.none(_f8v, _f8v, types.int64, _f8v, _f8v, _f8v, _f8m, _f8m, _f8v, _f8v, _f8m,
                             _f8m, _f8m, _f8m, _f8m, _f8v)
#: terminal(x, P, lx out, lxx out) -> l_T
TERMINAL_SIG = types.float64(_f8v, _f8v, _f8v, _f8m)
#: difference(x_a, x_b) -> x_a (-) x_b (ndx,)
DIFFERENCE_SIG = _f8v(_f8v, _f8v)


@dataclass(frozen=True)
class Problem:
    """A trajectory-optimization problem: compiled functions, bound kernels and dimensions."""

    stage: object
    derivatives: object
    terminal: object
    difference: object
    kernels: dict        # name -> the kernel bound to this problem (see kernels.BOUND_KERNELS)
    nx: int              # stored state size
    ndx: int             # tangent state size
    nu: int              # control size
    nc: int              # constraints per step
    naux: int            # auxiliary numbers per step
    nwork: int           # scratch numbers stage and derivatives need (one vector per thread)


def compile_problem_function(py_func, signature):
    """Compile a problem function with its fixed signature (cached on disk, releases the GIL)."""
    return njit(signature, **_JIT)(py_func)


_BOUND: dict = {}


def make_problem(name: str, stage, derivatives, terminal, difference, nx: int, ndx: int, nu: int, nc: int,
                 naux: int = 1, nwork: int = 1, version: str = "") -> Problem:
    """Bind the solver's kernels to a problem's compiled functions.

    name: identifies the problem in the kernels' cache; version: a string that changes whenever the
    problem's code does (numba's cache does not notice changes in called functions), e.g. a hash of
    the problem's source files (``source_version``).
    """
    from flightstack.cilqr import kernels

    # The sizes are part of the name: they are compile-time constants of the bound kernels, and
    # numba's disk cache tells kernels apart by name and argument types only.
    tag = re.sub(r"\W", "_", f"{name}_{version}_{ndx}x{nu}w{nwork}")
    key = (tag, stage, derivatives, terminal, difference)
    if key not in _BOUND:
        namespace = dict(vars(kernels))
        namespace.update(STAGE=stage, DERIVATIVES=derivatives, TERMINAL=terminal, DIFFERENCE=difference,
                         NDX=ndx, NU=nu, NWORK=max(1, nwork))
        bound = {}
        # In dependency order: each bound kernel becomes a global of the ones after it.
        for global_name, kernel, parallel in kernels.BOUND_KERNELS:
            fn = pytypes.FunctionType(kernel.__code__, namespace, f"{global_name.lower()}__{tag}")
            fn.__qualname__ = fn.__name__
            fn.__doc__ = kernel.__doc__
            bound[global_name] = namespace[global_name] = njit(parallel=parallel, **_JIT)(fn)
        _BOUND[key] = bound
    return Problem(stage, derivatives, terminal, difference, _BOUND[key], nx=nx, ndx=ndx, nu=nu, nc=nc,
                   naux=max(1, naux), nwork=max(1, nwork))


def source_version(*modules) -> str:
    """A short hash of the source files of modules (for ``make_problem``'s version)."""
    h = hashlib.sha1()
    for module in modules:
        h.update(Path(module.__file__).read_bytes())
    return h.hexdigest()[:12]
