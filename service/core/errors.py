"""User-facing failures: one line that says what and where, never a traceback."""


class UserError(Exception):
    """A mistake in the user's input (file, option, name); the CLI prints its message and exits 2."""
