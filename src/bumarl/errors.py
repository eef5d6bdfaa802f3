"""The command's exceptions, in a module that imports nothing heavy.

:mod:`bumarl.cli` catches these around every command; defined here, the CLI imports torch only
inside the command that needs it, so ``bumarl version`` and ``--help`` start at once and a
Ctrl-C while torch loads ends the command like any other Ctrl-C (exit 130, one line).
"""


class RunError(ValueError):
    """A run cannot start as asked (the message says why and what is allowed)."""


class ConfigWarning(UserWarning):
    """A run folder's config holds a value that this version refuses for new runs."""


class StopRequested(Exception):
    """Raised at a boundary after Ctrl-C (or SIGTERM), once the checkpoint is saved."""
