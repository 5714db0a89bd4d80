"""The example scenario files shipped with the dispatcher (scenario-format.md)."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["names", "path"]


def names() -> list[str]:
    """Names of the shipped scenarios, without the ``.json`` suffix."""
    files = resources.files(__name__)
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".json"))


def path(name: str) -> Path:
    """Filesystem path of the shipped scenario ``name``; KeyError if there is none."""
    if name not in names():
        raise KeyError(name)
    return Path(str(resources.files(__name__).joinpath(f"{name}.json")))
