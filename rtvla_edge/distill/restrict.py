"""Distillation under a pruned vocabulary (`distill --vocab`): every language loss over the kept ids.

A student exported with a vocabulary can only say its kept ids, and its greedy argmax runs over
them alone. Trained the same way it never learns to want a token it cannot say:

    L_lgt     cross-entropy of the kept-id logits (softmax over the kept set) at the target's position
    L_kl      KL between teacher and student distributions renormalised over the kept set
    rollouts  greedy over the kept ids (`greedy_generate(keep_ids=...)`), as the pruned bundle decodes

Every commentary target must be a kept id: a target outside the set is a data error, not a
token silently dropped.
"""

from __future__ import annotations

import dataclasses

import torch

from rtvla_edge.core.errors import DistillDataError
from rtvla_edge.distill.features import TextStates


class VocabRestriction:
    def __init__(self, ids, vocab_size: int, where: str = "vocabulary"):
        self.ids = torch.tensor(ids, dtype=torch.int64)  # (K,) sorted
        self.where = where
        self.position = torch.full((vocab_size,), -1, dtype=torch.int64)  # token id -> position, -1 outside
        self.position[self.ids] = torch.arange(len(self.ids))

    def text_states(self, states: TextStates) -> TextStates:
        """The same states with logits over the kept ids and targets as positions among them."""
        positions = self.position[states.targets]
        outside = states.target_mask & (positions < 0)
        if bool(outside.any()):
            found = sorted(set(states.targets[outside].tolist()))
            raise DistillDataError(f"commentary target ids {found[:8]} are outside {self.where} ({len(self.ids)} ids): "
                                   f"build the vocabulary from this data (rtvla-edge vocab build --from-data)")
        head, ids = states.head, self.ids
        return dataclasses.replace(states, targets=positions.clamp(min=0),
                                   head=lambda hidden: head(hidden)[..., ids])

    def check_data(self, data, where: str) -> None:
        """Every commentary target of a data folder lies in the set (checked before training starts)."""
        kept = set(self.ids.tolist())
        outside = sorted({int(t) for ids in data.commentary_ids() for t in ids} - kept)
        if outside:
            raise DistillDataError(f"data {where}: commentary target ids {outside[:8]} are outside {self.where} "
                                   f"({len(self.ids)} ids): build the vocabulary from this data "
                                   f"(rtvla-edge vocab build --from-data {where})")
