"""Commentary vocabularies: prune the decoder's output table to the tokens a driving model says.

    vocabulary.py  the file (kept ids, how they were chosen, hashes) and its contract checks
    build.py       build from text or a distillation data folder; coverage on held-out text
    bundle.py      checks before `export --vocab`, the bundle's vocab.json and manifest entry
    contract.py    the exactness contract: greedy over the kept ids, and how often the full
                   model's unrestricted argmax fell outside them
    cli.py         `rtvla-edge vocab build|coverage`

Torch-free and tokenizers-free on import: the embedded runtime reads a bundle's vocabulary here.
"""

from rtvla_edge.vocab.bundle import VOCAB_NAME, bundle_vocabulary, manifest_entry, vocabulary_for_export
from rtvla_edge.vocab.contract import outside_steps
from rtvla_edge.vocab.vocabulary import Vocabulary, load_vocabulary

__all__ = [
    "VOCAB_NAME", "Vocabulary", "load_vocabulary", "bundle_vocabulary", "manifest_entry", "vocabulary_for_export",
    "outside_steps",
]
