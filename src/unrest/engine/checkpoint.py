"""Checkpoints: safetensors weights plus a JSON document, never a pickle.

A saved model is ``NAME.safetensors`` (tensors only; loading it cannot run code) beside
``NAME.json`` (format version, package version, the spec that rebuilds the module, and any
statistics such as normalisation). Every file is written atomically (``unrest.files``), so an
interrupted write leaves the previous file intact and never a torn one.

Deviation note: the authors' checkpoints pickle model classes and the whole raw dataset, so
loading one runs code and needs their source tree (github.com/Emiyalzn/CoRL24-UNREST,
docs/method.md §6). Ours hold tensors and JSON only, and a pickle where weights belong is refused.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from unrest._version import __version__
from unrest.files import CheckpointError, atomic_path, atomic_write_json, read_json

FORMAT_VERSION = 1

__all__ = [
    "FORMAT_VERSION",
    "CheckpointError",
    "load_model_document",
    "load_tensors",
    "load_weights",
    "save_model",
    "save_tensors",
]


def save_tensors(path: Path, tensors: Mapping[str, torch.Tensor]) -> None:
    with atomic_path(path) as tmp:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp))


def load_tensors(path: Path, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Load a safetensors file; anything else (a pickle, a torch.save zip) is refused unread."""
    if not path.is_file():
        raise CheckpointError(f"missing weights file: {path}")
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(9)
    # safetensors starts with a little-endian u64 header length, then the JSON header's '{'.
    # Anything else (a pickle starts with 0x80, a torch.save archive with 'PK') is refused
    # before any parser sees it.
    header_len = int.from_bytes(head[:8], "little") if len(head) == 9 else -1
    if not (0 < header_len <= size - 8 and head[8:9] == b"{"):
        kind = (
            "a torch.save archive"
            if head[:2] == b"PK"
            else "a pickle"
            if head[:1] == b"\x80"
            else "truncated or of another format"
        )
        raise CheckpointError(
            f"{path} is not a safetensors file (it is {kind}); unrest never unpickles: "
            "re-create this run's artifacts"
        )
    try:
        return load_file(str(path), device=str(device))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path} is not a valid safetensors file ({e})") from e


def save_model(
    directory: Path,
    name: str,
    module: torch.nn.Module,
    spec: Mapping[str, Any],
    extra: Mapping[str, Any] | None = None,
) -> None:
    """Write ``NAME.safetensors`` then ``NAME.json``; the JSON last marks the pair complete."""
    save_tensors(directory / f"{name}.safetensors", module.state_dict())
    atomic_write_json(
        directory / f"{name}.json",
        {
            "format_version": FORMAT_VERSION,
            "package_version": __version__,
            "spec": dict(spec),
            "extra": dict(extra or {}),
        },
    )


def load_model_document(directory: Path, name: str) -> dict[str, Any]:
    doc = read_json(directory / f"{name}.json")
    if not isinstance(doc, dict) or doc.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{directory / name}.json: format version {doc.get('format_version')!r} "
            f"is not {FORMAT_VERSION}"
            if isinstance(doc, dict)
            else f"{directory / name}.json: not a checkpoint document"
        )
    return doc


def load_weights(
    directory: Path, name: str, module: torch.nn.Module, device: str | torch.device = "cpu"
) -> None:
    state = load_tensors(directory / f"{name}.safetensors", device)
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{directory / name}.safetensors does not fit its spec: {e}") from e
