"""Where ``objreg experiment open-set`` finds its shared data, checked before anything heavy is
imported or trained: a missing folder is one line within a second, not after a sim run."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class OpenSetFolders:
    """The ETH-80 folder, the fruit-detection folder, and that folder again as
    ``real_unknowns`` when it has a ``test/`` folder (its photos join the test as unknowns)."""

    eth80: Path
    fruit: Path
    real_unknowns: Path | None


def open_set_folders(root: Path, datasets: tuple[str, ...], eth80: Path | None,
                     real_unknowns: Path | None, background_photos: int) -> OpenSetFolders:
    """The folders for running ``datasets`` from workspace ``root``: the ones given, else
    ``../shared/data/{eth80,fruit-detection}`` beside the workspace.

    Raises:
        FileNotFoundError: a folder that is named or needed is missing (the message names it).
    """
    fruit = real_unknowns or root.parent / "shared" / "data" / "fruit-detection"
    folders = OpenSetFolders(eth80 or root.parent / "shared" / "data" / "eth80", fruit,
                             fruit if (fruit / "test").is_dir() else None)
    if real_unknowns is not None and folders.real_unknowns is None:
        raise FileNotFoundError(f"{real_unknowns}: no test/ folder of labelme photos")
    if background_photos and not (folders.fruit / "train").is_dir():
        raise FileNotFoundError(f"{folders.fruit}: no train/ folder of labelme photos for "
                                "--background-photos (give --real-unknowns)")
    if "eth80" in datasets and not folders.eth80.is_dir():
        raise FileNotFoundError(f"{folders.eth80}: ETH-80 folder not found (give --eth80)")
    return folders
