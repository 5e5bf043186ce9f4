"""The paper's methods as presets of one engine (SPEC.md 5): each names its modalities, heads
and losses; none copies the engine.

=========  =========================  ==================  ======================================
preset     modalities                 heads               losses
=========  =========================  ==================  ======================================
compass    RGB, depth (spatial);      F_s, F_m, G, P      L_m + L_s + L_sm
           flow (temporal)
rgb        RGB                        F_s, F_m, G, P      COMPASS on RGB alone: L_sm intra-modal
cpc        RGB                        G, P (no F)         future prediction on RGB (DPC/CPC)
cmc        RGB, depth, flow           one per modality    instance InfoNCE per pair, L2-normalised,
                                      (128-d)             temperature 0.07
joint      RGB, depth, flow           one shared head     instance InfoNCE, one space
disjoint   RGB, depth, flow           one per pair        instance InfoNCE, a space per pair
scratch    RGB                        none                none: random initialisation
=========  =========================  ==================  ======================================
"""

from __future__ import annotations

from dataclasses import replace

from compass.models.graph import GraphConfig

__all__ = ["METHODS", "method_config"]

METHODS: dict[str, GraphConfig] = {
    "compass": GraphConfig(),
    "rgb": GraphConfig(spatial=("rgb",), temporal=(), losses=("sm_intra",)),
    "cpc": GraphConfig(spatial=("rgb",), temporal=(), losses=("sm_intra",), projection="none"),
    "cmc": GraphConfig(spatial=("rgb", "depth"), temporal=("flow",), losses=("instance",), projection="per_modality",
                       proj_dim=128, normalize=True, temperature=0.07),
    "joint": GraphConfig(spatial=("rgb", "depth"), temporal=("flow",), losses=("instance",), projection="shared"),
    "disjoint": GraphConfig(spatial=("rgb", "depth"), temporal=("flow",), losses=("instance",), projection="per_pair"),
    "scratch": GraphConfig(spatial=("rgb",), temporal=(), losses=(), projection="none"),
}


def method_config(name: str, **overrides: object) -> GraphConfig:
    """The preset `name`, with fields replaced (e.g. ``width=0.25``).

    Raises:
        ValueError: For an unknown preset.
    """
    if name not in METHODS:
        raise ValueError(f"unknown preset {name!r} (known: {', '.join(METHODS)})")
    return replace(METHODS[name], **overrides)  # type: ignore[arg-type]
