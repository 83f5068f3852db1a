"""recon: photogrammetry from a folder of photographs, on the CPU."""

__version__ = "0.1.0"


class ReconError(Exception):
    """An error a user can act on: the message names the file or option and the reason."""
