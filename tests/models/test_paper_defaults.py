"""The paper's reading is the default everywhere, and each default shows in the data flow: a test
here fails when any of them flips, in the library (``GraphConfig``) or on the command line
(``python -m compass.pretrain``, whose ``paper`` variant reads the same table). Eq. 1's negative
set on a hand-built batch; the RGB ablation as COMPASS minus its cross-modal terms."""

from __future__ import annotations

import math
from dataclasses import asdict

import pytest
import torch
import torch.nn.functional as F

from compass import losses
from compass.methods import method_config, variant_config
from compass.models.graph import GRAPH_OPTIONS, GraphConfig, MultimodalGraph

PAPER = {"aggregate": "before_projection", "st_anchors": "all_spatial", "spatial_loss": "instance", "reduction": "sum",
         "predictive_negatives": "steps", "motion_query": "aggregated", "sm_targets": "own_and_temporal",
         "instance_negatives": "other_moments"}
B, N = 3, 3


def batch() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(1)
    return {"rgb": torch.randint(0, 255, (B, N, 3, 1, 32, 32), dtype=torch.uint8, generator=g),
            "depth": torch.rand(B, N, 1, 1, 32, 32, generator=g) * 10, "flow": torch.randn(B, N, 2, 1, 32, 32, generator=g),
            "same_moment": torch.eye(B, dtype=torch.bool)}


def test_the_library_defaults_are_the_papers_reading() -> None:
    cfg = GraphConfig()
    assert {k: getattr(cfg, k) for k in PAPER} == PAPER
    assert set(GRAPH_OPTIONS) == set(PAPER) and cfg.bidirectional


def test_the_command_line_trains_the_library_default_graph() -> None:
    from compass.pretrain import build_parser, graph_config

    parser = build_parser()
    args = parser.parse_args([])
    assert args.graph_variant is None and all(getattr(args, k) is None for k in GRAPH_OPTIONS)
    from compass.config import PretrainConfig

    cli = graph_config(PretrainConfig())
    assert asdict(cli) == asdict(method_config("compass", width=PretrainConfig().width))
    assert {k: getattr(cli, k) for k in PAPER} == PAPER


def test_each_default_shows_in_the_data_flow() -> None:
    torch.manual_seed(0)
    m = MultimodalGraph(method_config("compass", width=0.125)).eval()
    b = batch()
    seen: list[torch.Tensor] = []
    m.aggregate.agg_f.register_forward_pre_hook(lambda _mod, args: seen.append(args[0]))
    with torch.no_grad():
        cs = m.contrasts(b)
        out = m(b)
        z_flow = m.encode(b, "flow")
    by = {(c.objective, c.name): c for c in cs}
    # L_s at the instance level: one pooled vector per (clip, step).
    assert by[("s", "rgb->depth")].query.shape[-2:] == (1, 1)
    # G before F_m: G reads relu(E(flow)) at the encoder's width.
    assert torch.allclose(seen[0], F.relu(z_flow[:, : N - 1]), atol=1e-6)
    # L_sm: every spatial modality an anchor, each against its own future and flow's.
    assert {n for o, n in by if o == "sm"} == {f"{a}->{t}:{d}" for a in ("rgb", "depth") for t in (a, "flow")
                                              for d in ("fwd", "bwd")}
    # Eq. 1's negatives: the key is every step, the positive named.
    assert all(c.steps is not None and c.key.shape[1] == N for c in cs if c.objective in ("m", "sm"))
    # Summed: loss_sm is the sum of its eight terms, not their mean.
    parts = [float(losses.step_info_nce(c.query, c.key, c.steps, b["same_moment"])[0]) for c in cs if c.objective == "sm"]
    assert float(out["loss_sm"]) == pytest.approx(sum(parts), rel=1e-5)


