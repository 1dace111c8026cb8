"""The runtime's and the fleet's loaders of files handed in, each with a valid seed and its mutations:
bundles (manifest, signature, trusted key), vocabularies, recorder logs and their frames, the CARLA
agent's config, fleet results (`import_loaders.py` has the weights and training-data readers).

A `Loader` builds a small valid workspace once (`build(root)` returns the file the fuzzer rewrites),
says how to mutate that file, and calls the project's own entry point on the workspace (`load`),
exactly as a user's file would reach it: `open_bundle`, `load_vocabulary`, `load_log`...
"""

from __future__ import annotations

import base64
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
from hypothesis import strategies as st
import numpy as np

from tests.fuzz import mutations

SEEDS = Path(__file__).parent / "seeds"


@dataclass(frozen=True)
class Loader:
    name: str
    build: Callable[[Path], Path]  # root -> the file to mutate (its valid bytes are the seed)
    mutate: Callable[[bytes], object]  # seed bytes -> a Hypothesis strategy of file contents
    load: Callable[[Path], object]  # root -> what the project's loader returns


def _json(mutate_doc=mutations.hostile_json):
    return lambda seed: mutate_doc(json.loads(seed))


# --- bundles: manifest, signature, trusted key -----------------------------------------------------
GRAPH_FILES = ("driving.onnx", "resampler.onnx", "decoder.onnx")


