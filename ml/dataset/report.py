"""What ``objreg data status`` and ``objreg data history`` print: read-only glances at a
:class:`~ml.dataset.versioning.DataRepo`, so no flow run (and no Prefect import) behind them."""

from __future__ import annotations

from ml.dataset.versioning import DataRepo


def status_text(repo: DataRepo) -> str:
    """One paragraph: version, whether data/ matches it, images and boxes per class."""
    lines = [repo.status().summary()]
    manifest = repo.manifest()
    if len(manifest):
        images = manifest.drop_duplicates("image")
        lines.append(f"{len(images)} images, {int(manifest['x1'].notna().sum())} boxes")
        known = manifest[manifest["role"] == "known"]
        counts = known.groupby(["class_name", "split"]).size().unstack(fill_value=0)
        lines.append(counts.to_string())
        unknown = manifest[manifest["role"] == "unknown"]["class_name"].nunique()
        if unknown:
            lines.append(f"{unknown} unknown-object kinds (trained as background)")
    return "\n".join(lines)


def history_text(repo: DataRepo) -> str:
    """Every recorded data version, newest first: version, commit, date, message."""
    rows = [f"{v.version}  {v.commit[:10]}  {v.date}  {v.message.strip()}" for v in repo.history()]
    return "\n".join(rows) if rows else "no data versions yet (run `objreg init`)"
