"""recon: photogrammetry from a folder of photographs, on the CPU."""

__version__ = "0.1.0"


class ReconError(Exception):
    """An error a user can act on: the message names the file or option and the reason."""


class OptionError(ReconError):
    """A bad option, preset or command-line value: reported before any work, exit status 2."""


class Interrupted(KeyboardInterrupt):
    """The run was asked to stop (SIGTERM); its work so far is kept."""
