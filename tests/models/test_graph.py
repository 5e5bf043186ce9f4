"""The multimodal graph's data flow: which tensors reach each loss, under each graph option, and
what every preset builds and scores."""

from __future__ import annotations

import json
from dataclasses import asdict
from typing import Any

import pytest
import torch
import torch.nn.functional as F

from compass import losses as losses_module
from compass.methods import METHODS, config_from_sidecar, legacy_config, method_config
from compass.models import graph as graph_module
from compass.models.graph import GRAPH_VARIANTS, GraphConfig, MultimodalGraph

B, N, SIZE = 3, 3, 32


def batch(n: int = N) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "rgb": torch.randint(0, 255, (B, n, 3, 1, SIZE, SIZE), dtype=torch.uint8, generator=g),
        "depth": torch.rand(B, n, 1, 1, SIZE, SIZE, generator=g) * 10,
        "flow": torch.randn(B, n, 2, 1, SIZE, SIZE, generator=g),
        "same_moment": torch.tensor([[True, True, False], [True, True, False], [False, False, True]]),
    }


def model(preset: str = "compass", **overrides: Any) -> MultimodalGraph:
    torch.manual_seed(0)
    return MultimodalGraph(method_config(preset, width=0.125, **overrides)).eval()  # eval: no dropout


def by_name(m: MultimodalGraph, objective: str) -> dict[str, graph_module.Contrast]:
    with torch.no_grad():
        return {c.name: c for c in m.contrasts(batch()) if c.objective == objective}


def manual_rollout(m: MultimodalGraph, gru: torch.nn.Module, context: torch.Tensor) -> torch.Tensor:
    """One predicted step, written out: P(F_m(G(relu(z)))) or P(G(relu(F_m(z))))."""
    fm = m.project["m"]
    if m.config.aggregate == "before_projection":
        _, h = gru(F.relu(context))
        return m.predict(fm(h[:, -1])).unsqueeze(1)
    _, h = gru(F.relu(fm(context)))
    return m.predict(h[:, -1]).unsqueeze(1)


def score(c: graph_module.Contrast, same: torch.Tensor, **kw: Any) -> torch.Tensor:
    """A contrast's loss as the graph scores it: Eq. 1's step negatives or DPC's cells."""
    if c.steps is not None:
        return losses_module.step_info_nce(c.query, c.key, c.steps, same, **kw)[0]
    return losses_module.dense_info_nce(c.query, c.key, same, **kw)[0]


@pytest.mark.parametrize("variant", ["paper", "legacy"])
def test_st_targets_are_flow_features_and_backward_targets_follow_the_reversed_context(variant: str) -> None:
    m = model(**GRAPH_VARIANTS[variant])
    paper = variant == "paper"
    with torch.no_grad():
        z = {k: m.encode(batch(), k) for k in ("rgb", "depth", "flow")}
        flow_m = m.project["m"](z["flow"])
        sm = by_name(m, "sm")
        anchors = ("rgb", "depth") if paper else ("rgb",)
        targets = {a: (a, "flow") if paper else ("flow",) for a in anchors}
        assert set(sm) == {f"{a}->{t}:{d}" for a in anchors for t in targets[a] for d in ("fwd", "bwd")}
        for a in anchors:
            fwd, bwd = sm[f"{a}->flow:fwd"], sm[f"{a}->flow:bwd"]
            if paper:  # Eq. 1: the key is every step of the flow features; the positive is named
                assert torch.allclose(fwd.key, flow_m) and fwd.steps == (N - 1,)
                assert torch.allclose(bwd.key, flow_m) and bwd.steps == (0,)
                own = sm[f"{a}->{a}:fwd"]  # the anchor's own future, Eq. 1's "its own"
                assert torch.allclose(own.key, m.project["m"](z[a])) and torch.equal(own.query, fwd.query)
            else:  # DPC: the key is the predicted step alone
                assert torch.allclose(fwd.key, flow_m[:, N - 1:]) and fwd.steps is None
                assert torch.allclose(bwd.key, flow_m[:, :1])
            # Forward: steps 0..N-2 predict step N-1; backward: steps N-1..1 (reversed) predict step 0.
            assert torch.allclose(fwd.query, manual_rollout(m, m.aggregate.agg_f, z[a][:, : N - 1]), atol=1e-6)
            assert torch.allclose(bwd.query, manual_rollout(m, m.aggregate.agg_b, torch.flip(z[a][:, 1:], dims=[1])), atol=1e-6)
        lm = by_name(m, "m")
        assert set(lm) == {"flow->flow:fwd", "flow->flow:bwd"}
        assert torch.allclose(lm["flow->flow:fwd"].query, manual_rollout(m, m.aggregate.agg_f, z["flow"][:, : N - 1]), atol=1e-6)


