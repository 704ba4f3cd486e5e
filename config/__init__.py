"""The files the controller ships: the default machine, the drive's EDS and the example jobs.

This folder is installed as the package `orthoglide.data`, so that a wheel carries the
files and code finds them through `importlib.resources` wherever the package lives.
"""

from importlib.resources import files
from pathlib import Path

DEFAULT_MACHINE = "machine.yaml"
DRIVE_EDS = "orthoglide-drive.eds"


def shipped(name: str) -> Path:
    """The path of a shipped file, e.g. `shipped("jobs/paper-circle.yaml")`."""
    return Path(str(files(__name__).joinpath(name)))
