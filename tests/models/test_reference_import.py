"""The importer of the authors' released checkpoint, against a state dict built from the key
names and shapes of their model definitions (microsoft/COMPASS: ``resnet_2d3d.py``'s
``resnet18_2d3d_full`` family, ``convrnn.py``'s ConvGRU, the ``backbone_rgb.`` /
``backbone_flow.`` / ``agg_f_flow.`` / ``agg_b_flow.`` prefixes the fine-tuning loaders read),
written out here from that description rather than from this package's own modules or table."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import torch.nn.functional as F

from compass import checkpoint as ckpt
from compass.methods import method_config
from compass.models.graph import MultimodalGraph


def _norm(name: str, c: int) -> dict[str, tuple[int, ...]]:
    return {f"{name}.weight": (c,), f"{name}.bias": (c,), f"{name}.running_mean": (c,),
            f"{name}.running_var": (c,), f"{name}.num_batches_tracked": ()}


def reference_encoder(in_channels: int) -> dict[str, tuple[int, ...]]:
    """ResNet2d3d_full with BasicBlock2d, 2d, 3d, 3d and layers [2, 2, 2, 2]; layer4 is 256 wide."""
    keys: dict[str, tuple[int, ...]] = {"conv1.weight": (64, in_channels, 1, 7, 7), **_norm("n1", 64)}
    inplanes = 64
    for layer, (planes, kt, stride) in enumerate([(64, 1, 1), (128, 1, 2), (256, 3, 2), (256, 3, 2)], start=1):
        for block in range(2):
            cin = inplanes if block == 0 else planes
            pre = f"layer{layer}.{block}"
            keys[f"{pre}.conv1.weight"] = (planes, cin, kt, 3, 3)
            keys.update(_norm(f"{pre}.n1", planes))
            keys[f"{pre}.conv2.weight"] = (planes, planes, kt, 3, 3)
            keys.update(_norm(f"{pre}.n2", planes))
            if block == 0 and (stride != 1 or inplanes != planes):
                keys[f"{pre}.downsample.0.weight"] = (planes, inplanes, 1, 1, 1)
                keys.update(_norm(f"{pre}.downsample.1", planes))
        inplanes = planes
    return keys


GATES = ("reset_gate", "update_gate", "out_gate")


def reference_state(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    state: dict[str, torch.Tensor] = {}
    for prefix, channels in (("backbone_rgb.", 3), ("backbone_flow.", 2)):
        for k, shape in reference_encoder(channels).items():
            if k.endswith("num_batches_tracked"):
                state[prefix + k] = torch.tensor(600, dtype=torch.long)
            elif k.endswith("running_var"):
                state[prefix + k] = torch.rand(shape, generator=g) + 0.5
            else:
                state[prefix + k] = torch.randn(shape, generator=g) * 0.05
    for prefix in ("agg_f_flow.", "agg_b_flow."):
        for gate in GATES:
            w, b = torch.randn(256, 512, 1, 1, generator=g) * 0.05, torch.randn(256, generator=g) * 0.05
            for cell in ("ConvGRUCell_00", "cell_list.0"):  # one cell, registered under two names
                state[f"{prefix}{cell}.{gate}.weight"] = w
                state[f"{prefix}{cell}.{gate}.bias"] = b
    state["network_pred.0.weight"] = torch.zeros(256, 256, 1, 1)  # a head the importer does not use
    return state


def gru_step(state: dict[str, torch.Tensor], prefix: str, x: torch.Tensor) -> torch.Tensor:
    """One step of the reference ConvGRU from zero state, written from its equations."""
    h = torch.zeros_like(x)

    def gate(name: str, inp: torch.Tensor) -> torch.Tensor:
        return F.conv2d(inp, state[f"{prefix}ConvGRUCell_00.{name}.weight"], state[f"{prefix}ConvGRUCell_00.{name}.bias"])

    update = torch.sigmoid(gate("update_gate", torch.cat([x, h], 1)))
    reset = torch.sigmoid(gate("reset_gate", torch.cat([x, h], 1)))
    out = torch.tanh(gate("out_gate", torch.cat([x, h * reset], 1)))
    return h * (1 - update) + out * update


def test_the_released_layout_loads_tensor_by_tensor_where_the_default_graph_consumes_it(tmp_path: Path) -> None:
    reference = reference_state()
    path = tmp_path / "new-checkpoint.pth.tar"
    torch.save({"state_dict": reference, "epoch": 600}, path)
    imported = ckpt.import_reference(path)

    model = MultimodalGraph(method_config("compass", width=1.0))
    missing, unexpected = model.load_state_dict(imported, strict=False)
    assert not unexpected
    assert all(k.startswith(("encoders.depth.", "project.", "predict.")) for k in missing)
    ours = model.state_dict()
    placed = {"backbone_rgb.": "encoders.rgb.", "backbone_flow.": "encoders.flow.",
              "agg_f_flow.": "aggregate.agg_f.", "agg_b_flow.": "aggregate.agg_b."}
    checked = 0
    for key, value in reference.items():
        prefix = next((p for p in placed if key.startswith(p)), None)
        if prefix is None:
            continue
        target = placed[prefix] + key[len(prefix):]
        assert ours[target].shape == value.shape, key
        assert torch.equal(ours[target], value), key
        checked += 1
    assert checked == len(reference) - 1

    # The default graph feeds G the ReLU'd flow features, as the released VO code feeds
    # agg_f_flow: the imported GRU computes there what it computed in the reference.
    model.eval()
    flow = torch.randn(2, 2, 1, 64, 64)
    with torch.no_grad():
        feat = F.relu(model.encoders["flow"](flow)).mean(dim=2)  # (B, 256, 2, 2)
        _, h = model.aggregate.agg_f(feat.unsqueeze(1))
        assert torch.allclose(h[:, -1], gru_step(reference, "agg_f_flow.", feat), atol=1e-5)
        _, h = model.aggregate.agg_b(feat.unsqueeze(1))
        assert torch.allclose(h[:, -1], gru_step(reference, "agg_b_flow.", feat), atol=1e-5)


def test_a_file_without_reference_keys_is_refused_with_its_name(tmp_path: Path) -> None:
    torch.save({"state_dict": {"other.w": torch.zeros(1)}}, tmp_path / "bad.pth.tar")
    with pytest.raises(ValueError, match="bad.pth.tar"):
        ckpt.import_reference(tmp_path / "bad.pth.tar")
