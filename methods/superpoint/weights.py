"""Weight files: the two public SuperPoint layouts, our own, and which file produced what.

Layouts (keys of the state dict, all mapped onto :class:`~methods.superpoint.model.SuperPointNet`):

* ``magicleap``: Magic Leap's ``superpoint_v1.pth`` (SuperPointPretrainedNetwork):
  ``conv1a.weight`` ... ``convDb.bias``, no batch norm. Non-commercial licence: never
  shipped, only loaded from a path the user gives.
* ``rpautrat``: the MIT PyTorch port ``superpoint_v6_from_tf.pth`` of rpautrat/SuperPoint:
  ``backbone.{0..3}.{0,1}.{conv,bn}.*`` (``backbone.{0..2}.2`` is a parameter-free
  max-pool), ``detector.{0,1}.{conv,bn}.*``, ``descriptor.{0,1}.{conv,bn}.*``; every
  conv is followed by ReLU (not the last of each head) and BatchNorm eps 1e-3.
* ``ofbench``: this package's own files, ``{"format": FORMAT, "state_dict": ..., "meta":
  ...}`` with the module's own keys (``conv1a.conv.weight``, ``conv1a.bn.running_mean``, ...).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from bench.errors import BenchError
from methods.superpoint.model import ENCODER, SuperPointNet

FORMAT = "ofbench-superpoint-v1"
SHIPPED_PATH = Path(__file__).parent / "weights" / "superpoint_ofbench_v1.pt"
_BN = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
_HEADS = {"detector": ("convPa", "convPb"), "descriptor": ("convDa", "convDb")}

#: SHA-256 of weight files we can name. The Magic Leap hash is the one published for
#: ``superpoint_v1.pth`` by a third party (not re-checked here: the file is not shipped).
KNOWN_SHA256: dict[str, str] = {
    "1cfc143f0651638d570e22e87b900854d8f81e028321666af9516dd542ea8570":
        "ofbench superpoint_ofbench_v1.pt (shipped)",
    "52b6708629640ca883673b5d5c097c4ddad37d8048b33f09c8ca0d69db12c40e":
        "magicleap superpoint_v1.pth",
}


@dataclass(frozen=True)
class WeightsInfo:
    """Where a network's weights came from (stored with every result via ``identity()``)."""

    path: str
    sha256: str
    layout: str
    known_as: str | None
    meta: dict[str, Any] = field(default_factory=dict)

    def identity(self) -> dict[str, Any]:
        return {"weights_file": Path(self.path).name, "weights_sha256": self.sha256,
                "weights_layout": self.layout, "weights_known_as": self.known_as}


def sha256_of(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def rpautrat_to_internal() -> dict[str, str]:
    """Key prefix map ``rpautrat prefix -> internal prefix`` (``backbone.0.0`` -> ``conv1a``)."""
    out = {f"backbone.{i // 2}.{i % 2}": name for i, name in enumerate(ENCODER)}
    for head, names in _HEADS.items():
        out.update({f"{head}.{j}": name for j, name in enumerate(names)})
    return out


def detect_layout(sd: dict[str, torch.Tensor]) -> str:
    """``"magicleap"``, ``"rpautrat"`` or ``"ofbench"`` from the keys; BenchError otherwise."""
    if "conv1a.weight" in sd:
        return "magicleap"
    if "backbone.0.0.conv.weight" in sd:
        return "rpautrat"
    if "conv1a.conv.weight" in sd:
        return "ofbench"
    sample = ", ".join(list(sd)[:3]) or "no keys"
    raise BenchError(f"not a SuperPoint state dict in a known layout (keys: {sample}, ...)")


def to_internal(sd: dict[str, torch.Tensor], layout: str) -> tuple[dict[str, torch.Tensor], bool]:
    """Rename a public-layout state dict to this module's keys; returns it and ``batch_norm``."""
    if layout == "ofbench":
        return dict(sd), "conv1a.bn.running_var" in sd
    if layout == "magicleap":
        # conv1a.weight -> conv1a.conv.weight
        return {f"{k.split('.')[0]}.conv.{k.split('.', 1)[1]}": v for k, v in sd.items()}, False
    prefixes = rpautrat_to_internal()
    out = {}
    for key, value in sd.items():
        prefix, _, rest = key.rpartition(".")  # e.g. backbone.0.1.bn | running_mean
        block, _, part = prefix.rpartition(".")  # backbone.0.1 | bn
        if block not in prefixes:
            raise BenchError(f"rpautrat-layout weights: unexpected key '{key}'")
        out[f"{prefixes[block]}.{part}.{rest}"] = value
    return out, True


def build_net(sd: dict[str, torch.Tensor], *, source: str = "state dict") -> SuperPointNet:
    """A :class:`SuperPointNet` (eval mode, float32) holding ``sd`` in any known layout."""
    layout = detect_layout(sd)
    internal, batch_norm = to_internal(sd, layout)
    net = SuperPointNet(batch_norm=batch_norm)
    expected = net.state_dict()
    missing = sorted(set(expected) - set(internal))
    extra = sorted(set(internal) - set(expected))
    if missing or extra:
        raise BenchError(f"{source}: {layout}-layout weights do not fit SuperPoint "
                         f"(missing {missing[:3]}, unexpected {extra[:3]})")
    for key, value in internal.items():
        if tuple(value.shape) != tuple(expected[key].shape):
            raise BenchError(f"{source}: '{key}' has shape {tuple(value.shape)}, "
                             f"expected {tuple(expected[key].shape)}")
    net.load_state_dict({k: v.to(expected[k].dtype) for k, v in internal.items()})
    return net.eval()


def load_weights(path: str | Path | None = None) -> tuple[SuperPointNet, WeightsInfo]:
    """Load a weight file of any known layout (None: the shipped weights).

    Raises:
        BenchError: the file is missing, not a torch file, or not a SuperPoint layout.
    """
    path = Path(path) if path is not None else SHIPPED_PATH
    if not path.is_file():
        hint = " (`bench train superpoint --export` builds it)" if path == SHIPPED_PATH else ""
        raise BenchError(f"SuperPoint weights not found: {path}{hint}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle/zip errors of many kinds: one clear line
        raise BenchError(f"{path} is not a readable torch weights file "
                         f"({type(exc).__name__})") from exc
    meta: dict[str, Any] = {}
    if isinstance(obj, dict) and obj.get("format") == FORMAT:
        meta, obj = dict(obj.get("meta", {})), obj["state_dict"]
    elif isinstance(obj, dict) and isinstance(obj.get("model"), dict):
        obj = obj["model"]  # training checkpoints of some ports wrap the state dict
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise BenchError(f"{path} does not hold a state dict of tensors")
    net = build_net(obj, source=str(path))
    sha = sha256_of(path)
    info = WeightsInfo(path=str(path), sha256=sha, layout=detect_layout(obj),
                       known_as=KNOWN_SHA256.get(sha), meta=meta)
    return net, info


def save_ofbench(net: SuperPointNet, path: Path, meta: dict[str, Any], *,
                 half: bool = False) -> str:
    """Write ``net`` in the ``ofbench`` format (float16 tensors if ``half``); returns SHA-256."""
    sd = {k: (v.half() if half and v.is_floating_point() else v.clone())
          for k, v in net.state_dict().items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"format": FORMAT, "state_dict": sd, "meta": meta}, path)
    return sha256_of(path)