def build_bundle(root: Path) -> Path:
    """A bundle the runtime opens: the tiny student's manifest, its graphs empty ONNX models (an
    empty protobuf) carrying the manifest's binding digest, every file hashed."""
    from rtvla_edge.runtime.binding import bind_graphs

    bundle = root / "bundle"
    bundle.mkdir()
    manifest = json.loads((SEEDS / "manifest.json").read_text())
    for name in (*GRAPH_FILES, "parity.json"):
        (bundle / name).write_bytes(b"")
    bind_graphs(bundle, manifest)
    manifest["files"] = {name: hashlib.sha256((bundle / name).read_bytes()).hexdigest()
                         for name in (*GRAPH_FILES, "parity.json")}
    (bundle / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return bundle / "manifest.json"


def load_bundle(root: Path):
    from rtvla_edge.runtime.manifest import open_bundle

    return open_bundle(root / "bundle")


def _signing_key():
    from cryptography.hazmat.primitives.asymmetric import ed25519

    return ed25519.Ed25519PrivateKey.from_private_bytes(bytes(range(32)))  # fixed: reproducible seeds


def build_signature(root: Path) -> Path:
    (root / "manifest.json").write_bytes(b'{"format": "rtvla-edge/bundle"}')
    signature = base64.b64encode(_signing_key().sign(b'{"format": "rtvla-edge/bundle"}')).decode()
    path = root / "manifest.sig"
    path.write_text(json.dumps({"format": "rtvla-edge/signature", "algorithm": "ed25519", "key_id": "0" * 16,
                                "signature": signature}, indent=2))
    return path


def load_signature(root: Path):
    from rtvla_edge.runtime.signature import verify_signature

    public = _signing_key().public_key()
    return verify_signature(root, (root / "manifest.json").read_bytes(), [public])


def build_trusted_key(root: Path) -> Path:
    from cryptography.hazmat.primitives import serialization

    path = root / "signing.key.pub"
    path.write_bytes(_signing_key().public_key().public_bytes(serialization.Encoding.PEM,
                                                              serialization.PublicFormat.SubjectPublicKeyInfo))
    return path


def load_trusted_key(root: Path):
    from rtvla_edge.runtime.signature import load_public_keys

    return load_public_keys([root / "signing.key.pub"])


# --- vocabulary ------------------------------------------------------------------------------------
def build_vocabulary(root: Path) -> Path:
    from rtvla_edge.runtime.vocabulary import Vocabulary

    vocab = Vocabulary(tuple(range(0, 600, 3)), "ab" * 32, 1000, kept={"stop": [3], "text": 190},
                       source={"sequences": 10}, coverage={"share": 1.0})
    return vocab.save(root / "vocab.json")


def load_vocab(root: Path):
    from rtvla_edge.runtime.vocabulary import load_vocabulary

    return load_vocabulary(root / "vocab.json")


# --- recorder logs ---------------------------------------------------------------------------------
def build_log(root: Path) -> Path:
    from rtvla_edge.runtime.recorder import Recorder

    recorder = Recorder(max_frames=3)
    rng = np.random.default_rng(0)
    for i in range(3):
        frame = cv2.GaussianBlur(rng.integers(0, 255, (32, 64, 3), dtype=np.uint8), (5, 5), 0)
        recorder.record(frame, frame_id=10 * i, timestamp=i / 20, speed=5.0, target_points=[[10.0, 0.0], [20.0, 1.0]],
                        plan={"path": np.zeros((20, 2), np.float32), "latency_ms": 12.5, "deadline_missed": False,
                              "note": "ok", "flags": np.array([True, False])})
    path = recorder.dump(root / "log") / "log.json"
    # The dump's own clock, fixed: a derandomized run then mutates the same bytes on every machine.
    text = path.read_text()
    path.write_text(text.replace(json.loads(text)["created"], "2026-01-01T00:00:00.000000+00:00"))
    return path


def load_recorded_log(root: Path):
    from rtvla_edge.runtime.log_reader import load_log

    return load_log(root / "log")


def build_log_frame(root: Path) -> Path:
    return build_log(root).parent / "frames" / "000000.jpg"


# --- the CARLA agent's config, fleet results ---------------------------------------------------------
def build_agent_json(root: Path) -> Path:
    path = root / "agent.json"
    path.write_text(json.dumps({"bundle": "bundle", "providers": ["cpu"], "threads": 1, "deadline_ms": 50.0,
                                "record_frames": 200, "lat_ref": 0.0, "lon_ref": 0.0, "allow_downgrade": False}))
    return path


def build_agent_toml(root: Path) -> Path:
    path = root / "agent.toml"
    path.write_text('bundle = "bundle"\nproviders = ["cpu"]\nthreads = 1\ndeadline_ms = 50.0\n'
                    "# a comment [with [brackets]]\nlat_ref = 0.0\n")
    return path


def load_agent(name: str):
    def load(root: Path):
        from rtvla_edge.runtime.carla_agent import load_agent_options

        return load_agent_options(root / name)
    return load


def toml_mutations(seed: bytes):
    deep = st.sampled_from([b"x = " + b"[" * n + b"]" * n + b"\n" for n in (40, 1000, 100_000)]
                                     + [b"y = " + b"{a = " * 200 + b"1" + b"}" * 200 + b"\n"])
    return st.one_of(st.just(seed), deep.map(lambda bomb: seed + bomb)).flatmap(
        mutations.bytes_mutated)


def build_results(root: Path) -> Path:
    from rtvla_edge.fleet.explainer import ROW_FORMAT

    rows = [{"format": ROW_FORMAT, "key": f"log/{i}/bundle/8", "status": "ok" if i else "failed", "tokens": [1, 2],
             "text": "Go straight.", "error": None if i else "InputError: x"} for i in range(3)]
    path = root / "results.jsonl"
    path.write_text("".join(json.dumps(row) + "\n" for row in rows))
    return path


def load_results(root: Path):
    from rtvla_edge.fleet.results import ResultsFile

    with ResultsFile(root / "results.jsonl", retry_failed=True) as results:
        return len(results.status)


def results_mutations(seed: bytes):
    lines = seed.splitlines(keepends=True)
    row = json.loads(lines[1])
    return mutations.json_document(row).map(lambda line: lines[0] + line + b"\n" + lines[2]).flatmap(
        mutations.bytes_mutated)


LOADERS = [
    Loader("manifest", build_bundle, _json(), load_bundle),
    Loader("signature", build_signature, _json(), load_signature),
    Loader("trusted key", build_trusted_key, mutations.bytes_mutated, load_trusted_key),
    Loader("vocabulary", build_vocabulary, _json(), load_vocab),
    Loader("recorder log", build_log, _json(), load_recorded_log),
    Loader("log frame image", build_log_frame, mutations.hostile_image, load_recorded_log),
    Loader("agent config (json)", build_agent_json, _json(), load_agent("agent.json")),
    Loader("agent config (toml)", build_agent_toml, toml_mutations, load_agent("agent.toml")),
    Loader("fleet results", build_results, results_mutations, load_results),
]