def test_the_literal_motion_query_skips_g() -> None:
    m = model(motion_query="literal")
    with torch.no_grad():
        z = m.encode(batch(), "flow")
        lm = by_name(m, "m")
        sm = by_name(m, "sm")
    # P(F_m(E)) of the last context step; L_sm still goes through G.
    assert torch.allclose(lm["flow->flow:fwd"].query, m.predict(m.project["m"](z[:, N - 2])).unsqueeze(1), atol=1e-6)
    assert torch.allclose(lm["flow->flow:bwd"].query, m.predict(m.project["m"](z[:, 1])).unsqueeze(1), atol=1e-6)
    assert torch.allclose(sm["rgb->flow:fwd"].query, manual_rollout(m, m.aggregate.agg_f, m.encode(batch(), "rgb")[:, : N - 1]),
                          atol=1e-6)


def test_two_step_prediction_is_recursive_and_backward_steps_run_backwards() -> None:
    m = model(pred_steps=2)
    b = batch(n=4)
    with torch.no_grad():
        z = m.encode(b, "depth")
        flow_m = m.project["m"](m.encode(b, "flow"))
        sm = {c.name: c for c in m.contrasts(b) if c.objective == "sm"}
        # The backward GRU reads steps 3, 2 and predicts steps 1, then 0.
        assert torch.allclose(sm["depth->flow:bwd"].key, flow_m) and sm["depth->flow:bwd"].steps == (1, 0)
        _, h = m.aggregate.agg_b(F.relu(z[:, [3, 2]]))
        h = h[:, -1]
        first = m.predict(m.project["m"](h))
        h = m.aggregate.agg_b.cell_list[0](F.relu(first), h)
        second = m.predict(m.project["m"](h))
        assert torch.allclose(sm["depth->flow:bwd"].query, torch.stack([first, second], dim=1), atol=1e-6)
        assert sm["depth->flow:fwd"].steps == (2, 3)
    legacy = model(pred_steps=2, predictive_negatives="cells")
    with torch.no_grad():
        cells = {c.name: c for c in legacy.contrasts(b) if c.objective == "sm"}
        assert torch.allclose(cells["depth->flow:bwd"].key, legacy.project["m"](legacy.encode(b, "flow"))[:, [1, 0]])


@pytest.mark.parametrize("aggregate", ["before_projection", "after_projection"])
def test_the_input_of_g(aggregate: str) -> None:
    m = model(aggregate=aggregate)
    seen: list[torch.Tensor] = []
    m.aggregate.agg_f.register_forward_pre_hook(lambda _mod, args: seen.append(args[0].detach().clone()))
    with torch.no_grad():
        m(batch())
        z_flow = m.encode(batch(), "flow")[:, : N - 1]
    # One forward GRU pass for L_m (flow), one per L_sm anchor (rgb, depth).
    assert len(seen) == 3
    expected = F.relu(z_flow) if aggregate == "before_projection" else F.relu(m.project["m"](z_flow))
    assert torch.allclose(seen[0], expected, atol=1e-6)
    width = m.encoders["flow"].feature_dim
    assert seen[0].shape[2] == width


