"""The one publish transaction of a bundle, shared by export and the precision passes.

    prepare():  remove a crashed run's leftovers, check the target (guarded --force), load the
                signing key: every refusal comes before minutes of work
    staged():   a hidden sibling to build in; when the body returns: sign, check the target
                again (it may have changed meanwhile), swap in. An error, SIGINT or SIGTERM
                removes the staging directory and leaves the target as it was.
"""

from __future__ import annotations

import shutil
from contextlib import contextmanager
from pathlib import Path

from rtvla_edge.publish import check_target, remove_stale, staging, swap_in, terminate_as_exit
from rtvla_edge.runtime.manifest import is_bundle_dir
from rtvla_edge.runtime.signature import load_private_key, sign_manifest


def check_output_dir(out: Path, force: bool, inputs=()) -> None:
    """What export may write or, with `force`, replace (rtvla_edge.publish.check_target)."""
    check_target(out, force=force, is_ours=is_bundle_dir, kind="bundle", inputs=inputs)


class Publication:
    """A bundle about to be published at `out`; `inputs`: (what, path) of everything the run reads,
    which --force must never replace."""

    def __init__(self, out: Path, *, force: bool, inputs=(), sign=None, progress=lambda message: None):
        self.out, self.force, self.inputs, self.progress = Path(out), force, list(inputs), progress
        self.signing_key = None
        self._sign = sign

    def prepare(self) -> "Publication":
        for line in remove_stale(self.out):  # first: a crashed swap's bundle, put back, is what --force would replace
            self.progress(line)
        check_output_dir(self.out, self.force, self.inputs)
        if self._sign is not None:  # a bad key fails now, not after minutes of export
            self.signing_key = load_private_key(self._sign)
        return self

    @contextmanager
    def staged(self):
        """The staging directory; published when the body returns."""
        with terminate_as_exit():  # SIGTERM unwinds like SIGINT: the finally below removes the staging dir
            built = staging(self.out)
            try:
                yield built
                if self.signing_key is not None:
                    self.progress(f"sign manifest.json with key {sign_manifest(built, self.signing_key)}")
                self.progress(f"save {self.out}")
                check_output_dir(self.out, self.force, self.inputs)  # again: the directory may have changed meanwhile
                swap_in(built, self.out)
            finally:
                if built.exists():
                    shutil.rmtree(built, ignore_errors=True)
