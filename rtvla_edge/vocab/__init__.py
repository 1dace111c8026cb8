"""Commentary vocabularies: build one from what a driving model says, and measure its coverage.

    build.py   the kept ids of text files or a distillation data folder's commentary targets (in
               recorded groups), coverage on held-out text; `rtvla-edge vocab build|coverage`

The vocabulary file itself, and a bundle's copy of it, are read by the runtime
(`runtime.vocabulary`); the checks before `export --vocab` live with export
(`exporters.vocabulary`); the cost of pruning is counted by parity (`validate.vocab_contract`).
"""
