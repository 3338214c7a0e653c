"""Choosing the Mitsuba variant this process renders with."""

from __future__ import annotations

import logging
import os

import drjit as dr
import mitsuba as mi

_LOG = logging.getLogger("craternav.render")

#: Oldest libLLVM that lowers ``llvm.maximum``; LLVM 15 aborts the process at the first render
#: with ``LLVM ERROR: Cannot select: ... fmaximum`` (see shared/DOMAIN.md).
MIN_LLVM_MAJOR = 16

_CUDA_VARIANT = "cuda_ad_mono"
_LLVM_VARIANT = "llvm_ad_mono"
_SCALAR_VARIANT = "scalar_rgb"


def _llvm_usable() -> tuple[bool, str]:
    """Whether Dr.Jit's LLVM backend loaded a libLLVM that can lower ``llvm.maximum``.

    Querying the version loads the library but compiles nothing, so an old LLVM is
    detected here instead of aborting the process at the first kernel.
    """
    if not dr.has_backend(dr.JitBackend.LLVM):
        return False, "no libLLVM found (set DRJIT_LIBLLVM_PATH or install libllvm19)"
    version = dr.detail.llvm_version()
    if version[0] < MIN_LLVM_MAJOR:
        return False, (f"libLLVM {'.'.join(map(str, version))} cannot lower llvm.maximum "
                       f"(needs >= {MIN_LLVM_MAJOR}; install libllvm19)")
    return True, f"libLLVM {'.'.join(map(str, version))}"


def select_variant() -> str:
    """Set and return the fastest usable Mitsuba variant, once per process.

    CUDA where a GPU is present, else LLVM where a libLLVM >= 16 is loaded, else scalar.
    The choice is logged once. A variant set earlier by the caller (``mi.set_variant``)
    is kept, and the environment variable ``CRATERNAV_MI_VARIANT`` forces one. Monochrome
    variants are used: the renderer computes broadband radiance.

    Returns
    -------
    str
        The active variant name.
    """
    current = mi.variant()
    if current is not None:
        return current
    forced = os.environ.get("CRATERNAV_MI_VARIANT")
    if forced:
        if forced not in mi.variants():
            raise ValueError(f"CRATERNAV_MI_VARIANT: expected one of {mi.variants()}, got {forced!r}")
        chosen, why = forced, "set by CRATERNAV_MI_VARIANT"
    elif dr.has_backend(dr.JitBackend.CUDA):
        chosen, why = _CUDA_VARIANT, "a CUDA device is present"
    else:
        ok, why = _llvm_usable()
        chosen = _LLVM_VARIANT if ok else _SCALAR_VARIANT
    mi.set_variant(chosen)
    # A fallback to the (much slower) scalar variant is worth a warning; the normal case a log line.
    level = logging.WARNING if chosen.startswith("scalar") else logging.INFO
    _LOG.log(level, "Mitsuba variant %s (%s)", chosen, why)
    return chosen
