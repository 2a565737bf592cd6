"""What a pool worker sets first: one thread in the native libraries it loaded (OpenBLAS, OpenMP).

A pool runs one job per core, so a worker's own BLAS or OpenMP threads only oversubscribe the cores, and
OpenBLAS's idle threads spin while they wait: with more threads than cores they take the core from the work
itself. This is what joblib's workers do too."""

from __future__ import annotations


def single_threaded() -> None:
    """Limit every native thread pool of this process to one thread (for the rest of its life)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(limits=1)
