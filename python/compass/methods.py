"""The paper's methods as presets of one engine: each names its modalities, heads, losses and
scoring; none copies the engine (:class:`compass.models.graph.MultimodalGraph`).

=========  =========================  ==================  ======================================
preset     modalities                 heads               losses and scoring
=========  =========================  ==================  ======================================
compass    RGB, depth (spatial);      F_s, F_m, G, P      L_m + L_s + L_sm (Eq. 1-2), raw dot
           flow (temporal)                                products, no temperature
rgb        RGB                        F_m, G, P           COMPASS on RGB alone: exactly the
                                                          terms of ``compass`` that need no
                                                          second modality, its L_sm of RGB's
                                                          own future (P(F_m(G(E_rgb))) picks
                                                          out F_m(E_rgb)); the pair differs in
                                                          modalities only
cpc        RGB                        G, P (no F)         CPC: P(G(E_rgb)) picks out E_rgb of
                                                          the next step, forward in time only
                                                          (as CPC; ``bidirectional=True`` adds
                                                          MemDPC's backward direction)
cmc        RGB, depth, flow           one per modality    CMC (Tian et al.), full graph: every
                                      (128-d)             pair of modalities at the same step,
                                                          both directions, L2-normalised,
                                                          temperature 0.07, in-batch negatives
joint      RGB, depth, flow           one shared head     as CMC, but every modality through one
                                      (128-d)             head into one space
disjoint   RGB, depth, flow           one per pair        as CMC, but each pair in a space of
                                      (2 x 128-d)         its own
scratch    RGB                        none                none: random initialisation
=========  =========================  ==================  ======================================

COMPASS's L_sm includes each anchor's own future beside the temporal modalities (Eq. 1's
positives are "the true future observations of anchor modality, its own, and the remaining
m-1 modalities"; ``sm_targets="temporal"`` drops it), which is what lets ``rgb`` be COMPASS
minus the cross-modal terms. The instance baselines take their negatives from other clips
only (``instance_negatives``): the other steps of a clip are adjacent, near-duplicate frames
that CMC, sampling its negatives from other moments, never contrasts.

The three instance baselines share CMC's scoring, so that they differ only by the topology of
their latent spaces, which is what the paper compares (Sec. IV-A: one joint space, one space per
pair); CMC's memory bank of 16,384 negatives is replaced by the batch's own negatives, as for
every method here. The ``rgb`` preset builds F_s too (unused: L_s needs two spatial modalities).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from compass.models.graph import GRAPH_VARIANTS, GraphConfig

__all__ = ["METHODS", "config_from_sidecar", "legacy_config", "method_config", "variant_config"]

# CMC's scoring (Tian et al. 2019): cosine scores at temperature 0.07, the loss summed over the
# two directions of each pair.
_INSTANCE_SCORING: dict[str, Any] = {"proj_dim": 128, "normalize": True, "temperature": 0.07, "symmetric": True}
_MULTIMODAL: dict[str, Any] = {"spatial": ("rgb", "depth"), "temporal": ("flow",), "losses": ("instance",)}

METHODS: dict[str, GraphConfig] = {
    "compass": GraphConfig(),
    "rgb": GraphConfig(spatial=("rgb",), temporal=(), losses=("sm",)),
    "cpc": GraphConfig(spatial=("rgb",), temporal=(), losses=("sm_intra",), projection="none", bidirectional=False),
    "cmc": GraphConfig(**_MULTIMODAL, projection="per_modality", **_INSTANCE_SCORING),
    "joint": GraphConfig(**_MULTIMODAL, projection="shared", **_INSTANCE_SCORING),
    "disjoint": GraphConfig(**_MULTIMODAL, projection="per_pair", **_INSTANCE_SCORING),
    "scratch": GraphConfig(spatial=("rgb",), temporal=(), losses=(), projection="none"),
}

# What the presets of compass 0.1.0 differed in, beyond the graph options of GRAPH_VARIANTS:
# CMC contrasted one way; JOINT and DISJOINT scored raw dot products of encoder-wide heads; the
# RGB ablation trained the intra-modal term; CPC predicted both ways.
_LEGACY_PRESETS: dict[str, dict[str, Any]] = {
    "cmc": {"symmetric": False},
    "joint": {"proj_dim": None, "normalize": False, "temperature": 1.0, "symmetric": False},
    "disjoint": {"proj_dim": None, "normalize": False, "temperature": 1.0, "symmetric": False},
    "rgb": {"losses": ("sm_intra",)},
    "cpc": {"bidirectional": True},
}


def method_config(name: str, **overrides: object) -> GraphConfig:
    """The preset `name`, with fields replaced (e.g. ``width=0.25``).

    Raises:
        ValueError: For an unknown preset, or a replaced field with a bad value.
    """
    if name not in METHODS:
        raise ValueError(f"unknown preset {name!r} (known: {', '.join(METHODS)})")
    return replace(METHODS[name], **overrides)  # type: ignore[arg-type]


def legacy_config(name: str, **overrides: object) -> GraphConfig:
    """The preset `name` as compass 0.1.0 built it, every graph option and the preset's own
    settings (checkpoints written before graphs were recorded were trained with it)."""
    return method_config(name, **{**GRAPH_VARIANTS["legacy"], **_LEGACY_PRESETS.get(name, {}), **overrides})


def variant_config(name: str, variant: str, **overrides: object) -> GraphConfig:
    """The preset `name` in graph variant `variant`: ``paper`` (the defaults) or ``legacy``
    (:func:`legacy_config`, the first release entirely), with fields replaced.

    Raises:
        ValueError: An unknown variant or preset, or a bad field value.
    """
    if variant not in GRAPH_VARIANTS:
        raise ValueError(f"unknown graph variant {variant!r} (known: {', '.join(GRAPH_VARIANTS)})")
    return legacy_config(name, **overrides) if variant == "legacy" else method_config(name, **overrides)


def config_from_sidecar(sidecar: dict[str, Any]) -> GraphConfig:
    """The graph a checkpoint was trained with, from its JSON sidecar: the recorded ``graph``, or,
    for a checkpoint of compass 0.1.0 (no ``graph``), its preset as that release built it.

    Raises:
        ValueError: A sidecar with neither a graph nor a preset.
    """
    if "graph" in sidecar:
        return GraphConfig.from_dict(sidecar["graph"])
    run = sidecar.get("config", {})
    if "preset" not in run:
        raise ValueError("the checkpoint's sidecar records neither a graph nor a preset")
    overrides: dict[str, Any] = {"width": run.get("width", 1.0)}
    for key in ("spatial", "temporal"):
        if run.get(key) is not None:
            overrides[key] = tuple(run[key])
    if run.get("loss_weights"):
        overrides["weights"] = {**METHODS[run["preset"]].weights, **run["loss_weights"]}
    return legacy_config(run["preset"], **overrides)
