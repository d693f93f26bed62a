"""Finding shipped files (config/) from a checkout, an editable install or a plain install."""

from __future__ import annotations

from importlib import resources
from pathlib import Path


def config_path(name: str | Path, base_dir: Path | None = None) -> Path:
    """Resolve a config file name.

    Order: an existing path as given (absolute, or relative to the working directory), then
    relative to ``base_dir`` (the directory of the config that names it), then the shipped
    ``config/`` files (package ``ehss_rt.config_data``). Raises FileNotFoundError.
    """
    path = Path(name)
    if path.is_file():
        return path
    if base_dir is not None and (base_dir / path).is_file():
        return base_dir / path
    # installed, or a checkout (ehss_rt/__init__.py maps its config/ to this name)
    shipped = resources.files("ehss_rt.config_data") / path.name
    if shipped.is_file():
        return Path(str(shipped))
    raise FileNotFoundError(f"config file not found: {name}")
