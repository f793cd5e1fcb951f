"""DLPC checkpoints: weights + metadata, written atomically, loaded strictly.

File layout: the line ``DLPC-CHECKPOINT\\n``, the SHA-256 of the payload in hex and ``\\n``, then the
payload (``torch.save`` of a dict of plain values and float64 tensors, loaded with
``weights_only=True``). Truncation and corruption are caught by the digest; a wrong format
version, feature size, tensor shape or hyperparameter set raises ``ValueError`` with the reason.
"""

from __future__ import annotations

import hashlib
import io
from pathlib import Path
from typing import Any

import torch

from wmr_infra.files import atomic_write_bytes

from .config import DLPCConfig

__all__ = ["FORMAT_VERSION", "MAGIC", "save_checkpoint", "load_checkpoint", "WEIGHT_NAMES"]

FORMAT_VERSION = 2
"""2: obstacle barrier relative to each obstacle's safe radius (``barrier_margin``), Riccati initial weights."""
MAGIC = b"DLPC-CHECKPOINT\n"
WEIGHT_NAMES = tuple(DLPCConfig.weight_shapes(0))


def save_checkpoint(path: str | Path, weights: dict[str, torch.Tensor], *, config: DLPCConfig,
                    max_neighbours: int, scenario_family: str, training_steps: int, episodes: int = 0,
                    extra: dict[str, Any] | None = None) -> Path:
    """Write a checkpoint atomically; returns the path."""
    nz = DLPCConfig.feature_size(max_neighbours)
    doc = {
        "format_version": FORMAT_VERSION,
        "max_neighbours": int(max_neighbours),
        "feature_size": nz,
        "config": config.to_dict(),
        "scenario_family": str(scenario_family),
        "training_steps": int(training_steps),
        "episodes": int(episodes),
        "extra": dict(extra or {}),
        "weights": {k: weights[k].detach().to(torch.float64).clone().contiguous() for k in WEIGHT_NAMES},
    }
    _validate(doc, "in memory")
    buf = io.BytesIO()
    torch.save(doc, buf)
    payload = buf.getvalue()
    return atomic_write_bytes(path, MAGIC + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload)


def load_checkpoint(path: str | Path, *, max_neighbours: int | None = None) -> dict[str, Any]:
    """Read and check a checkpoint; ``ValueError`` with a clear message on any problem.

    ``max_neighbours``: the caller's neighbour slots K; it must not exceed the checkpoint's (the
    controller pads its neighbourhood to the checkpoint's K).
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"DLPC checkpoint {p} does not exist") from None
    if not raw.startswith(MAGIC):
        raise ValueError(f"{p} is not a DLPC checkpoint (bad header)")
    rest = raw[len(MAGIC):]
    digest, sep, payload = rest.partition(b"\n")
    if not sep or len(digest) != 64:
        raise ValueError(f"DLPC checkpoint {p} is truncated (no digest)")
    if hashlib.sha256(payload).hexdigest().encode() != digest:
        raise ValueError(f"DLPC checkpoint {p} is corrupt or truncated (digest mismatch)")
    try:
        doc = torch.load(io.BytesIO(payload), weights_only=True, map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - any unpickling failure is a corrupt file
        raise ValueError(f"DLPC checkpoint {p} cannot be read: {exc}") from None
    _validate(doc, str(p))
    if max_neighbours is not None and max_neighbours > doc["max_neighbours"]:
        raise ValueError(f"DLPC checkpoint {p} has {doc['max_neighbours']} neighbour slots but the scenario "
                         f"needs {max_neighbours}")
    return doc


def _validate(doc: Any, where: str) -> None:
    if not isinstance(doc, dict):
        raise ValueError(f"DLPC checkpoint {where}: payload is not a dict")
    version = doc.get("format_version")
    if version != FORMAT_VERSION:
        raise ValueError(f"DLPC checkpoint {where}: format version {version!r}, expected {FORMAT_VERSION}")
    needed = {"max_neighbours", "feature_size", "config", "scenario_family", "training_steps", "episodes",
              "extra", "weights"}
    missing = needed - set(doc)
    if missing:
        raise ValueError(f"DLPC checkpoint {where}: missing fields {sorted(missing)}")
    K = doc["max_neighbours"]
    if not isinstance(K, int) or K < 0:
        raise ValueError(f"DLPC checkpoint {where}: bad max_neighbours {K!r}")
    nz = DLPCConfig.feature_size(K)
    if doc["feature_size"] != nz:
        raise ValueError(f"DLPC checkpoint {where}: feature size {doc['feature_size']!r} does not match "
                         f"{K} neighbour slots (expected {nz})")
    try:
        DLPCConfig.from_dict(doc["config"])
    except (TypeError, ValueError) as exc:
        raise ValueError(f"DLPC checkpoint {where}: bad hyperparameters: {exc}") from None
    weights = doc["weights"]
    if not isinstance(weights, dict) or set(weights) != set(WEIGHT_NAMES):
        raise ValueError(f"DLPC checkpoint {where}: weights must be exactly {list(WEIGHT_NAMES)}")
    for name, shape in DLPCConfig.weight_shapes(K).items():
        t = weights[name]
        if not isinstance(t, torch.Tensor) or tuple(t.shape) != shape or t.dtype != torch.float64:
            got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
            raise ValueError(f"DLPC checkpoint {where}: weight {name} has shape {got}, expected {shape} (float64)")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"DLPC checkpoint {where}: weight {name} is not finite")
    if not isinstance(doc["training_steps"], int) or doc["training_steps"] < 0:
        raise ValueError(f"DLPC checkpoint {where}: bad training_steps {doc['training_steps']!r}")
