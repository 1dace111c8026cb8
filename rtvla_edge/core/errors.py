"""The package's one error hierarchy.

Every error a user can cause is a subclass of `RtvlaError`; the CLI prints its message and exits 1
(usage errors exit 2, parity failures exit 3). Messages name the thing at fault (a file, an input,
a provider) and say what was expected and what was found.
"""

from __future__ import annotations


class RtvlaError(Exception):
    """Base of every error rtvla-edge raises on purpose."""


class FileFormatError(RtvlaError):
    """A file a user or a vehicle handed in breaks what its reader accepts: not a regular file, over
    its size cap, not UTF-8 or JSON, nested too deeply, a field of the wrong type or range, a path
    that leaves its folder (`core.untrusted`, `core.schema`). The domain errors below that loaders
    raise (LogFormatError, VocabError, SourceFormatError, ...) are kinds of it, so one `except`
    catches every refused file. `field` is the path of the field at fault (`frames[3].speed`), ""
    when the file as a whole is refused."""

    def __init__(self, message: str, field: str = ""):
        super().__init__(message)
        self.field = field


# --- configuration and profiles -----------------------------------------------------------------
class ProfileError(RtvlaError):
    """A model or target profile is unknown or malformed."""


class UnknownProfileError(ProfileError):
    """A profile name is neither built in nor a readable TOML file."""


class ProfileFileError(ProfileError, FileFormatError):
    """A profile .toml file given by path is unreadable, too large, nested too deeply or not TOML."""


class ConfigError(ProfileError):
    """A model configuration has a missing, extra or inconsistent field."""


# --- checkpoints --------------------------------------------------------------------------------
class CheckpointError(RtvlaError):
    """A checkpoint file fails its contract (design.md section 2)."""


class CheckpointNotFoundError(CheckpointError):
    pass


class CheckpointTruncatedError(CheckpointError):
    """Empty, truncated or otherwise unreadable as a torch archive."""


class NotACheckpointError(CheckpointError):
    """Readable, but not a dict of the shape a checkpoint has."""


class UnsafeCheckpointError(CheckpointError):
    """The pickle asks for globals outside torch's weights-only allow-list (it could run code)."""


class StateDictMismatchError(CheckpointError):
    """Unknown keys, missing keys or shape mismatches against the model the config describes."""


class NonFiniteWeightsError(CheckpointError):
    pass


# --- bundles, export and parity ---------------------------------------------------------------
class BundleError(RtvlaError):
    """A deployment bundle is missing, tampered with, or of a schema this version does not know."""


class BundleIntegrityError(BundleError, FileFormatError):
    """A file's sha256 does not match the manifest, a path escapes the bundle directory, or the
    manifest is not the one its graphs were exported with (the digest they carry differs)."""


class ManifestSchemaError(BundleError, FileFormatError):
    """manifest.json is over its size cap, not JSON, nested too deeply, or a field the runtime reads
    is missing or of the wrong type or range; `field` names it ("" for the file as a whole)."""


class SignatureError(BundleError, FileFormatError):
    """Trusted keys were given and the bundle is unsigned, signed by another key, or its signature
    does not verify; or a signing key cannot be read."""


class ExportError(RtvlaError):
    """Export could not produce a bundle; nothing was written."""


class OutputDirError(ExportError):
    """The output directory exists and is not empty, or cannot be written."""


class PrecisionError(RtvlaError):
    """A precision is unknown, or one the chosen target cannot run well (fp16 on a CPU provider)."""


class CalibrationError(ExportError):
    """A calibration folder holds no readable image, or fewer than the samples asked for.

    Calibration never falls back to synthetic scenes on its own: the user chose a folder.
    """


class ImageFolderError(RtvlaError):
    """An `--images` folder holds no readable image."""


class ParityError(RtvlaError):
    """The ONNX bundle does not compute what the checkpoint computes (exit code 3)."""

    def __init__(self, message: str, report: object = None):
        super().__init__(message)
        self.report = report


# --- machine resources ---------------------------------------------------------------------------
class ResourceError(RtvlaError):
    """The machine lacks the free disk or memory a job needs; refused before anything was written."""


