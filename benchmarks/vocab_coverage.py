"""Coverage of a commentary vocabulary on held-out driving text: the share of its tokens inside the set.

    python benchmarks/vocab_coverage.py [--tokenizer T] [--train 20000] [--held-out 5000] [--fill-to 8192]
                                        [--simlingo-templates commentary_augmented.json] [--json]

Splits (see commentary_text.py), each with a vocabulary built by `rtvla_edge.vocab.build` from
its train text alone and the same filled to --fill-to ids with the tokenizer's commonest
printable-ASCII tokens:
- by scene: train and held-out text from the whole phrase inventory, seeds 0 and 1 (new scenes,
  same templates: what a deployed student says);
- by phrase: the held-out text uses the quarter of every phrase list the train text never saw;
- with --simlingo-templates (a JSON file mapping template sentences to paraphrase lists, as
  SimLingo's released data/augmented_templates/commentary_augmented.json is): by paraphrase,
  a vocabulary from 3/4 of each template's paraphrases, tested on the other 1/4; and the by-scene
  vocabulary of our generator tested on all of SimLingo's wording. <OBJECT> and <DISTANCE> are
  filled from our phrase lists.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
from pathlib import Path

from _stamp import format_stamp, stamp
from commentary_text import PhraseSplit, utterances
from rtvla_edge.core.config import LanguageConfig
from rtvla_edge.runtime.tokenizer import load_tokenizer
from rtvla_edge.vocab.build import build_vocabulary, coverage

DEFAULT_TOKENIZER = Path(__file__).resolve().parents[2] / "shared" / "data" / "qwen2-tokenizer.json"
MODEL_VOCAB = 151655


def simlingo_sentences(path: Path, seed: int) -> tuple[list[str], list[str]]:
    """A SimLingo-style augmented-templates file's sentences, slots filled: (3/4 of each
    template's paraphrases with the template itself, the other 1/4)."""
    data = json.loads(path.read_text())
    phrases, rng = PhraseSplit(0), random.Random(seed)
    train, held_out = [], []
    for template, paraphrases in data.items():
        shuffled = list(paraphrases)
        rng.shuffle(shuffled)
        cut = round(len(shuffled) / 4)
        for part, sentences in ((held_out, shuffled[:cut]), (train, [template, *shuffled[cut:]])):
            for sentence in sentences:
                obj = f"{phrases.pick(rng, 'colour', 'all')} {phrases.pick(rng, 'vehicle', 'all')} that is " \
                      f"{phrases.pick(rng, 'side', 'all')}"
                part.append(sentence.replace("<OBJECT>", obj).replace("<DISTANCE>", f"{rng.uniform(2, 40):.1f} meters"))
    return train, held_out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tokenizer", default=str(DEFAULT_TOKENIZER))
    parser.add_argument("--train", type=int, default=20000, help="train utterances (seed 0)")
    parser.add_argument("--held-out", type=int, default=5000, help="held-out utterances (seed 1)")
    parser.add_argument("--fill-to", type=int, default=8192)
    parser.add_argument("--simlingo-templates", type=Path, help="a SimLingo-style augmented templates JSON")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    tokenizer = load_tokenizer(args.tokenizer)
    language = LanguageConfig()
    def text(split, count, seed):
        return tokenizer.encode_lines(list(utterances(count, split, seed=seed)))

    by_scene = text("all", args.train, 0)
    cases = [  # (split name, train sequences, held-out text name, held-out sequences)
        ("by scene", by_scene, "generator, new scenes", text("all", args.held_out, 1)),
        ("by phrase", text("train", args.train, 0), "generator, unseen phrases", text("held-out", args.held_out, 1)),
    ]
    if args.simlingo_templates:
        train, held_out = (tokenizer.encode_lines(s) for s in simlingo_sentences(args.simlingo_templates, seed=2))
        cases += [("by paraphrase", train, "SimLingo's wording, unseen paraphrases", held_out),
                  ("by scene", by_scene, "SimLingo's wording, all of it", train + held_out)]
    rows = []
    for split, train, name, sequences in cases:
        for fill in (None, args.fill_to):
            vocab = build_vocabulary(train, tokenizer, prompt_ids=language.prompt_ids, stop_ids=language.stop_ids,
                                     model_vocab_size=MODEL_VOCAB, fill_to=fill)
            rows.append({"split": split, "train_tokens": sum(map(len, train)), "vocab_size": len(vocab),
                         "fill_to": fill, "text": name, **coverage(vocab, sequences, tokenizer)})
    record = {"stamp": stamp(threads=None, providers=[], precision="n/a", tokenizer=tokenizer.path,
                             train_utterances=args.train, held_out_utterances=args.held_out), "rows": rows}
    if args.json:
        print(json.dumps(record, indent=2))
        return
    print(format_stamp(record["stamp"]))
    print("coverage = share of the held-out text's tokens inside the vocabulary")
    for r in rows:
        outside = ", ".join(f"{o['text']!r} x{o['count']}" for o in r["commonest_outside"][:5])
        how = "train text only" if r["fill_to"] is None else f"filled to {r['fill_to']}"
        print(f"  {r['split']:<13} {r['vocab_size']:>6,} ids ({how}, {r['train_tokens']:,} train tokens) "
              f"on {r['text']}: {r['share']:.3%} of {r['tokens']:,} tokens; "
              f"{r['sequences_fully_inside']:,}/{r['sequences']:,} utterances wholly inside"
              + (f"; commonest outside: {outside}" if outside else ""))


if __name__ == "__main__":
    sys.exit(main())
