"""One error type for bad input: the CLI prints its message as one line and exits non-zero."""


class UserError(Exception):
    """A problem the user can fix (bad file, missing device, wrong flag). The message says how."""

    exit_code = 2
