"""graspbag's compiled kernels: C built by the package's build backend when graspbag is installed
(``pip install -e .``; the sources are ``graspbag/core/_gmm.c`` with ``_gmmselect.c``, and
``graspbag/run/_heatmap.c``), loaded once per process through ctypes. Nothing compiles at run time, so a
fresh install's first run is as fast as its second; ctypes releases the GIL during a call, so threads
run kernels at once.

Every argument is checked here (dtype, dimensions, C order, writability through ``ndpointer``; the
shapes by the callers' wrappers), as the C code trusts the sizes it is given.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.util
from typing import Any

import numpy as np

I64, F64, INT = ctypes.c_int64, ctypes.c_double, ctypes.c_int


def array(dtype: Any, ndim: int, writable: bool = False) -> Any:
    """The ctypes type of a C-ordered numpy array argument of this dtype and number of dimensions."""
    flags: Any = ("C_CONTIGUOUS", "WRITEABLE") if writable else ("C_CONTIGUOUS",)
    return np.ctypeslib.ndpointer(dtype=dtype, ndim=ndim, flags=flags)


@functools.cache
def library(module: str) -> ctypes.CDLL:
    """The shared library of the extension module ``module`` (``graspbag.core._gmm``...)."""
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        raise ImportError(
            f"graspbag's compiled kernels ({module}) are not built: install graspbag with "
            "pip install -e . (it compiles them; a C compiler is needed)"
        )
    return ctypes.CDLL(spec.origin)


def bind(module: str, name: str, restype: Any, *argtypes: Any) -> Any:
    """The C function ``name`` of ``module`` with its argument and result types declared."""
    fn = getattr(library(module), name)
    fn.restype, fn.argtypes = restype, list(argtypes)
    return fn
