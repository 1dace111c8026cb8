"""The result every pure key mapping returns: which of our keys each source tensor became, and what
was deliberately left out. The interchange layer turns it into the strict accounting (design.md 9).
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class KeyMapping:
    tensors: dict = field(default_factory=dict)  # our key -> tensor, ready for load_state_dict
    sources: dict[str, tuple[str, ...]] = field(default_factory=dict)  # our key -> the source keys it came from
    dropped: dict[str, str] = field(default_factory=dict)  # source key -> why it is deliberately not used
    unmatched: list[str] = field(default_factory=list)  # source keys no rule knows: the caller refuses them

    def put(self, key: str, tensor, *source_keys: str) -> None:
        self.tensors[key] = tensor
        self.sources[key] = source_keys

    def drop(self, source_key: str, reason: str) -> None:
        self.dropped[source_key] = reason

    def prefixed(self, prefix: str) -> "KeyMapping":
        """The same mapping with our keys under `prefix` (a decoder that is the student's `decoder.`)."""
        return KeyMapping({prefix + k: v for k, v in self.tensors.items()},
                          {prefix + k: v for k, v in self.sources.items()}, dict(self.dropped), list(self.unmatched))
