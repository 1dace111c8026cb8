"""FTZ/DAZ reach every thread that runs a runner, not only the one that opened it (runtime/denormals.py).

onnxruntime's own option flushes the thread that opens a session; a thread that already existed
computes its share of each kernel with denormals. Each test runs on a thread that starts without
the bits, and reads its MXCSR after a step, or a bare Mul's or softmax's outputs."""

from __future__ import annotations

import platform
import sys
import threading

import numpy as np
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from rtvla_edge.runtime import cpu, denormals
from rtvla_edge.runtime.denormals import FTZ_DAZ
from rtvla_edge.runtime.driving import DrivingRunner
from rtvla_edge.runtime.language import LanguageRunner

pytestmark = pytest.mark.skipif(sys.platform != "linux" or platform.machine() != "x86_64",
                                reason="FTZ/DAZ are set through glibc's fesetmode on x86-64 Linux only")


def unflushed_thread_result(work):
    """`work()` on a new thread that starts without FTZ/DAZ, as a thread that existed before any
    session opened does (a new thread copies its creator's bits, and this process's main thread has
    opened sessions already)."""
    result = {}

    def run():
        assert denormals.set_this_threads_bits(False)
        result["value"] = work()

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    return result["value"]


def test_a_thread_that_existed_before_the_runners_opened_runs_them_flushed(tiny_bundle):
    assert denormals.mxcsr() is not None
    runner = DrivingRunner(tiny_bundle, warmup=0, threads=1)
    language = LanguageRunner(runner.bundle)

    def steps():
        before = denormals.mxcsr()
        plan = runner.step(np.zeros((112, 224, 3), np.uint8), 5.0, [[10.0, 0.0], [30.0, 0.0]], keep_visual_tokens=True)
        language.generate(plan.visual_tokens[None], max_new_tokens=2)
        return before, denormals.mxcsr()

    before, after = unflushed_thread_result(steps)
    assert before & FTZ_DAZ == 0
    assert after & FTZ_DAZ == FTZ_DAZ


def one_op_session(op: str, shape: tuple[int, ...], inputs: int = 1, **attributes):
    """A single-op graph on one intra-op thread, so the calling thread computes all of it."""
    names = "ab"[:inputs]
    graph = helper.make_graph([helper.make_node(op, list(names), ["y"], **attributes)], op.lower(),
                              [helper.make_tensor_value_info(n, TensorProto.FLOAT, shape) for n in names],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, shape)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    return ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])


def denormal_count(y: np.ndarray) -> int:
    return int(np.count_nonzero((y != 0) & (np.abs(y) < np.finfo(np.float32).tiny)))


def unflushed_and_flushed(work) -> tuple[int, int]:
    """`work()`'s denormal count on a thread without FTZ/DAZ, and on one the runtime flushed."""
    denormals.request()

    def flushed_then_run():
        denormals.flush_denormals_on_this_thread()
        return work()

    return unflushed_thread_result(work), unflushed_thread_result(flushed_then_run)


def test_the_flush_is_what_turns_denormal_arithmetic_into_zeros():
    """The effect itself, on any x86 CPU: a product below float32's normal range (1e-20 squared)."""
    session, tiny = one_op_session("Mul", (1, 256), inputs=2), np.full((1, 256), 1e-20, np.float32)
    unflushed, flushed = unflushed_and_flushed(lambda: denormal_count(session.run(None, {"a": tiny, "b": tiny})[0]))
    assert unflushed == 256 and flushed == 0


def test_a_masked_softmax_makes_denormals_where_mlas_uses_its_avx512_exp():
    """The driving LM's case: a causal softmax's masked exponentials (exp(-95) is below the normal
    range). MLAS's AVX-512 softmax returns them as denormals unless flushed, as on the AMX Xeon; its
    AVX2 kernel returns 0 for them (measured on the AVX2 EPYC), so there the flush has none to remove."""
    rows = np.random.default_rng(0).standard_normal((1, 2, 64, 64)).astype(np.float32)
    rows[..., np.triu(np.ones((64, 64), bool), 1)] = -95.0
    session = one_op_session("Softmax", rows.shape, axis=-1)
    unflushed, flushed = unflushed_and_flushed(lambda: denormal_count(session.run(None, {"a": rows})[0]))
    assert (unflushed > 0) == cpu.cpu_int8_support()["avx512f"], unflushed
    assert flushed == 0