# --- distillation ------------------------------------------------------------------------------
class DistillDataError(FileFormatError):
    """A distillation data folder is missing, malformed, or made for other model resolutions."""


# --- commentary vocabularies -------------------------------------------------------------------
class VocabError(FileFormatError):
    """A vocabulary file is unreadable, malformed, or breaks the decoder's contract (a stop or
    prompt id missing, an id beyond the tokenizer or the model)."""


class VocabTokenizerError(VocabError):
    """A vocabulary was built with another tokenizer than the one it is used with (hash mismatch)."""


# --- runtime -----------------------------------------------------------------------------------
class InputError(RtvlaError, ValueError):
    """A runtime input has the wrong rank, shape, dtype, or a non-finite or absurd value."""


class AgentConfigError(InputError, FileFormatError):
    """The CARLA agent's config file (.json / .toml) is unreadable or holds an option of the wrong type."""


class HeldOutTextError(InputError, FileFormatError):
    """The held-out text the language gates are measured on (`--text FILE`) is not a regular file,
    over its cap, not UTF-8, empty, or too short to hold one next-token prediction."""


class ProviderError(RtvlaError):
    """A requested execution provider or backend (onnxruntime's, OpenVINO) is unavailable or did not load."""


class BackendUnavailableError(ProviderError):
    """A requested backend's package is not installed or not importable (e.g. `openvino`)."""


class BackendUnsupportedError(ProviderError):
    """A requested backend cannot run this graph: it failed to compile it, or the runner needs a
    feature only onnxruntime has (the KV decoder steps through onnxruntime's IO binding)."""


class LogFormatError(FileFormatError):
    """A recorder dump is missing files, of a log version this version does not know, or holds a
    field, a frame image or a path its reader refuses."""


class LogWriteError(RtvlaError):
    """A recorder dump could not be written (target exists and is not empty, or a write failed).

    Nothing is left behind: the dump is written next to the target and renamed into place.
    """


# --- drive (annotated replays of videos and image folders) ---------------------------------------
class VideoReadError(RtvlaError):
    """An input video does not exist, cannot be opened, or holds no decodable frame."""


class OutputWriteError(RtvlaError):
    """An output file (an annotated video, a JSON-lines file) exists or cannot be written.

    Nothing is left behind: outputs are written next to the target and renamed into place.
    """


# --- weights interchange (rtvla-edge import) ------------------------------------------------------
class WeightsImportError(RtvlaError):
    """Published weights could not become a checkpoint; nothing was written. Names the file (and
    the tensor, where one is at fault)."""


class SourceFormatError(WeightsImportError, FileFormatError):
    """The source is no format `import` reads, or a format it reads holding another architecture."""


class SourceConfigMismatchError(WeightsImportError):
    """The source's own config (config.json, GGUF metadata) disagrees with the target architecture."""


class MissingShardError(WeightsImportError):
    """A sharded safetensors index names a file that is not there."""


class SourceTensorError(WeightsImportError):
    """A source tensor has a shape that does not fit, is missing, or is left over unaccounted."""


class UnsupportedTensorTypeError(WeightsImportError):
    """A GGUF tensor is stored in a type that cannot be dequantized to fp32 here."""


class LoraMismatchError(WeightsImportError):
    """A PEFT LoRA pair does not fit its base weight (ranks or widths disagree)."""


# --- fleet (jobs over many logs or samples, in-process or on Ray) -------------------------------
class FleetError(RtvlaError):
    """A fleet job (`explain` over many logs, `distill-data --teacher-targets`) cannot start or go on."""


class EngineUnavailableError(FleetError):
    """`--engine ray` without Ray installed (the `fleet` extra), or a Ray cluster that cannot be reached."""


class ResultsFileError(FleetError, FileFormatError):
    """A results file is not one a fleet job wrote, is held by another run, or cannot be written."""


class WorkerMismatchError(FleetError):
    """A worker read another bundle or teacher than the driver did (a cluster node with other files)."""


class TeacherTargetsError(DistillDataError):
    """Teacher targets are missing or malformed, or were made by another teacher, from other data,
    for another student size or at another KL temperature."""
