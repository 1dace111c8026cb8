"""The machine's limits, measured in the same run as the graphs, on the same thread count.

- fp32 GEMM GFLOP/s, two ways: numpy's `a @ b` (its BLAS, the brief's yardstick) and onnxruntime's
  own MatMul kernel (MLAS), the ceiling our graphs can reach on this runtime. They can differ by
  2x on one CPU (OpenBLAS against MLAS's AVX-512 kernels), so both are kept and fractions are
  given against each; the higher one is the honest peak.
- the same GEMMs per CPU-second (process CPU time, all threads): on a machine shared with other
  work the wall-clock rate drops with the others' load, the rate per CPU-second much less, so
  graphs are also judged per CPU-second (see `efficiency`).
- read bandwidth GB/s: `np.max` over a 512 MiB float32 array (16x a large L3), split across the
  threads (numpy releases the GIL in reductions). `max` rather than `sum`: a sum's pairwise
  additions cost enough to hide the memory system behind compute.

numpy's BLAS reads its thread count from the environment once, at import, so the numpy GEMM runs
in a child process started with OPENBLAS/OMP/MKL_NUM_THREADS set to the threads under test.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

GEMM_N = 2048
BANDWIDTH_BYTES = 512 << 20
REPEATS = 7

_NUMPY_GEMM = """
import json, sys, time
import numpy as np
n, repeats = int(sys.argv[1]), int(sys.argv[2])
rng = np.random.default_rng(0)
a, b = rng.random((n, n), dtype=np.float32), rng.random((n, n), dtype=np.float32)
a @ b
times, cpu = [], []
for _ in range(repeats):
    t0, c0 = time.perf_counter(), time.process_time()
    a @ b
    times.append(time.perf_counter() - t0); cpu.append(time.process_time() - c0)
print(json.dumps([times, cpu]))
"""


@dataclass(frozen=True)
class Gemm:
    gflops: float  # wall clock
    gflops_per_cpu_s: float


@dataclass(frozen=True)
class Limits:
    threads: int
    gemm_n: int
    gemm_gflops_numpy: float
    gemm_gflops_ort: float | None  # None without the `onnx` package to build the one-node graph
    gemm_gflops_per_cpu_s_numpy: float
    gemm_gflops_per_cpu_s_ort: float | None
    bandwidth_gbs: float

    @property
    def gemm_gflops_peak(self) -> float:
        return max(self.gemm_gflops_numpy, self.gemm_gflops_ort or 0.0)

    @property
    def gemm_gflops_per_cpu_s_peak(self) -> float:
        return max(self.gemm_gflops_per_cpu_s_numpy, self.gemm_gflops_per_cpu_s_ort or 0.0)

    def to_json(self) -> dict:
        return {**self.__dict__, "gemm_gflops_peak": self.gemm_gflops_peak,
                "gemm_gflops_per_cpu_s_peak": self.gemm_gflops_per_cpu_s_peak,
                "method": {"gemm": f"median of {REPEATS} fp32 {self.gemm_n}x{self.gemm_n} matmuls after one untimed",
                           "bandwidth": f"best of {REPEATS} np.max over {BANDWIDTH_BYTES >> 20} MiB float32, "
                                        f"{self.threads} thread(s)"}}


def measure_limits(threads: int) -> Limits:
    numpy_gemm, ort_gemm = numpy_gemm_gflops(threads), ort_gemm_gflops(threads)
    return Limits(threads, GEMM_N, numpy_gemm.gflops, ort_gemm and ort_gemm.gflops, numpy_gemm.gflops_per_cpu_s,
                  ort_gemm and ort_gemm.gflops_per_cpu_s, read_bandwidth_gbs(threads))


def gemm_flops(n: int) -> float:
    return 2.0 * n**3


def _rates(n: int, wall_s: list[float], cpu_s: list[float]) -> Gemm:
    return Gemm(gemm_flops(n) / float(np.median(wall_s)) / 1e9, gemm_flops(n) / float(np.median(cpu_s)) / 1e9)


def numpy_gemm_gflops(threads: int, n: int = GEMM_N) -> Gemm:
    env = {**os.environ, **{k: str(threads) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}}
    out = subprocess.run([sys.executable, "-c", _NUMPY_GEMM, str(n), str(REPEATS)], env=env, check=True,
                         capture_output=True, text=True).stdout
    return _rates(n, *json.loads(out))


def ort_gemm_gflops(threads: int, n: int = GEMM_N) -> Gemm | None:
    try:
        from onnx import TensorProto, helper
    except ModuleNotFoundError:
        return None
    import onnxruntime as ort

    value = lambda name: helper.make_tensor_value_info(name, TensorProto.FLOAT, [n, n])  # noqa: E731
    graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["c"])], "gemm", [value("a"), value("b")], [value("c")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")  # CPU time = work (see above)
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(0)
    feed = {"a": rng.random((n, n), dtype=np.float32), "b": rng.random((n, n), dtype=np.float32)}
    session.run(None, feed)
    times, cpu = [], []
    for _ in range(REPEATS):
        t0, c0 = time.perf_counter(), time.process_time()
        session.run(None, feed)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return _rates(n, times, cpu)


def read_bandwidth_gbs(threads: int, nbytes: int = BANDWIDTH_BYTES) -> float:
    data = np.ones(nbytes // 4, np.float32)  # written once, so every page is resident
    chunks = np.array_split(data, threads)
    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(np.max, chunks))
        best = float("inf")
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            list(pool.map(np.max, chunks))
            best = min(best, time.perf_counter() - t0)
    return data.nbytes / best / 1e9
