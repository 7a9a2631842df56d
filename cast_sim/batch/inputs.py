"""Finding the inputs of a batch: a folder of photos with siblings, or a CSV / JSONL manifest."""

from __future__ import annotations

import csv
import hashlib
import json
from dataclasses import dataclass, fields
from pathlib import Path

from cast_sim.errors import InputError

PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg")
MANIFEST_SUFFIXES = (".csv", ".jsonl")
COLUMNS = ("name", "photo", "depth", "masks", "intrinsics", "labels")
"""Manifest columns; ``name`` and ``photo`` are required, the others may be missing or empty."""
# Sibling files of NAME in a folder, by role, in order of preference.
SIBLINGS: dict[str, tuple[str, ...]] = {
    "depth": ("_depth.png", "_depth.npy", "_depth.npz", "_depth.exr"),
    "masks": ("_masks.png", "_masks.npz"),
    "intrinsics": ("_intrinsics.json",),
    "labels": ("_labels.json",),
}
_RESERVED_STEMS = ("_depth", "_masks")


@dataclass(frozen=True)
class BatchItem:
    """One input of a batch: a photo and its optional companions."""

    name: str
    """Scene name: the output goes to ``ROOT/NAME/``."""
    photo: Path
    """PNG or JPEG photo."""
    depth: Path | None = None
    """Depth map (16-bit PNG in depth-scale units, .npy/.npz metres, .exr)."""
    masks: Path | None = None
    """Instance masks (label PNG or .npz)."""
    intrinsics: Path | None = None
    """JSON ``{fx, fy, cx, cy}``."""
    labels: Path | None = None
    """JSON ``{mask id: label}``."""

    def files(self) -> dict[str, Path]:
        """The input files that exist for this item, by role."""
        return {
            f.name: getattr(self, f.name)
            for f in fields(self)
            if f.name != "name" and getattr(self, f.name) is not None
        }

    def input_hash(self) -> str:
        """SHA-256 over the role and the bytes of every input file (paths do not count)."""
        h = hashlib.sha256()
        for role, path in sorted(self.files().items()):
            h.update(role.encode() + b"\0")
            with open(path, "rb") as f:
                for chunk in iter(lambda: f.read(1 << 20), b""):
                    h.update(chunk)
            h.update(b"\0")
        return h.hexdigest()


def check_name(name: str, where: Path) -> str:
    """Return ``name`` if it can be a folder name under the output root, else raise InputError."""
    if not name or name in (".", "..") or name.startswith(".") or any(c in name for c in "/\\\0"):
        raise InputError(
            where,
            f"scene name {name!r} cannot be a folder name (expected a non-empty name without "
            "'/' or '\\' that does not start with '.')",
        )
    return name


def discover_inputs(input_path: str | Path) -> list[BatchItem]:
    """The inputs of a batch, in a stable order.

    Args:
        input_path: A folder holding ``NAME.png|jpg`` or ``NAME_rgb.png|jpg`` photos with optional
            siblings ``NAME_depth.png``, ``NAME_masks.png``, ``NAME_intrinsics.json``,
            ``NAME_labels.json``; or a ``.csv`` / ``.jsonl`` manifest with columns
            ``name, photo, depth, masks, intrinsics, labels`` (paths relative to the manifest).

    Returns:
        One item per photo, sorted by name for a folder, in file order for a manifest.

    Raises:
        InputError: The path does not exist, holds no photo, two photos share a name, or the
            manifest is malformed (missing or unknown column, missing file, duplicate name).
    """
    path = Path(input_path)
    if path.is_dir():
        return _from_folder(path)
    if not path.exists():
        raise InputError(path, "batch input not found (expected a folder or a .csv/.jsonl manifest)")
    if path.suffix.lower() == ".csv":
        return _from_records(path, _read_csv(path))
    if path.suffix.lower() == ".jsonl":
        return _from_records(path, _read_jsonl(path))
    raise InputError(
        path, f"batch input must be a folder or a manifest ({', '.join(MANIFEST_SUFFIXES)})"
    )


