"""The package's one error hierarchy.

Every error a user can cause is a subclass of `RtvlaError`; the CLI prints its message and exits 1
(usage errors exit 2, parity failures exit 3). Messages name the thing at fault (a file, an input,
a provider) and say what was expected and what was found.
"""

from __future__ import annotations


class RtvlaError(Exception):
    """Base of every error rtvla-edge raises on purpose."""


# --- configuration and profiles -----------------------------------------------------------------
class ProfileError(RtvlaError):
    """A model or target profile is unknown or malformed."""


class UnknownProfileError(ProfileError):
    """A profile name is neither built in nor a readable TOML file."""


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


class BundleIntegrityError(BundleError):
    """A file's sha256 does not match the manifest, or a path escapes the bundle directory."""


class ExportError(RtvlaError):
    """Export could not produce a bundle; nothing was written."""


class OutputDirError(ExportError):
    """The output directory exists and is not empty, or cannot be written."""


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
class DistillDataError(RtvlaError):
    """A distillation data folder is missing, malformed, or made for other model resolutions."""


# --- runtime -----------------------------------------------------------------------------------
class InputError(RtvlaError, ValueError):
    """A runtime input has the wrong rank, shape, dtype, or a non-finite or absurd value."""


class ProviderError(RtvlaError):
    """A requested onnxruntime execution provider is unavailable or did not load."""


class LogFormatError(RtvlaError):
    """A recorder dump is missing files or of a log version this version does not know."""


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
