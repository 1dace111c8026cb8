"""One KV-cached decoder session with the flat KV contract, stepped from Python (torch-free).

    KVDecoder.step(input_ids, inputs_embeds, cache) -> (outputs by name, the cache extended)
    KVCache     the past of a batch: one onnxruntime value per past_key_values.* input

The cache stays onnxruntime values from one step to the next: an IO binding hands each step's
`present` outputs to the next step as its `past` where onnxruntime allocated them (GPU memory under
CUDA or TensorRT), so it never passes through numpy; only the last position's logits come back to
the host. A fused (GroupQueryAttention) decoder on the CPU writes its cache in place instead
(`_SharedBuffers`). The attention mask, the one per-step input that grows with the sequence, is a
view of a ones buffer sized once per generation; a step allocates only its (B, 1) id and position.
Used by the student's language runner and the teacher's (runtime.teacher).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import onnxruntime as ort

from rtvla_edge.core.errors import InputError
from rtvla_edge.runtime.denormals import flush_denormals_on_this_thread

GPU_PROVIDERS = ("CUDAExecutionProvider", "TensorrtExecutionProvider")


@dataclass(frozen=True)
class KVCache:
    """The past of a batch of sequences: one onnxruntime value per `past_key_values.*` input, in the
    decoder's input order, and how many positions they hold.

    Traced decoders: never modified, a step returns a new one. Fused (GroupQueryAttention) decoders
    on the CPU: the values are buffers of `capacity` positions that each step writes in place
    (`_SharedBuffers`), so a step consumes its cache: stepping twice from one is an InputError."""

    values: tuple
    length: int
    shared: "_SharedBuffers | None" = field(default=None, compare=False, repr=False)

    def arrays(self) -> list[np.ndarray]:
        """The past as numpy arrays (B, kv_heads, length, head_dim), copies."""
        return [np.array(v.numpy()[:, :, :self.length]) for v in self.values]


class _SharedBuffers:
    """One sequence chain's KV buffers, written in place by GroupQueryAttention, and the IO binding
    that holds them: both made once, so a decode step binds only its attention mask and logits.

    Why: with separate past and present tensors every step allocates the whole cache again and
    copies the past into it, and re-binds ~2 x layers values from Python. Grown by doubling (the
    valid positions copied) when a step would overflow.

    A one-position step (the decode loop) writes its id and position into arrays bound once, and
    reads its logits from a value it bound itself rather than from `get_outputs()`, which wraps all
    2 x layers presents in Python objects on every call. Measured on rtvla-small int4 (2 threads,
    this project's Xeon): the Python side of a step went from ~133 to ~88 us of ~2.2 ms."""

    def __init__(self, decoder: "KVDecoder", batch: int, capacity: int):
        self.decoder, self.batch, self.length = decoder, batch, 0
        self.binding = decoder.session.io_binding()
        self.next_ids = np.zeros((batch, 1), np.int64)  # a one-position step's input_ids, written in place
        self.next_positions = np.zeros((batch, 1), np.int64)
        self._one_position_values = {"input_ids": ort.OrtValue.ortvalue_from_numpy(self.next_ids),
                                     "position_ids": ort.OrtValue.ortvalue_from_numpy(self.next_positions),
                                     "inputs_embeds": ort.OrtValue.ortvalue_from_numpy(decoder.no_embeds(batch))}
        self.one_position_bound = False
        self._allocate(capacity)

    def _allocate(self, capacity: int) -> None:
        d = self.decoder
        old = getattr(self, "arrays", None)
        self.capacity = capacity
        self.arrays = [np.zeros((self.batch, d.kv_heads, capacity, d.head_dim), np.float32) for _ in d.past_names]
        if old is not None:
            for new, previous in zip(self.arrays, old):
                new[:, :, :self.length] = previous[:, :, :self.length]
        self.values = tuple(ort.OrtValue.ortvalue_from_numpy(a) for a in self.arrays)  # views: GQA writes the arrays
        for past, present, value in zip(d.past_names, d.present_names, self.values):
            self.binding.bind_ortvalue_input(past, value)
            self.binding.bind_ortvalue_output(present, value)

    def fit(self, total: int) -> None:
        if total > self.capacity:
            self._allocate(max(total, 2 * self.capacity))

    def bind_inputs(self, input_ids: np.ndarray, inputs_embeds: np.ndarray) -> None:
        """The step's ids, embeds and positions, starting at self.length."""
        new = inputs_embeds.shape[1] + input_ids.shape[1]
        if new == 1 and inputs_embeds.shape[1] == 0:
            if not self.one_position_bound:
                for name, value in self._one_position_values.items():
                    self.binding.bind_ortvalue_input(name, value)
                self.one_position_bound = True
            self.next_ids[:] = input_ids
            self.next_positions.fill(self.length)
            return
        self.binding.bind_cpu_input("input_ids", np.ascontiguousarray(input_ids, np.int64))
        self.binding.bind_cpu_input("inputs_embeds", np.ascontiguousarray(inputs_embeds, np.float32))
        self.binding.bind_cpu_input("position_ids", positions(self.batch, self.length, new))
        self.one_position_bound = False

    def bind_host_outputs(self, new: int) -> dict[str, ort.OrtValue]:
        return host_outputs(self.binding, self.decoder, self.batch, new)


def host_outputs(binding, decoder: "KVDecoder", batch: int, new: int) -> dict[str, ort.OrtValue]:
    """Fresh values for a step's host outputs, bound: logits (B, 1, V) and, where the graph has them,
    hidden_states (B, new, hidden). Fresh, because a bound output would be written again by the next
    step, and each step's outputs must stay the caller's."""
    shapes = {"logits": (batch, 1, decoder.logits_width)}
    if decoder.has_hidden:
        shapes["hidden_states"] = (batch, new, decoder.hidden)
    values = {name: ort.OrtValue.ortvalue_from_shape_and_type(shape, np.float32) for name, shape in shapes.items()}
    for name, value in values.items():
        binding.bind_ortvalue_output(name, value)
    return values


class KVDecoder:
    """A decoder graph with the flat KV contract: input_ids, inputs_embeds, attention_mask,
    position_ids, past_key_values.{i}.key|value -> logits (last position), present.{i}.key|value and
    any further outputs (a teacher's hidden_states), which `step` returns by name.

    Safe to use from several threads: all per-call state lives in the call and in the caches.
    """

    def __init__(self, session, graph: dict):
        self.session = session
        self.layers, self.kv_heads = graph["num_layers"], graph["num_kv_heads"]
        self.head_dim, self.hidden = graph["head_dim"], graph["hidden"]
        self.vocab_size = graph["vocab_size"]
        self.output_names = [o.name for o in session.get_outputs()]
        self.has_hidden = "hidden_states" in self.output_names  # a teacher's decoder (its waypoint heads read them)
        self.past_names = [f"past_key_values.{i}.{kind}" for i in range(self.layers) for kind in ("key", "value")]
        self.present_names = [name.replace("past_key_values", "present") for name in self.past_names]
        self.device = kv_device(session)
        # GroupQueryAttention (a fused decoder) takes several new positions after a past only for one
        # sequence at a time; the traced graph takes any. On the CPU its past and present share one
        # buffer (KVCache's docstring), whose rows let a batch run such a step one sequence at a time;
        # GPU caches stay onnxruntime's own values. A fused graph's host outputs are logits and, in a
        # teacher's, hidden_states, which _SharedBuffers binds.
        fused = graph.get("attention", "traced") != "traced"
        self.chunks_after_past = not fused
        self.shares_buffers = fused and self.device[0] == "cpu"
        # The logits' width: the vocabulary, or a pruned one's kept ids (then below vocab_size).
        self.logits_width = next(o.shape[-1] for o in session.get_outputs() if o.name == "logits")
        self._ones = np.ones(0, np.int64)  # attention masks are contiguous views of this, never written
        self._reserved = 0  # positions the last reserve() asked room for: a shared cache's first capacity

    def empty_cache(self, batch: int) -> KVCache:
        if self.shares_buffers:
            shared = _SharedBuffers(self, batch, max(self._reserved, MIN_SHARED_CAPACITY))
            return KVCache(values=shared.values, length=0, shared=shared)
        empty = np.zeros((batch, self.kv_heads, 0, self.head_dim), np.float32)
        return KVCache(values=(empty,) * len(self.past_names), length=0)

    def no_embeds(self, batch: int) -> np.ndarray:
        return np.zeros((batch, 0, self.hidden), np.float32)

    def reserve(self, batch: int, total: int) -> None:
        """Room for attention masks (and the next shared caches) of `total` positions, so that no step
        allocates one."""
        self.attention_mask(batch, total)
        self._reserved = total

    def attention_mask(self, batch: int, total: int) -> np.ndarray:
        ones = self._ones  # one read: another thread may swap in a bigger buffer meanwhile
        if ones.size < batch * total:
            ones = self._ones = np.ones(max(batch * total, 2 * ones.size), np.int64)
        return ones[: batch * total].reshape(batch, total)

    def step(self, input_ids: np.ndarray, inputs_embeds: np.ndarray, cache: KVCache) -> tuple[dict, KVCache]:
        """[inputs_embeds; input_ids] after `cache` -> (outputs by name, the cache extended by them).

        `outputs["logits"]` is (B, V), the last position's. Returned arrays are views of values
        onnxruntime allocated for this call alone: later calls do not overwrite them.
        """
        check_token_ids("input_ids", input_ids, self.vocab_size)
        flush_denormals_on_this_thread()  # a thread-local check after the first call on a thread
        batch, new = input_ids.shape[0], inputs_embeds.shape[1] + input_ids.shape[1]
        if cache.length and new > 1 and batch > 1 and not self.chunks_after_past and cache.shared is None:
            raise InputError(f"decoder step: {new} new positions after a past of {cache.length} for a batch of "
                             f"{batch}; this bundle's decoder (GroupQueryAttention) takes several positions after "
                             f"a past only for a batch of 1: feed one position at a time or one sequence at a time")
        total = cache.length + new
        if cache.shared is not None:
            return self._shared_step(input_ids, inputs_embeds, cache, total)
        binding = self.session.io_binding()
        binding.bind_cpu_input("input_ids", np.ascontiguousarray(input_ids, np.int64))
        binding.bind_cpu_input("inputs_embeds", np.ascontiguousarray(inputs_embeds, np.float32))
        binding.bind_cpu_input("attention_mask", self.attention_mask(batch, total))
        binding.bind_cpu_input("position_ids", positions(batch, cache.length, new))
        for name, value in zip(self.past_names, cache.values):
            if isinstance(value, np.ndarray):
                binding.bind_cpu_input(name, value)
            else:
                binding.bind_ortvalue_input(name, value)
        for name in self.output_names:
            # present stays where onnxruntime computes it (the GPU under CUDA/TensorRT); the rest
            # comes back to the host, where the argmax and the heads' callers read it.
            binding.bind_output(name, *(self.device if name.startswith("present.") else ("cpu", 0)))
        self.session.run_with_iobinding(binding)
        values = dict(zip(self.output_names, binding.get_outputs()))
        next_cache = KVCache(values=tuple(values[name] for name in self.present_names), length=total)
        outputs = {name: value.numpy() for name, value in values.items() if not name.startswith("present.")}
        outputs["logits"] = outputs["logits"][:, -1]
        return outputs, next_cache

    def _shared_step(self, input_ids, inputs_embeds, cache: KVCache, total: int) -> tuple[dict, KVCache]:
        shared = cache.shared
        if shared.length != cache.length:
            raise InputError(f"decoder step: this cache holds {cache.length} positions but its buffers were since "
                             f"extended to {shared.length}; a fused decoder's cache is written in place, so step "
                             f"from the cache the last step returned (or start from empty_cache)")
        if input_ids.shape[0] != shared.batch:
            raise InputError(f"decoder step: a batch of {input_ids.shape[0]} against a cache of {shared.batch}")
        shared.fit(total)
        new = total - cache.length
        if cache.length and new > 1 and shared.batch > 1:
            outputs = self._step_each_sequence(input_ids, inputs_embeds, shared, total)
        else:
            shared.bind_inputs(input_ids, inputs_embeds)
            shared.binding.bind_cpu_input("attention_mask", self.attention_mask(shared.batch, total))
            values = shared.bind_host_outputs(new)
            self.session.run_with_iobinding(shared.binding)
            outputs = {name: value.numpy() for name, value in values.items()}
        shared.length = total
        outputs["logits"] = outputs["logits"][:, -1]
        return outputs, KVCache(values=shared.values, length=total, shared=shared)

    def _step_each_sequence(self, input_ids, inputs_embeds, shared: "_SharedBuffers", total: int) -> dict:
        """Several positions after a past for a batch (a teacher's query pass): GroupQueryAttention takes
        those one sequence at a time, so each sample runs alone on its own rows of the shared buffers
        (views: written in place like the whole batch's), and the host outputs are stacked."""
        past, new = shared.length, total - shared.length
        per_sample = []
        for i in range(shared.batch):
            binding = self.session.io_binding()
            for past_name, present_name, array in zip(self.past_names, self.present_names, shared.arrays):
                rows = ort.OrtValue.ortvalue_from_numpy(array[i:i + 1])
                binding.bind_ortvalue_input(past_name, rows)
                binding.bind_ortvalue_output(present_name, rows)
            binding.bind_cpu_input("input_ids", np.ascontiguousarray(input_ids[i:i + 1], np.int64))
            binding.bind_cpu_input("inputs_embeds", np.ascontiguousarray(inputs_embeds[i:i + 1], np.float32))
            binding.bind_cpu_input("position_ids", positions(1, past, new))
            binding.bind_cpu_input("attention_mask", self.attention_mask(1, total))
            values = host_outputs(binding, self, 1, new)
            self.session.run_with_iobinding(binding)
            per_sample.append({name: value.numpy() for name, value in values.items()})
        return {name: np.concatenate([sample[name] for sample in per_sample]) for name in per_sample[0]}


MIN_SHARED_CAPACITY = 64  # positions a shared cache starts with when nothing was reserved; it doubles as needed


def check_token_ids(name: str, ids: object, vocab_size: int) -> None:
    """Integer ids in [0, vocab_size): onnxruntime's Gather would fail on a larger one with its own
    message, and silently wrap a negative one to a token from the end of the vocabulary."""
    if not isinstance(ids, np.ndarray) or ids.dtype.kind not in "iu":
        found = ids.dtype if isinstance(ids, np.ndarray) else type(ids).__name__
        raise InputError(f"{name}: expected an integer array of token ids, found {found}")
    if ids.size and (ids.min() < 0 or ids.max() >= vocab_size):
        bad = ids[(ids < 0) | (ids >= vocab_size)]
        raise InputError(f"{name}: expected token ids in [0, {vocab_size}), the decoder's vocabulary, "
                         f"found {bad[:8].tolist()}")


def positions(batch: int, start: int, count: int) -> np.ndarray:
    """position_ids (B, count): start, start + 1, ... in every row."""
    if count == 1:
        return np.full((batch, 1), start, np.int64)
    return np.ascontiguousarray(np.broadcast_to(np.arange(start, start + count, dtype=np.int64), (batch, count)))


def kv_device(session) -> tuple[str, int]:
    """Where a session's KV tensors should live: on the GPU when a GPU provider is the one in use."""
    first = session.get_providers()[0]
    if first not in GPU_PROVIDERS:
        return "cpu", 0
    return "cuda", int(session.get_provider_options().get(first, {}).get("device_id", 0))
