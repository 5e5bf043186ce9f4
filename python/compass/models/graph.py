"""The COMPASS multimodal graph and the paper's baselines, as one configurable module.

Symbols of the paper (Sec. III) and the modules here:

- ``E_i``: one encoder per modality, ``self.encoders[i]`` (2D/3D ResNet-18, SPEC.md 1);
  its output, average-pooled over the remaining time axis, is ``z_i`` of shape
  (B, N, D, s, s): one feature map per clip step (block).
- ``F_s``: projection into the current-state space O_s, ``self.project["s"]``, shared by the
  spatial modalities.
- ``F_m``: projection into the motion-pattern space O_m, ``self.project["m"]``, shared by every
  modality that maps there.
- ``G``: the aggregator, ``self.aggregate`` (two ConvGRUs, on the sequence and on its time
  reversal); ``P``: the prediction head, ``self.predict``; both shared across modalities.

Objectives (each a dense InfoNCE, :func:`compass.losses.dense_info_nce`):

- ``L_m`` (temporal): the temporal anchor's context steps, mapped by ``F_m`` and aggregated by
  ``G``, predict ``P`` the next steps recursively; positives are ``F_m(E_i)`` of every temporal
  modality at those steps.
- ``L_s`` (spatial): at each step, ``F_s(E_a)`` of the spatial anchor against ``F_s(E_i)`` of
  every other spatial modality at the same step and cell.
- ``L_sm`` (spatio-temporal): the spatial anchor's context through ``F_m`` and ``G`` predicts
  the temporal modalities' future ``F_m(E_i)``. The paper writes both ``F_m(G(.))`` and
  ``G(.) -> P``; here the GRU runs on ``F_m`` outputs, so that predictions and targets both
  live in O_m (SPEC.md 3.3).

Prediction is bidirectional as in MemDPC: the forward GRU predicts the last ``pred_steps``
steps from the others, the backward GRU the first ones from the reversed rest; the loss sums
both directions. Instance baselines (CMC, JOINT, DISJOINT) pool the maps spatially and contrast
modalities at the same step.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from compass.data.loader import rgb_to_float
from compass.losses import dense_info_nce
from compass.models.aggregator import BidirectionalConvGRU, ConvGRU
from compass.models.encoders import create_encoder
from compass.models.heads import PredictionHead, ProjectionHead

__all__ = ["GraphConfig", "MultimodalGraph"]


@dataclass(frozen=True)
class GraphConfig:
    """The graph of one method (see ``compass.methods`` for the presets).

    Attributes:
        spatial: Spatial modalities ("current state": RGB, depth, segmentation).
        temporal: Temporal modalities ("motion pattern": flow).
        anchor: The spatial anchor of L_s and L_sm.
        losses: Which objectives: ``m``, ``s``, ``sm`` (COMPASS), ``sm_intra`` (predict the
            anchor's own future, as CPC), ``instance`` (CMC/JOINT/DISJOINT).
        weights: Weight of each objective in the total loss.
        projection: ``compass`` (shared F_s and F_m), ``none`` (identity, CPC), ``per_modality``
            (CMC), ``shared`` (JOINT: one head), ``per_pair`` (DISJOINT).
        width: Encoder width multiplier.
        pred_steps: Steps predicted (P).
        proj_dim: Output size of projections (None: the encoder's).
        normalize: L2-normalise before scoring.
        temperature: Score temperature.
        gather: Under DDP, take negatives from every rank's batch (no effect in one process).
        encoder: The encoder family (``compass.models.list_encoders()``).
    """

    spatial: tuple[str, ...] = ("rgb", "depth")
    temporal: tuple[str, ...] = ("flow",)
    anchor: str = "rgb"
    losses: tuple[str, ...] = ("m", "s", "sm")
    weights: dict[str, float] = field(default_factory=lambda: {"m": 1.0, "s": 1.0, "sm": 1.0, "sm_intra": 1.0, "instance": 1.0})
    projection: str = "compass"
    width: float = 1.0
    pred_steps: int = 1
    proj_dim: int | None = None
    normalize: bool = False
    temperature: float = 1.0
    gather: bool = True
    encoder: str = "resnet18_2d3d"

    @property
    def modalities(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(self.spatial + self.temporal))


class MultimodalGraph(nn.Module):
    """Encoders, heads and objectives of a method; ``forward(batch)`` returns the losses.

    Args:
        config: The graph.

    Shape:
        batch[m]: (B, N, C, SL, H, W) per modality (uint8 RGB, float depth/flow, as the loader
        gives them); ``same_moment``: (B, B).
    """

    def __init__(self, config: GraphConfig) -> None:
        super().__init__()
        unknown = set(config.losses) - {"m", "s", "sm", "sm_intra", "instance"}
        if unknown:
            raise ValueError(f"unknown losses {sorted(unknown)}")
        if config.anchor not in config.spatial and any(l in config.losses for l in ("s", "sm", "sm_intra")):
            raise ValueError(f"anchor {config.anchor!r} must be a spatial modality")
        self.config = config
        self.encoders = nn.ModuleDict({m: create_encoder(config.encoder, m, width=config.width) for m in config.modalities})
        dim: int = int(getattr(next(iter(self.encoders.values())), "feature_dim"))
        out: int = config.proj_dim or dim
        self.dim = out
        p = config.projection
        if p == "compass":
            self.project = nn.ModuleDict({"s": ProjectionHead(dim, out), "m": ProjectionHead(dim, out)})
        elif p == "none":
            self.project = nn.ModuleDict()
            self.dim = dim
        elif p == "shared":
            self.project = nn.ModuleDict({"joint": ProjectionHead(dim, out)})
        elif p == "per_modality":
            self.project = nn.ModuleDict({m: ProjectionHead(dim, out) for m in config.modalities})
        elif p == "per_pair":
            self.project = nn.ModuleDict(
                {f"{a}__{b}__{side}": ProjectionHead(dim, out)
                 for a, b in itertools.combinations(config.modalities, 2) for side in (a, b)}
            )
        else:
            raise ValueError(f"unknown projection {p!r}")
        if any(l in config.losses for l in ("m", "sm", "sm_intra")):
            self.aggregate = BidirectionalConvGRU(self.dim, self.dim)
            self.predict = PredictionHead(self.dim)

    # ------------------------------------------------------------------ pieces

    def encode(self, batch: dict[str, torch.Tensor], modality: str) -> torch.Tensor:
        """z_m: (B, N, D, s, s), pre-ReLU (the contrastive targets)."""
        x = batch[modality]
        b, n = x.shape[:2]
        x = rgb_to_float(x) if modality == "rgb" else x.float()
        feats = self.encoders[modality](x.reshape(b * n, *x.shape[2:]))  # (B*N, D, T', s, s)
        feats = feats.mean(dim=2)  # pool the remaining time axis
        z: torch.Tensor = feats.reshape(b, n, *feats.shape[1:])  # (B, N, D, s, s)
        return z

    def _proj(self, name: str, z: torch.Tensor) -> torch.Tensor:
        return self.project[name](z) if name in self.project else z

    def _rollout(self, gru: ConvGRU, context: torch.Tensor, steps: int) -> torch.Tensor:
        """P's recursive prediction of `steps` steps after `context` (B, T, D, s, s)."""
        _, hidden = gru(F.relu(context))
        h = hidden[:, -1]
        preds = []
        cell = gru.cell_list[0]
        for _ in range(steps):
            p = self.predict(h)
            preds.append(p)
            h = cell(F.relu(p), h)
        return torch.stack(preds, dim=1)

    def _predictive(self, context_z: torch.Tensor, targets: list[torch.Tensor], same: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Forward and backward future prediction against each target sequence."""
        k = self.config.pred_steps
        n = context_z.shape[1]
        if n <= k:
            raise ValueError(f"clips of {n} steps cannot predict {k}: use more blocks")
        fwd = self._rollout(self.aggregate.agg_f, context_z[:, : n - k], k)
        bwd = self._rollout(self.aggregate.agg_b, torch.flip(context_z[:, k:], dims=[1]), k)
        losses, accs = [], []
        for t in targets:
            for pred, target in ((fwd, t[:, n - k:]), (bwd, torch.flip(t[:, :k], dims=[1]))):
                loss, acc = dense_info_nce(pred, target, same, self.config.normalize, self.config.temperature, self.config.gather)
                losses.append(loss)
                accs.append(acc)
        return torch.stack(losses).sum() / 2, torch.stack(accs).mean()

    def _instance(self, a: torch.Tensor, b: torch.Tensor, same: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """Instance-level contrast of two modalities at the same step (spatially pooled)."""
        pa = a.mean(dim=(-2, -1), keepdim=True)
        pb = b.mean(dim=(-2, -1), keepdim=True)
        return dense_info_nce(pa, pb, same, self.config.normalize, self.config.temperature, self.config.gather)

    # ------------------------------------------------------------------ objectives

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The weighted total ``loss`` and each objective's loss and top-1 accuracy."""
        cfg = self.config
        same = batch.get("same_moment")
        z = {m: self.encode(batch, m) for m in cfg.modalities}
        out: dict[str, torch.Tensor] = {}
        if "s" in cfg.losses:
            anchor = self._proj("s", z[cfg.anchor])
            parts = [dense_info_nce(anchor, self._proj("s", z[m]), same, cfg.normalize, cfg.temperature, cfg.gather)
                     for m in cfg.spatial if m != cfg.anchor]
            if parts:
                out["loss_s"] = torch.stack([p[0] for p in parts]).mean()
                out["acc_s"] = torch.stack([p[1] for p in parts]).mean()
        temporal_targets = [self._proj("m", z[m]) for m in cfg.temporal]
        if "m" in cfg.losses and cfg.temporal:
            out["loss_m"], out["acc_m"] = self._predictive(self._proj("m", z[cfg.temporal[0]]), temporal_targets, same)
        if "sm" in cfg.losses and cfg.temporal:
            out["loss_sm"], out["acc_sm"] = self._predictive(self._proj("m", z[cfg.anchor]), temporal_targets, same)
        if "sm_intra" in cfg.losses:
            own = self._proj("m", z[cfg.anchor])
            out["loss_sm_intra"], out["acc_sm_intra"] = self._predictive(own, [own], same)
        if "instance" in cfg.losses:
            parts = []
            for a, b in itertools.combinations(cfg.modalities, 2):
                if cfg.projection == "per_pair":
                    pa, pb = self.project[f"{a}__{b}__{a}"](z[a]), self.project[f"{a}__{b}__{b}"](z[b])
                elif cfg.projection == "shared":
                    pa, pb = self.project["joint"](z[a]), self.project["joint"](z[b])
                else:
                    pa, pb = self._proj(a, z[a]), self._proj(b, z[b])
                parts.append(self._instance(pa, pb, same))
            out["loss_instance"] = torch.stack([p[0] for p in parts]).mean()
            out["acc_instance"] = torch.stack([p[1] for p in parts]).mean()
        terms = [cfg.weights.get(name[5:], 1.0) * v for name, v in out.items() if name.startswith("loss_")]
        out["loss"] = torch.stack(terms).sum() if terms else torch.zeros((), requires_grad=True)
        return out
