"""User-facing errors: the CLI prints their message on one line and exits with code 2."""


class MobodyError(Exception):
    """A problem with the user's input or data, explained in one line."""


class UnknownTaskError(MobodyError, KeyError):
    """A task name that is not registered."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])