def test_eq1_negatives_on_a_hand_built_batch() -> None:
    """Two clips of three steps, D = 2; clip 0's prediction of step 2. Its positive is clip 0's
    step 2; its negatives are clip 0's steps 0 and 1 (j != t) and clip 1's three steps, unless
    clip 1 shares its moment."""
    target = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [2.0, 0.0]], [[0.5, 0.5], [1.0, 1.0], [0.0, 2.0]]])  # (B, N, D)
    pred = torch.tensor([[[1.0, 1.0]], [[0.0, 1.0]]])  # (B, P=1, D)
    t5, p5 = target[..., None, None], pred[..., None, None]
    scores = torch.einsum("pd,bnd->pbn", pred[:, 0], target)  # (query clip, key clip, key step)

    def expected(mask_other: bool) -> float:
        total = 0.0
        for q in range(2):
            keys = [scores[q, q, j] for j in range(3)]  # its own clip: every step
            if not mask_other:
                keys += [scores[q, 1 - q, j] for j in range(3)]
            total += -float(scores[q, q, 2]) + math.log(sum(math.exp(float(k)) for k in keys))
        return total / 2

    free = torch.zeros(2, 2, dtype=torch.bool)
    shared = torch.ones(2, 2, dtype=torch.bool)
    assert float(losses.step_info_nce(p5, t5, (2,), free)[0]) == pytest.approx(expected(False), rel=1e-6)
    assert float(losses.step_info_nce(p5, t5, (2,), shared)[0]) == pytest.approx(expected(True), rel=1e-6)
    with pytest.raises(ValueError, match="steps"):
        losses.step_info_nce(p5, t5, (3,), free)


def test_the_rgb_ablation_is_compass_minus_its_cross_modal_terms() -> None:
    torch.manual_seed(0)
    compass = {(c.objective, c.name) for c in MultimodalGraph(method_config("compass", width=0.125)).contrasts(batch())}
    rgb = {(c.objective, c.name) for c in MultimodalGraph(method_config("rgb", width=0.125)).contrasts(batch())}
    only_rgb = {(o, n) for o, n in compass if set(n.split(":")[0].split("->")) == {"rgb"}}
    assert rgb == only_rgb == {("sm", "rgb->rgb:fwd"), ("sm", "rgb->rgb:bwd")}


def test_cpc_predicts_forward_only_and_legacy_restores_the_first_release() -> None:
    torch.manual_seed(0)
    names = [c.name for c in MultimodalGraph(method_config("cpc", width=0.125)).contrasts(batch())]
    assert names == ["rgb->rgb:fwd"]
    assert variant_config("cpc", "legacy").bidirectional
    assert variant_config("rgb", "legacy").losses == ("sm_intra",)
    joint = variant_config("joint", "legacy")
    assert (joint.proj_dim, joint.normalize, joint.temperature, joint.symmetric) == (None, False, 1.0, False)
    assert variant_config("compass", "legacy").predictive_negatives == "cells"


def test_objectives_that_cannot_be_formed_are_refused() -> None:
    with pytest.raises(ValueError, match="L_m"):
        GraphConfig(spatial=("rgb",), temporal=())
    with pytest.raises(ValueError, match="L_s"):
        GraphConfig(spatial=("rgb",), losses=("m", "s", "sm"))
    with pytest.raises(ValueError, match="L_sm"):
        GraphConfig(spatial=("rgb",), temporal=(), losses=("sm",), sm_targets="temporal")


def test_a_graph_recorded_before_an_option_existed_is_read_as_it_was_trained() -> None:
    recorded = asdict(method_config("compass"))
    for name in ("predictive_negatives", "motion_query", "sm_targets", "instance_negatives", "bidirectional"):
        recorded.pop(name)
    old = GraphConfig.from_dict(recorded)
    assert (old.predictive_negatives, old.sm_targets, old.instance_negatives, old.bidirectional) == ("cells", "temporal", "all", True)
    assert GraphConfig.from_dict(asdict(method_config("compass"))) == method_config("compass")
