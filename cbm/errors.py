"""Errors of cbm. `InputError` is the user's fault (bad file, bad option): the CLI prints its message as one
line and exits 2."""


class CbmError(Exception):
    """Base of cbm errors."""


class InputError(CbmError, ValueError):
    """Bad input; the message names the file/field and what was expected."""


class SessionError(CbmError):
    """A session folder is missing, corrupt or does not match what was asked (the CLIs exit 2)."""
