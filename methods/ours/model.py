"""The feature-reliability CNN of thesis 2.6.2 and its weight files.

Input: ``(N, 1, 32, 32)`` float32 patches (zero mean, unit variance, see
:mod:`methods.ours.patches`). Output: ``(N,)`` reliability scores ``s_i`` in [0, 1]
(eq. 6). Layers: Conv 1->16 3x3 + ReLU + 2x2 max-pool; Conv 16->32 3x3 + ReLU + 2x2
max-pool; FC 2048->64 + ReLU + dropout 0.2; FC 64->1 + sigmoid. ``padding=1`` keeps
32x32 -> 16x16 -> 8x8, so the flattened map is 8*8*32 = 2048 and the network has
exactly 136,001 trainable parameters (checked on every construction).
"""

from __future__ import annotations

import hashlib
import json
import pickle
from pathlib import Path
from typing import Any

import torch
from torch import nn

from bench.errors import BenchError

PATCH_SIZE = 32
N_PARAMS = 136_001  # thesis 3.6
WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_WEIGHTS = WEIGHTS_DIR / "ours_v2.pt"  # = the estimator's shipped weights


class ModelError(BenchError):
    """The network or its weight file does not match the thesis architecture."""


class FeatureScoreNet(nn.Module):
    """Lightweight patch scorer (thesis fig. 9). ``forward`` returns probabilities."""

    def __init__(self) -> None:
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(1, 16, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(16, 32, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
        )
        self.head = nn.Sequential(
            nn.Flatten(), nn.Linear(2048, 64), nn.ReLU(), nn.Dropout(0.2), nn.Linear(64, 1),
        )
        check_param_count(self)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, 1, 32, 32)`` patches -> ``(N,)`` pre-sigmoid outputs f_theta (eq. 6)."""
        return self.head(self.features(x)).squeeze(1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, 1, 32, 32)`` patches -> ``(N,)`` scores in [0, 1]."""
        return torch.sigmoid(self.logits(x))


def count_params(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def check_param_count(model: nn.Module) -> None:
    """Raise :class:`ModelError` unless ``model`` has exactly :data:`N_PARAMS` parameters."""
    n = count_params(model)
    if n != N_PARAMS:
        raise ModelError(f"feature-score network has {n} parameters, the thesis's has {N_PARAMS}")


def flops_per_patch(model: nn.Module | None = None) -> int:
    """FLOPs of one 32x32 inference as counted by ``torch.utils.flop_counter``.

    The counter counts 2 per multiply-accumulate of convolutions and matrix products
    (activations, pooling and the sigmoid are not counted).
    """
    from torch.utils.flop_counter import FlopCounterMode

    model = (model or FeatureScoreNet()).eval()
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(torch.zeros(1, 1, PATCH_SIZE, PATCH_SIZE))
    return int(counter.get_total_flops())


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file (identifies the weights a result was computed with)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def save_weights(model: FeatureScoreNet, path: Path, meta: dict[str, Any]) -> None:
    """Write ``{"state_dict", "meta_json"}`` to ``path`` (meta: JSON-serialisable).

    The metadata travels as a JSON string so the file loads with ``weights_only=True``.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    torch.save({"state_dict": state, "meta_json": json.dumps(meta, default=float)}, path)


def load_weights(path: str | Path) -> tuple[FeatureScoreNet, dict[str, Any]]:
    """The network in eval mode with the weights of ``path``, and the file's metadata.

    Raises:
        ModelError: missing, unreadable or mismatched weight file.
    """
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: weight file not found (train with `bench train ours`)")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        model = FeatureScoreNet()
        model.load_state_dict(blob["state_dict"])
    except (RuntimeError, KeyError, TypeError, OSError, EOFError,
            pickle.UnpicklingError) as exc:
        raise ModelError(f"{path}: not a feature-score weight file ({exc})") from exc
    return model.eval(), json.loads(blob.get("meta_json", "{}"))