def test_spatial_loss_instance_pools_each_step_and_dense_keeps_cells() -> None:
    for option in ("instance", "dense"):
        m = model(spatial_loss=option)
        s = by_name(m, "s")
        assert set(s) == {"rgb->depth"}
        with torch.no_grad():
            anchor = m.project["s"](m.encode(batch(), "rgb"))
            key = m.project["s"](m.encode(batch(), "depth"))
        c = s["rgb->depth"]
        if option == "instance":
            assert c.query.shape[-2:] == (1, 1)
            assert torch.allclose(c.query, anchor.mean(dim=(-2, -1), keepdim=True), atol=1e-6)
            assert torch.allclose(c.key, key.mean(dim=(-2, -1), keepdim=True), atol=1e-6)
        else:
            assert torch.allclose(c.query, anchor) and torch.allclose(c.key, key)


def test_same_moment_reaches_every_loss(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[Any] = []
    dense, steps = losses_module.dense_info_nce, losses_module.step_info_nce

    def recording_dense(pred: torch.Tensor, target: torch.Tensor, same: Any = None, *args: Any, **kw: Any) -> Any:
        calls.append(same)
        return dense(pred, target, same, *args, **kw)

    def recording_steps(pred: torch.Tensor, target: torch.Tensor, at: Any, same: Any = None, *args: Any) -> Any:
        calls.append(same)
        return steps(pred, target, at, same, *args)

    monkeypatch.setattr(graph_module, "dense_info_nce", recording_dense)
    monkeypatch.setattr(graph_module, "step_info_nce", recording_steps)
    for preset in METHODS:
        if preset == "scratch":
            continue
        calls.clear()
        b = batch()
        model(preset)(b)
        assert calls and all(same is b["same_moment"] for same in calls), preset


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_objectives_sum_their_terms_and_the_total_sums_objectives(reduction: str) -> None:
    m = model(reduction=reduction)
    b = batch()
    with torch.no_grad():
        out = m(b)
        terms: dict[str, list[float]] = {}
        for c in m.contrasts(b):
            terms.setdefault(c.objective, []).append(float(score(c, b["same_moment"])))
    # L_sm: two anchors, each against its own future and flow's, in two directions.
    assert {k: len(v) for k, v in terms.items()} == {"s": 1, "m": 2, "sm": 8}
    for objective, values in terms.items():
        expected = sum(values) if reduction == "sum" else sum(values) / len(values)
        assert float(out[f"loss_{objective}"]) == pytest.approx(expected, rel=1e-5)
    assert float(out["loss"]) == pytest.approx(sum(float(out[f"loss_{o}"]) for o in ("m", "s", "sm")), rel=1e-6)


# preset -> (projection heads, objectives, contrast names, normalize, temperature)
PRESETS: dict[str, tuple[set[str], set[str], set[str], bool, float]] = {
    "compass": ({"s", "m"}, {"m", "s", "sm"},
                {"rgb->depth", "flow->flow:fwd", "flow->flow:bwd", "rgb->flow:fwd", "rgb->flow:bwd", "depth->flow:fwd",
                 "depth->flow:bwd", "rgb->rgb:fwd", "rgb->rgb:bwd", "depth->depth:fwd", "depth->depth:bwd"},
                False, 1.0),
    "rgb": ({"s", "m"}, {"sm"}, {"rgb->rgb:fwd", "rgb->rgb:bwd"}, False, 1.0),
    "cpc": (set(), {"sm_intra"}, {"rgb->rgb:fwd"}, False, 1.0),
    "cmc": ({"rgb", "depth", "flow"}, {"instance"},
            {"rgb->depth", "depth->rgb", "rgb->flow", "flow->rgb", "depth->flow", "flow->depth"}, True, 0.07),
    "joint": ({"joint"}, {"instance"},
              {"rgb->depth", "depth->rgb", "rgb->flow", "flow->rgb", "depth->flow", "flow->depth"}, True, 0.07),
    "disjoint": ({f"{a}__{b}__{s}" for a, b in (("rgb", "depth"), ("rgb", "flow"), ("depth", "flow")) for s in (a, b)},
                 {"instance"}, {"rgb->depth", "depth->rgb", "rgb->flow", "flow->rgb", "depth->flow", "flow->depth"}, True, 0.07),
    "scratch": (set(), set(), set(), False, 1.0),
}


@pytest.mark.parametrize("preset", sorted(METHODS))
def test_each_preset_builds_its_heads_losses_and_scoring(preset: str) -> None:
    heads, objectives, names, normalize, temperature = PRESETS[preset]
    m = model(preset)
    assert set(m.project) == heads
    assert hasattr(m, "aggregate") == bool(objectives & {"m", "sm", "sm_intra"})
    assert (m.config.normalize, m.config.temperature) == (normalize, temperature)
    if preset in ("cmc", "joint", "disjoint"):
        assert m.config.symmetric and m.dim == 128
    with torch.no_grad():
        contrasts = m.contrasts(batch())
        out = m(batch())
    assert {c.name for c in contrasts} == names
    assert {k[5:] for k in out if k.startswith("loss_")} == objectives
    for c in contrasts:
        if c.objective == "instance":
            assert c.query.shape == (B, N, 128, 1, 1)
    if preset == "rgb":  # the rgb preset differs from cpc by F_m: its targets are projected
        with torch.no_grad():
            own = m.project["m"](m.encode(batch(), "rgb"))
        assert torch.allclose(contrasts[0].key, own) and contrasts[0].steps == (N - 1,)
    if preset == "cpc":
        with torch.no_grad():
            assert torch.allclose(contrasts[0].key, m.encode(batch(), "rgb")) and contrasts[0].steps == (N - 1,)


def test_cmc_is_symmetric_and_instance_scoring_uses_the_temperature() -> None:
    m = model("cmc")
    b = batch()
    with torch.no_grad():
        cs = {c.name: c for c in m.contrasts(b)}
        out = m(b)
        ab = losses_module.dense_info_nce(cs["rgb->depth"].query, cs["rgb->depth"].key, b["same_moment"], True, 0.07)[0]
        ba = losses_module.dense_info_nce(cs["depth->rgb"].query, cs["depth->rgb"].key, b["same_moment"], True, 0.07)[0]
    assert torch.equal(cs["rgb->depth"].query, cs["depth->rgb"].key)
    assert float(ab) != pytest.approx(float(ba))
    total = sum(float(losses_module.dense_info_nce(c.query, c.key, b["same_moment"], True, 0.07, other_clips_only=True)[0])
                for c in cs.values())
    assert float(out["loss_instance"]) == pytest.approx(total, rel=1e-5)
    # Negatives from other moments only: the other steps of a clip are not contrasted.
    everything = model("cmc", instance_negatives="all")
    with torch.no_grad():
        assert float(everything(b)["loss_instance"]) > float(out["loss_instance"])


def test_options_are_validated_with_their_name() -> None:
    with pytest.raises(ValueError, match="aggregate"):
        GraphConfig(aggregate="sideways")
    with pytest.raises(ValueError, match="spatial_loss"):
        GraphConfig(spatial_loss="pixel")
    with pytest.raises(ValueError, match="proj_dim"):
        MultimodalGraph(GraphConfig(width=0.125, pred_steps=2, proj_dim=16))
    MultimodalGraph(GraphConfig(width=0.125, pred_steps=2, proj_dim=16, aggregate="after_projection"))


def test_legacy_checkpoints_rebuild_the_graph_they_were_trained_with() -> None:
    # A sidecar of compass 0.1.0 records the run's settings but no graph.
    old = {"config": {"preset": "joint", "width": 0.25, "spatial": None, "temporal": None, "loss_weights": None}}
    cfg = config_from_sidecar(old)
    assert cfg == legacy_config("joint", width=0.25)
    assert (cfg.aggregate, cfg.spatial_loss, cfg.normalize, cfg.proj_dim, cfg.symmetric) == ("after_projection", "dense", False, None,
                                                                                             False)
    new = method_config("compass", width=0.5, spatial=("rgb", "depth", "seg"))
    assert config_from_sidecar(json.loads(json.dumps({"graph": asdict(new)}))) == new
    with pytest.raises(ValueError, match="neither"):
        config_from_sidecar({"config": {}})
