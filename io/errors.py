"""Errors a user sees.

Every failure caused by the user's input (a missing file, a video that cannot be decoded, a
capture SfM cannot register, a damaged project) raises :class:`UserError` with two parts:
what went wrong and what to do about it. The CLI prints both and exits with status 2 without a
traceback; the editor shows them in a dialog. Programming errors stay ordinary exceptions.
"""

from __future__ import annotations


class UserError(Exception):
    """A problem with the user's input, with a hint on how to fix it.

    Attributes:
        what: one sentence saying what is wrong (names the file or value concerned).
        fix: one sentence saying what the user can do.
    """

    def __init__(self, what: str, fix: str = "") -> None:
        self.what = what
        self.fix = fix
        super().__init__(f"{what} {fix}".strip())

    def __str__(self) -> str:  # shown as-is by the CLI and the editor
        return self.what if not self.fix else f"{self.what}\n  What to do: {self.fix}"


class InputError(UserError):
    """Input media (video, images, dataset files) is missing, unreadable or unusable."""


class ProjectError(UserError):
    """A project folder is missing, damaged, from a newer version, or would be overwritten."""


class ReconstructionError(UserError):
    """Structure-from-motion could not recover cameras from the capture."""
