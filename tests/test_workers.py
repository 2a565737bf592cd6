"""Pool workers run one job per core: each limits its native thread pools (OpenBLAS) to one thread, so two
workers on two cores never oversubscribe them with spinning BLAS threads."""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from threadpoolctl import threadpool_info

from ive.compare.executors import _init_worker


def blas_threads() -> list[int]:
    np.ones((64, 4)) @ np.ones((4, 4))
    return [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]


def test_a_comparisons_pool_worker_uses_one_blas_thread():
    spawn = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(1, mp_context=spawn, initializer=_init_worker, initargs=(None,)) as pool:
        threads = pool.submit(blas_threads).result(timeout=120)
    assert threads and set(threads) == {1}
