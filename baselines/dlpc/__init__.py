"""DLPC: distributed learning-based predictive control (Zhang et al., T-RO 2025), batched in PyTorch
(``learner``) and as a compiled sweep of the same maths (``kernel``, ``backend="native"``, the default
where it applies); both call the per-robot maths written once in ``maths`` and ``terms``.

See ``docs/dlpc.md``. Public API: :class:`DLPCController`, :class:`DLPCConfig`,
:func:`save_checkpoint`, :func:`load_checkpoint`, :func:`train`, :data:`PRETRAINED_CASE3`,
:data:`PRETRAINED_FAMILY`.
"""

from pathlib import Path

from .checkpoint import FORMAT_VERSION, load_checkpoint, save_checkpoint
from .config import DLPCConfig
from .controller import DLPCController

PRETRAINED_CASE3 = Path(__file__).with_name("pretrained") / "case3.dlpc"
"""Checkpoint trained on case3 with ``formation-train dlpc --scenario case3`` (see docs/dlpc.md)."""
PRETRAINED_FAMILY = Path(__file__).with_name("pretrained") / "family.dlpc"
"""General checkpoint (K = 8 neighbour slots, both plants) trained on the training split of
``sweeps/learned-family.toml`` with ``formation-train dlpc --family`` (see docs/dlpc.md)."""

__all__ = ["DLPCController", "DLPCConfig", "save_checkpoint", "load_checkpoint", "FORMAT_VERSION",
           "PRETRAINED_CASE3", "PRETRAINED_FAMILY", "train"]


def train(*args, **kwargs):
    from .train import train as _train

    return _train(*args, **kwargs)
