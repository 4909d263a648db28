"""The one exception type users see: its message says what went wrong and what to do."""


class IsoSRError(Exception):
    """Bad input or an impossible request; the CLI prints it as one line and exits non-zero,
    the Blender operators turn it into a report."""
