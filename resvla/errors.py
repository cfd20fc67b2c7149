"""Errors a user can fix. The CLI prints them as one line, never as a traceback."""


class UserError(Exception):
    """A mistake in input the user controls: a path, a name, a config, a dataset."""