def _from_folder(folder: Path) -> list[BatchItem]:
    by_name: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if not p.is_file() or p.suffix.lower() not in PHOTO_SUFFIXES or p.name.startswith("."):
            continue
        stem = p.stem
        if stem.endswith(_RESERVED_STEMS):
            continue  # a depth map or a mask image, picked up as a sibling below
        name = stem.removesuffix("_rgb")
        if name in by_name:
            raise InputError(
                p, f"photo name {name!r} is also used by {by_name[name].name} (rename one of them)"
            )
        by_name[check_name(name, p)] = p
    if not by_name:
        raise InputError(
            folder,
            "no photos found (expected NAME.png|jpg or NAME_rgb.png|jpg, with optional "
            "NAME_depth.png, NAME_masks.png, NAME_intrinsics.json, NAME_labels.json)",
        )
    items = []
    for name in sorted(by_name):
        companions: dict[str, Path | None] = {}
        for role, suffixes in SIBLINGS.items():
            found = [folder / (name + s) for s in suffixes if (folder / (name + s)).is_file()]
            companions[role] = found[0] if found else None
        items.append(BatchItem(name=name, photo=by_name[name], **companions))
    return items


def _read_csv(path: Path) -> list[tuple[int, dict[str, str]]]:
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            reader = csv.DictReader(f)
            header = [h.strip() for h in (reader.fieldnames or [])]
            _check_columns(path, header)
            reader.fieldnames = header
            # Line 1 is the header; DictReader yields one dict per data row.
            return [
                (i + 2, {k: (v or "").strip() for k, v in row.items() if k is not None})
                for i, row in enumerate(reader)
                if any((v or "").strip() for v in row.values() if isinstance(v, str))
            ]
    except (UnicodeDecodeError, csv.Error) as e:
        raise InputError(path, f"not a readable CSV manifest ({e})") from None


def _read_jsonl(path: Path) -> list[tuple[int, dict[str, str]]]:
    records = []
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as e:
        raise InputError(path, f"not a UTF-8 JSONL manifest ({e})") from None
    for n, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as e:
            raise InputError(path, f"line {n}: not valid JSON ({e.msg})") from None
        if not isinstance(rec, dict):
            raise InputError(path, f"line {n}: expected a JSON object with keys {', '.join(COLUMNS)}")
        _check_columns(path, list(rec), line=n)
        records.append((n, {k: "" if v is None else str(v).strip() for k, v in rec.items()}))
    return records


def _check_columns(path: Path, columns: list[str], line: int | None = None) -> None:
    where = f"line {line}: " if line is not None else ""
    unknown = [c for c in columns if c not in COLUMNS]
    if unknown:
        raise InputError(
            path, f"{where}unknown column(s) {', '.join(unknown)} (valid: {', '.join(COLUMNS)})"
        )
    missing = [c for c in ("name", "photo") if c not in columns]
    if missing:
        raise InputError(
            path, f"{where}missing column(s) {', '.join(missing)} (columns: {', '.join(COLUMNS)})"
        )


def _from_records(manifest: Path, records: list[tuple[int, dict[str, str]]]) -> list[BatchItem]:
    base = manifest.parent
    items: list[BatchItem] = []
    seen: dict[str, int] = {}
    for line, rec in records:
        name = rec.get("name", "")
        if not name:
            raise InputError(manifest, f"line {line}: empty name")
        check_name(name, manifest)
        if name in seen:
            raise InputError(
                manifest, f"line {line}: duplicate name {name!r} (first on line {seen[name]})"
            )
        seen[name] = line
        paths: dict[str, Path | None] = {}
        for col in COLUMNS[1:]:
            value = rec.get(col, "")
            if not value:
                if col == "photo":
                    raise InputError(manifest, f"line {line}: empty photo for {name!r}")
                paths[col] = None
                continue
            p = Path(value).expanduser()
            p = p if p.is_absolute() else base / p
            if not p.is_file():
                raise InputError(manifest, f"line {line}: {col} file {value} not found (at {p})")
            paths[col] = p
        items.append(BatchItem(name=name, **paths))
    if not items:
        raise InputError(manifest, "manifest lists no inputs")
    return items
