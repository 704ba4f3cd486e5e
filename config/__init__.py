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


#: What a user's copy holds (`orthoglide init`): the machine, its drives' EDS and the example jobs.
EDITABLE = ("*.yaml", "*.eds", "jobs/*.yaml", "jobs/*.ngc")


def copy_shipped(directory: str | Path, overwrite: bool = False) -> list[Path]:
    """Write the shipped machine and example jobs into `directory`, laid out as shipped.

    The jobs name their machine and G-code relative to themselves (`../machine.yaml`), so
    the copy keeps the layout and they stay right. Refuses (FileExistsError naming them,
    nothing written) when any of the files exists, unless `overwrite`. Returns the files.
    """
    root = shipped("")
    names = sorted(p.relative_to(root) for pattern in EDITABLE for p in root.glob(pattern))
    targets = [Path(directory) / name for name in names]
    existing = [str(t) for t in targets if t.exists()]
    if existing and not overwrite:
        raise FileExistsError(17, f"holds {', '.join(existing)} already", str(directory))
    for name, target in zip(names, targets):
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes((root / name).read_bytes())
    return targets
