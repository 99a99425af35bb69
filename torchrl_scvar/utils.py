"""Process-level helpers for recipes and benchmarks."""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util

__all__ = ["command_line", "configure_cpu_allocator"]

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def configure_cpu_allocator(mmap_threshold: int = 1 << 28, trim_threshold: int = 1 << 30) -> bool:
    """Make glibc keep freed memory for reuse instead of returning it to the OS after every large free.

    PyTorch's CPU tensors come from ``malloc``. With glibc's defaults, buffers above ~128 KiB are mapped fresh
    from the OS and unmapped on free, so every large temporary (a ``[256, 4, 500]`` EM buffer, a ``[256, 256]``
    activation) page-faults anew on each update. Raising the mmap and trim thresholds keeps that memory in the
    heap, which makes the eager Bellman-EM target markedly faster (docs/benchmarks.md). Process-wide and
    irreversible, so it is called by the recipes and benchmarks, never on import. The same effect from the shell:
    ``MALLOC_MMAP_THRESHOLD_=268435456 MALLOC_TRIM_THRESHOLD_=1073741824``.

    Returns:
        Whether the thresholds were set (False where the C library is not glibc).
    """
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    libc = ctypes.CDLL(name)
    if not hasattr(libc, "mallopt"):
        return False
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, mmap_threshold)) and bool(
        libc.mallopt(_M_TRIM_THRESHOLD, trim_threshold)
    )


class _HelpFormatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    pass


def command_line(doc: str) -> argparse.ArgumentParser:
    """The parser of a command-line tool whose ``--help`` shows the module's whole docstring ``doc`` as written, and
    each option's default after its help."""
    return argparse.ArgumentParser(description=doc.strip(), formatter_class=_HelpFormatter)
