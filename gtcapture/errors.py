"""Project error types.  Every public entry point raises these (never `assert`) for bad input."""


class InputError(ValueError):
    """Input that does not match what was expected; the message names the source and the place.

    Subclasses `ValueError` so callers that only know the standard library can still catch it.
    """

    def __init__(self, message: str, *, source: str | None = None, line: int | None = None):
        where = ""
        if source is not None:
            where = f"{source}:{line}: " if line is not None else f"{source}: "
        super().__init__(where + message)
        self.source = source
        self.line = line


class FormatError(InputError):
    """A file whose contents break its format (truncated, unbalanced, wrong type, NaN)."""
