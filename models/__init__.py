"""Pure numerics: fits on numpy arrays and pandas frames (no I/O)."""


class FitError(ValueError):
    """The data cannot support the requested fit; the message says what is needed."""
