"""The packaged real data (prcl/data): its folder inside the installed package, the names of
its similarity-matrix pairs, and a pair's file by name."""
from __future__ import annotations

from importlib import resources
from pathlib import Path

from ..errors import InputError

def packaged_data_dir() -> Path:
    """The folder of the packaged real data (prcl/data inside the installed package)."""
    try:
        p = Path(str(resources.files("prcl.data")))
        if p.is_dir():
            return p
    except Exception:  # pragma: no cover - fall back to the module path
        pass
    return Path(__file__).resolve().parent.parent / "data"


def packaged_datasets() -> list:
    """Names (file stems) of the packaged similarity-matrix pairs, sorted."""
    return sorted(p.stem for p in packaged_data_dir().glob("*.npz"))


def packaged_path(name: str) -> Path:
    """The .npz of a packaged dataset by name (stem, with or without .npz)."""
    stem = name[:-4] if name.endswith(".npz") else name
    p = packaged_data_dir() / f"{stem}.npz"
    if not p.is_file():
        raise InputError(f"no packaged dataset {name!r}; available: {', '.join(packaged_datasets())}")
    return p
