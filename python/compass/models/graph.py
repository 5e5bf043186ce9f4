"""The COMPASS multimodal graph and the paper's baselines, as one configurable module.

The paper's symbols (Ma et al. 2022, Sec. III) and the modules that hold them:

- ``E_i``: one encoder per modality, ``self.encoders[i]`` (the 2D/3D ResNet-18,
  :mod:`compass.models.encoders`). Its output, average-pooled over the remaining time axis, is
  ``z_i`` of shape (B, N, D, s, s): one signed (pre-ReLU) feature map per clip step.
- ``F_s``: the projection into the current-state space O_s, ``self.project["s"]``, shared by
  every spatial modality ("the modules in shaded gray share weights among all modalities",
  caption of the connection-type figure).
- ``F_m``: the projection into the motion-pattern space O_m, ``self.project["m"]``, shared by
  every modality that maps there.
- ``G``: the aggregator, ``self.aggregate``: the "bidirectional ConvGRU" of Sec. IV, which the
  code lineage (MemDPC, and the ``agg_f_flow`` / ``agg_b_flow`` keys of the released
  checkpoint) realises as two independent GRUs, one on the sequence and one on its time
  reversal. Shared across modalities, as the paper says.
- ``P``: the prediction head, ``self.predict`` (the "two-layer CNN"), shared.

The default graph follows the paper's text; each place where this package once read it
differently is an option of :class:`GraphConfig` (``GRAPH_OPTIONS``, whose first values are the
defaults of the library and of the command line alike), and ``GRAPH_VARIANTS["legacy"]`` sets
every option as the first release (compass 0.1.0) had it; ``compass.methods.legacy_config``
(``--graph-variant legacy``) adds what the first release's presets differed in (the instance
baselines' scoring, the RGB ablation's intra-modal term, CPC's backward direction):

``aggregate`` -- where G sits.
    ``"before_projection"`` (default): G aggregates the encoder's embeddings and ``F_m`` maps the
    context into O_m, then ``P`` predicts: ``z_hat = P(F_m(G(relu(z_t..z_t+dt))))``. This joins
    Sec. III-A, "``F_m(G({M_s,t, ..., M_s,t+dt}))`` -> O_m", with Sec. III-B, "``G([z_a,t, ...])
    -> c_a``, ``P(c_a) -> z_hat_a``", and is how the released VO code consumes the GRU (it
    feeds ``relu(backbone_flow(x))`` straight into ``agg_f_flow``), so reference GRU weights land
    where they were trained. ``"after_projection"`` (legacy): ``P(G(relu(F_m(z))))``.
    The paper does not say how a prediction re-enters G for a second future step; here, as in
    DPC, ``P``'s output is fed back through G's cell, which needs O_m as wide as the encoder
    when ``pred_steps > 1`` (the paper's own run predicts one step).
``st_anchors`` -- which spatial modalities are aggregated for L_sm.
    ``"all_spatial"`` (default): every spatial modality, as in "``{M_s,t, ...}^{i in [1,n]}``"
    (Sec. III-A), each its own L_sm term. ``"anchor"`` (legacy): the spatial anchor alone.
``spatial_loss`` -- the granularity of L_s.
    ``"instance"`` (default): "this instance level contrastive loss" (Eq. 2) whose negatives are
    "representations induced by spatial modalities at different time steps": each (clip, step)
    is one instance, its feature map pooled over space; other steps of the clip and every step of
    other clips are negatives, clips that share a moment excepted. ``"dense"`` (legacy): every
    spatial cell is an instance, so other cells of the same frame are negatives too.
``reduction`` -- how the terms of one objective combine.
    ``"sum"`` (default): Eq. 1 and 2 sum over modalities ``i`` and the total is ``L = L_m + L_s
    + L_sm`` (Sec. III-B), so the terms of each objective (target modalities, anchors, the two
    directions of G) are summed. The sum over time steps ``t`` is a mean over rows, as DPC's
    cross-entropy (a constant factor). ``"mean"`` (legacy): the terms are averaged.
``predictive_negatives`` -- L_m's and L_sm's negatives.
    ``"steps"`` (default): Eq. 1, "``sum_{j != t} exp(z_hat_t,a . z_j,i)``": a prediction of step
    t, pooled over space, picks out the target at t among the targets of every other step j of
    its own clip and of every other clip (same-moment clips masked). ``"cells"`` (legacy): DPC's
    dense scoring, the predicted steps alone, every other (clip, step, cell) a negative; with
    one predicted step a clip then contributes no other-step negative.
``motion_query`` -- L_m's query.
    ``"aggregated"`` (default): ``P(F_m(G(E)))``, as the authors' released VO code feeds flow
    features through its flow GRU and as Sec. III-A writes ``F_m(G(...))``. ``"literal"``: the
    text after Eq. 2, "``P(F_m(E(M_a))) -> z_hat_a``": P applied to the projection of the last
    context step, no G (a second step applies P to the first prediction).
``sm_targets`` -- L_sm's positives.
    ``"own_and_temporal"`` (default): the anchor's own future and every temporal modality's:
    L_sm "again utilize[s]" Eq. 1, whose positives are "the true future observations of anchor
    modality, its own, and the remaining m-1 modalities". ``"temporal"`` (legacy): the temporal
    modalities alone. The RGB ablation is then COMPASS minus its cross-modal terms.
``instance_negatives`` -- the instance baselines' negatives (CMC, JOINT, DISJOINT).
    ``"other_moments"`` (default): other clips only, as CMC draws negatives from other moments;
    the other steps of a clip are adjacent, near-identical frames. ``"all"`` (legacy): those too.

``bidirectional`` (a field, not a reading of the paper): MemDPC predicts backward in time too;
CPC, following its paper, predicts forward only.

Where the paper is silent, this module chooses and says so here:

- L_s: the anchor is ``config.anchor`` (RGB) and the self term ``i = a`` of Eq. 2 is left out:
  without two views of the anchor, ``z_a . z_a`` is unbounded and the term is trivial.
- L_m: the anchor is the first temporal modality (flow); its context goes through G and P as in
  the released code's flow GRU; the positives are every temporal modality's ``F_m(E_i)`` at the
  predicted steps (intra- and cross-modal, Eq. 1).
- Scores are raw dot products with no temperature (Eq. 1 and 2, and DPC); the instance
  baselines use their own scoring (``normalize``, ``temperature``, ``symmetric``; see
  :mod:`compass.methods`).
- Bidirectional prediction (MemDPC): the forward GRU predicts the last ``pred_steps`` steps from
  the others, the backward GRU the first ones from the reversed rest.
- Clips that share a moment (the loader's ``same_moment``) are never each other's negatives,
  in every objective.

Instance baselines (CMC, JOINT, DISJOINT) pool the maps spatially and contrast modalities at the
same step. :meth:`MultimodalGraph.contrasts` lists every term (objective, query, key) so that a
test or a user can see which tensors reach which loss.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from compass.utils.images import rgb_to_float
from compass.losses import dense_info_nce, step_info_nce
from compass.models.aggregator import BidirectionalConvGRU, ConvGRU
from compass.models.encoders import create_encoder
from compass.models.heads import PredictionHead, ProjectionHead

__all__ = ["GRAPH_OPTIONS", "GRAPH_OPTION_HELP", "GRAPH_VARIANTS", "Contrast", "GraphConfig", "MultimodalGraph"]

LOSSES = ("m", "s", "sm", "sm_intra", "instance")
PROJECTIONS = ("compass", "none", "shared", "per_modality", "per_pair")
# The graph options and their allowed values; the first is the paper's reading (the default).
# This table is the one source of the defaults: GraphConfig's fields and the CLI's `paper` variant
# both read its first values.
GRAPH_OPTIONS: dict[str, tuple[str, ...]] = {
    "aggregate": ("before_projection", "after_projection"),
    "st_anchors": ("all_spatial", "anchor"),
    "spatial_loss": ("instance", "dense"),
    "reduction": ("sum", "mean"),
    "predictive_negatives": ("steps", "cells"),
    "motion_query": ("aggregated", "literal"),
    "sm_targets": ("own_and_temporal", "temporal"),
    "instance_negatives": ("other_moments", "all"),
}
# What each option chooses, in a line (the command line's help of `--aggregate`, ...; the module's
# docstring says why each reading of the paper is the default).
GRAPH_OPTION_HELP = {
    "aggregate": ("where G sits: before_projection (P(F_m(G(E))), the paper) or after_projection (P(G(F_m(E))))"),
    "st_anchors": ("L_sm anchors: all_spatial (every spatial modality, the paper) or anchor (RGB alone)"),
    "spatial_loss": ("L_s: instance (one instance per clip step, the paper) or dense (one per spatial cell)"),
    "reduction": ("terms of one objective (modalities, anchors, directions): sum (the paper) or mean"),
    "predictive_negatives": ("L_m's and L_sm's negatives: steps (Eq. 1: the other time steps of the clip and of other clips) "
                             "or cells (DPC: the other cells of the frame and of other clips)"),
    "motion_query": ("L_m's query: aggregated (P(F_m(G(E))), as the authors' VO code feeds flow through its GRU) or "
                     "literal (P(F_m(E)) of the last step, Eq. 1's text)"),
    "sm_targets": ("L_sm's positives: own_and_temporal (the anchor's own future too, Eq. 1's 'its own') or "
                   "temporal (the temporal modalities only)"),
    "instance_negatives": ("CMC, JOINT, DISJOINT: other_moments (negatives from other clips, as CMC) or all (other steps of "
                           "the same clip too)"),
}
# Named sets of the options: the paper's graph, and the first release's (compass 0.1.0).
GRAPH_VARIANTS: dict[str, dict[str, str]] = {
    "paper": {name: values[0] for name, values in GRAPH_OPTIONS.items()},
    "legacy": {"aggregate": "after_projection", "st_anchors": "anchor", "spatial_loss": "dense", "reduction": "mean",
               "predictive_negatives": "cells", "motion_query": "aggregated", "sm_targets": "temporal",
               "instance_negatives": "all"},
}


def _default(option: str) -> str:
    return GRAPH_OPTIONS[option][0]


@dataclass(frozen=True)
class GraphConfig:
    """The graph of one method (see ``compass.methods`` for the presets).

    Attributes:
        spatial: Spatial modalities ("current state": RGB, depth, segmentation).
        temporal: Temporal modalities ("motion pattern": flow).
        anchor: The spatial anchor of L_s (and of L_sm with ``st_anchors="anchor"``).
        losses: Which objectives: ``m``, ``s``, ``sm`` (COMPASS), ``sm_intra`` (predict the
            spatial modality's own future, as CPC), ``instance`` (CMC/JOINT/DISJOINT).
        weights: Weight of each objective in the total loss.
        projection: ``compass`` (shared F_s and F_m), ``none`` (identity, CPC), ``per_modality``
            (CMC), ``shared`` (JOINT: one head), ``per_pair`` (DISJOINT).
        width: Encoder width multiplier.
        pred_steps: Steps predicted (P).
        proj_dim: Output size of projections (None: the encoder's).
        normalize: L2-normalise before scoring.
        temperature: Score temperature.
        symmetric: Instance contrasts in both directions (a picks b, and b picks a), as CMC.
        gather: Under DDP, take negatives from every rank's batch (no effect in one process).
        encoder: The encoder family (``compass.models.list_encoders()``).
        bidirectional: Predict backward in time too (MemDPC), with G's second direction; False
            predicts forward only, as CPC.
        aggregate: Where G sits: ``before_projection`` (the paper) or ``after_projection``.
        st_anchors: L_sm anchors: ``all_spatial`` (the paper) or ``anchor``.
        spatial_loss: L_s granularity: ``instance`` (the paper) or ``dense``.
        reduction: How an objective's terms combine: ``sum`` (the paper) or ``mean``.
        predictive_negatives: L_m's and L_sm's negatives: ``steps`` (Eq. 1: the other time
            steps of the same clip and of other clips) or ``cells`` (DPC: other cells and clips).
        motion_query: L_m's query: ``aggregated`` (``P(F_m(G(E)))``) or ``literal``
            (``P(F_m(E))`` of the last context step, Eq. 1's text).
        sm_targets: L_sm's positives: ``own_and_temporal`` (the anchor's own future too, Eq. 1's
            "its own") or ``temporal`` (the temporal modalities only).
        instance_negatives: The instance baselines' negatives: ``other_moments`` (other clips
            only, as CMC samples them) or ``all`` (other steps of the same clip too).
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
    symmetric: bool = False
    gather: bool = True
    encoder: str = "resnet18_2d3d"
    bidirectional: bool = True
    aggregate: str = _default("aggregate")
    st_anchors: str = _default("st_anchors")
    spatial_loss: str = _default("spatial_loss")
    reduction: str = _default("reduction")
    predictive_negatives: str = _default("predictive_negatives")
    motion_query: str = _default("motion_query")
    sm_targets: str = _default("sm_targets")
    instance_negatives: str = _default("instance_negatives")

    def __post_init__(self) -> None:
        for name, allowed in GRAPH_OPTIONS.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        unknown = set(self.losses) - set(LOSSES)
        if unknown:
            raise ValueError(f"unknown losses {sorted(unknown)} (known: {', '.join(LOSSES)})")
        if self.projection not in PROJECTIONS:
            raise ValueError(f"unknown projection {self.projection!r} (known: {', '.join(PROJECTIONS)})")
        if self.anchor not in self.spatial and any(name in self.losses for name in ("s", "sm", "sm_intra")):
            raise ValueError(f"anchor {self.anchor!r} must be a spatial modality")
        if self.pred_steps < 1:
            raise ValueError(f"pred_steps must be at least 1, got {self.pred_steps}")
        if not self.temperature > 0:
            raise ValueError(f"temperature must be positive, got {self.temperature}")
        # An objective that cannot be formed would train nothing while the run looks fine.
        if "m" in self.losses and not self.temporal:
            raise ValueError("L_m (loss 'm') needs a temporal modality (flow): give --temporal, or drop 'm'")
        if "s" in self.losses and len(self.spatial) < 2:
            raise ValueError(f"L_s (loss 's') needs two spatial modalities, got {list(self.spatial)}: add one (depth), "
                             "or drop 's'")
        if "sm" in self.losses and not self.temporal and self.sm_targets == "temporal":
            raise ValueError("L_sm (loss 'sm') with sm_targets='temporal' needs a temporal modality (flow)")

    @property
    def modalities(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(self.spatial + self.temporal))

    @staticmethod
    def from_dict(d: dict[str, Any]) -> GraphConfig:
        """The inverse of ``dataclasses.asdict`` after a JSON round trip (lists -> tuples); an
        option the record lacks takes the value the code had before the option existed."""
        known = {f.name for f in fields(GraphConfig)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown graph settings {sorted(unknown)}")
        values: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        # A graph recorded before an option existed was trained as the code then did, which is
        # the first release's reading of every option (and both directions of prediction).
        for name, value in {**GRAPH_VARIANTS["legacy"], "bidirectional": True}.items():
            values.setdefault(name, value)
        return GraphConfig(**values)


@dataclass
class Contrast:
    """One InfoNCE term: each row of `query` must pick out the same row of `key` among all keys.

    Attributes:
        objective: ``m``, ``s``, ``sm``, ``sm_intra`` or ``instance``.
        name: What is contrasted, e.g. ``depth->flow:fwd`` (anchor, target, direction).
        query: (B, P, D, h, w) predictions or anchor features.
        key: (B, P, D, h, w) the features they must pick out; with ``steps``, (B, N, D, h, w):
            every step of the target sequence, the negatives of Eq. 1.
        steps: With Eq. 1's negatives, the step of ``key`` that each of the P query steps must
            pick out (the other steps of the clip are its negatives); None: key step p for query
            step p, DPC's cells.
    """

    objective: str
    name: str
    query: torch.Tensor
    key: torch.Tensor
    steps: tuple[int, ...] | None = None


def _pool(x: torch.Tensor) -> torch.Tensor:
    """(B, P, D, h, w) -> (B, P, D, 1, 1): one instance per (clip, step)."""
    return x.mean(dim=(-2, -1), keepdim=True)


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
        else:  # per_pair
            self.project = nn.ModuleDict(
                {f"{a}__{b}__{side}": ProjectionHead(dim, out)
                 for a, b in itertools.combinations(config.modalities, 2) for side in (a, b)}
            )
        if any(name in config.losses for name in ("m", "sm", "sm_intra")):
            before = config.aggregate == "before_projection"
            if before and config.pred_steps > 1 and "m" in self.project and self.dim != dim:
                raise ValueError(f"aggregate='before_projection' feeds predictions back into G: with pred_steps > 1, "
                                 f"proj_dim ({self.dim}) must equal the encoder's width ({dim})")
            g_dim = dim if before else self.dim
            self.aggregate = BidirectionalConvGRU(g_dim, g_dim)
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

    def _literal_rollout(self, context: torch.Tensor, steps: int) -> torch.Tensor:
        """Eq. 1's text, ``z_hat = P(F_m(E(M_a)))``: P applied to the last context step's
        projection, no G; a further step applies P to the previous prediction."""
        p = self.predict(self._proj("m", context[:, -1]))
        preds = [p]
        for _ in range(steps - 1):
            p = self.predict(p)
            preds.append(p)
        return torch.stack(preds, dim=1)

    def _rollout(self, gru: ConvGRU, context: torch.Tensor, steps: int) -> torch.Tensor:
        """P's recursive prediction, in O_m, of `steps` steps after `context` (B, T, D, s, s) of
        encoder features; where F_m applies depends on ``config.aggregate``."""
        before = self.config.aggregate == "before_projection"
        gru_in = F.relu(context if before else self._proj("m", context))
        _, hidden = gru(gru_in)
        h = hidden[:, -1]
        preds = []
        cell = gru.cell_list[0]
        for i in range(steps):
            p = self.predict(self._proj("m", h) if before else h)
            preds.append(p)
            if i + 1 < steps:
                h = cell(F.relu(p), h)
        return torch.stack(preds, dim=1)

    def _predictive(self, objective: str, anchor: str, context: torch.Tensor,
                    targets: dict[str, torch.Tensor]) -> list[Contrast]:
        """Forward (and, bidirectional, backward) future prediction from `context` (encoder
        features of `anchor`) against each target sequence (already in O_m). With Eq. 1's
        negatives the key is the whole target sequence and ``steps`` says which step each
        prediction must pick out; with DPC's, the key is the predicted steps alone."""
        cfg = self.config
        k = cfg.pred_steps
        n = context.shape[1]
        if n <= k:
            raise ValueError(f"clips of {n} steps cannot predict {k}: use more blocks")
        literal = objective == "m" and cfg.motion_query == "literal"
        fwd = (self._literal_rollout(context[:, : n - k], k) if literal
               else self._rollout(self.aggregate.agg_f, context[:, : n - k], k))
        bwd = None
        if cfg.bidirectional:
            back = torch.flip(context[:, k:], dims=[1])
            bwd = self._literal_rollout(back, k) if literal else self._rollout(self.aggregate.agg_b, back, k)
        # The target step each prediction must pick out: the last k forward, the first k backward
        # (in the reversed order the backward GRU predicts them).
        directions = [("fwd", fwd, tuple(range(n - k, n)))]
        if bwd is not None:
            directions.append(("bwd", bwd, tuple(range(k - 1, -1, -1))))
        steps = cfg.predictive_negatives == "steps"
        return [Contrast(objective, f"{anchor}->{name}:{d}", query, t, at) if steps
                else Contrast(objective, f"{anchor}->{name}:{d}", query, t[:, list(at)])
                for name, t in targets.items() for d, query, at in directions]

    def _instance_heads(self, a: str, b: str, z: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        p = self.config.projection
        if p == "per_pair":
            return self.project[f"{a}__{b}__{a}"](z[a]), self.project[f"{a}__{b}__{b}"](z[b])
        if p == "shared":
            return self.project["joint"](z[a]), self.project["joint"](z[b])
        return self._proj(a, z[a]), self._proj(b, z[b])

    # ------------------------------------------------------------------ objectives

    def contrasts(self, batch: dict[str, torch.Tensor]) -> list[Contrast]:
        """Every InfoNCE term of the method on `batch`, in the order the losses sum them."""
        cfg = self.config
        z = {m: self.encode(batch, m) for m in cfg.modalities}
        out: list[Contrast] = []
        if "s" in cfg.losses:
            anchor = self._proj("s", z[cfg.anchor])
            for m in cfg.spatial:
                if m == cfg.anchor:
                    continue
                key = self._proj("s", z[m])
                if cfg.spatial_loss == "instance":
                    out.append(Contrast("s", f"{cfg.anchor}->{m}", _pool(anchor), _pool(key)))
                else:
                    out.append(Contrast("s", f"{cfg.anchor}->{m}", anchor, key))
        anchors = cfg.spatial if cfg.st_anchors == "all_spatial" else (cfg.anchor,)
        motion_targets = {m: self._proj("m", z[m]) for m in cfg.temporal}
        if "m" in cfg.losses:
            out += self._predictive("m", cfg.temporal[0], z[cfg.temporal[0]], motion_targets)
        if "sm" in cfg.losses:
            for a in anchors:
                own = {a: self._proj("m", z[a])} if cfg.sm_targets == "own_and_temporal" else {}
                out += self._predictive("sm", a, z[a], {**own, **motion_targets})
        if "sm_intra" in cfg.losses:
            for a in anchors:
                out += self._predictive("sm_intra", a, z[a], {a: self._proj("m", z[a])})
        if "instance" in cfg.losses:
            for a, b in itertools.combinations(cfg.modalities, 2):
                pa, pb = self._instance_heads(a, b, z)
                out.append(Contrast("instance", f"{a}->{b}", _pool(pa), _pool(pb)))
                if cfg.symmetric:
                    out.append(Contrast("instance", f"{b}->{a}", _pool(pb), _pool(pa)))
        return out

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The weighted total ``loss`` and each objective's loss and top-1 accuracy."""
        cfg = self.config
        same = batch.get("same_moment")
        scored: dict[str, list[tuple[torch.Tensor, torch.Tensor]]] = {}
        other_clips_only = cfg.instance_negatives == "other_moments"
        for c in self.contrasts(batch):
            if c.steps is not None:
                part = step_info_nce(c.query, c.key, c.steps, same, cfg.normalize, cfg.temperature, cfg.gather)
            else:
                part = dense_info_nce(c.query, c.key, same, cfg.normalize, cfg.temperature, cfg.gather,
                                      other_clips_only=other_clips_only and c.objective == "instance")
            scored.setdefault(c.objective, []).append(part)
        out: dict[str, torch.Tensor] = {}
        for objective, parts in scored.items():
            losses = torch.stack([p[0] for p in parts])
            out[f"loss_{objective}"] = losses.sum() if cfg.reduction == "sum" else losses.mean()
            out[f"acc_{objective}"] = torch.stack([p[1] for p in parts]).mean()
        terms = [cfg.weights.get(name[5:], 1.0) * v for name, v in out.items() if name.startswith("loss_")]
        out["loss"] = torch.stack(terms).sum() if terms else torch.zeros((), requires_grad=True)
        return out
