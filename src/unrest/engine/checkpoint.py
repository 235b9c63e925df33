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

import os
import re
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, TypeVar

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from unrest._version import __version__
from unrest.files import CheckpointError, atomic_path, atomic_write_json, read_json

FORMAT_VERSION = 1

M = TypeVar("M", bound=torch.nn.Module)

__all__ = [
    "FORMAT_VERSION",
    "CheckpointError",
    "check_module",
    "load_model_document",
    "load_module",
    "load_tensors",
    "load_weights",
    "save_model",
    "save_tensors",
    "tensor_shapes",
]


def save_tensors(path: Path, tensors: Mapping[str, torch.Tensor]) -> None:
    with atomic_path(path) as tmp:
        try:
            save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp))
        except SafetensorError as e:
            # A failed write (a full disk, the file-size limit) comes back as text only: its
            # errno made an OSError again, for the one-line error the CLI prints for those.
            code = re.search(r"os error (\d+)", str(e))
            if code is None:
                raise
            raise OSError(int(code.group(1)), os.strerror(int(code.group(1)))) from e


def _check_safetensors(path: Path) -> None:
    """Refuse, unread, anything but a safetensors file (a pickle, a torch.save zip)."""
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


def load_tensors(path: Path, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Load a safetensors file; anything else (a pickle, a torch.save zip) is refused unread."""
    _check_safetensors(path)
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


def tensor_shapes(path: Path) -> dict[str, list[int]]:
    """Name -> shape of every tensor in a safetensors file, from its header: nothing loaded."""
    _check_safetensors(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: list(f.get_slice(k).get_shape()) for k in f.keys()}  # noqa: SIM118
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path} is not a valid safetensors file ({e})") from e


def load_model_document(directory: Path, name: str) -> dict[str, Any]:
    """``NAME.json``: a table of this format with a ``spec`` table and an ``extra`` table."""
    path = directory / f"{name}.json"
    doc = read_json(path, CheckpointError)
    if not isinstance(doc, dict):
        raise CheckpointError(f"{path}: not a checkpoint document")
    if doc.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path}: format version {doc.get('format_version')!r} is not {FORMAT_VERSION}"
        )
    unknown = sorted(set(doc) - {"format_version", "package_version", "spec", "extra"})
    if unknown:
        raise CheckpointError(f"{path}: unknown key(s) {', '.join(map(repr, unknown))}")
    for key in ("spec", "extra"):
        if not isinstance(doc.get(key), dict):
            raise CheckpointError(f"{path}: {key!r} must be a table, got {doc.get(key)!r:.60}")
    return doc


def check_module(directory: Path, name: str, make: Callable[[], torch.nn.Module]) -> None:
    """Refuse (``CheckpointError``) a spec that disagrees with its weights: the module ``make``
    builds is built on the meta device (no memory) and its tensors' shapes compared with the
    header of ``NAME.safetensors``, so an edited context, width or dimension is refused before
    anything is allocated."""
    where = f"{directory / name}.json"
    have = tensor_shapes(directory / f"{name}.safetensors")
    try:
        with torch.device("meta"):
            skeleton = make()
    except (TypeError, ValueError) as e:  # a spec the model's own checks refuse
        raise CheckpointError(f"{where}: {e}") from None
    want = {k: list(v.shape) for k, v in skeleton.state_dict().items()}
    if want != have:
        diff = sorted(k for k in want.keys() | have.keys() if want.get(k) != have.get(k))
        k = diff[0]
        raise CheckpointError(
            f"{where}: its spec does not fit {name}.safetensors ({len(diff)} tensor(s) differ; "
            f"{k}: {want.get(k, 'absent')} by the spec, {have.get(k, 'absent')} in the file)"
        )


def load_module(
    directory: Path, name: str, make: Callable[[], M], device: str | torch.device = "cpu"
) -> M:
    """The module ``make`` builds, with ``NAME.safetensors`` loaded into it, once
    ``check_module`` has found the spec to fit the weights."""
    check_module(directory, name, make)
    module = make().to(device)
    load_weights(directory, name, module, device)
    return module


def load_weights(
    directory: Path, name: str, module: torch.nn.Module, device: str | torch.device = "cpu"
) -> None:
    state = load_tensors(directory / f"{name}.safetensors", device)
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{directory / name}.safetensors does not fit its spec: {e}") from e
