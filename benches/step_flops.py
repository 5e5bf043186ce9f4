"""FLOPs of the `--scale gpu`'s steps, counted (not timed): a COMPASS pretraining step at the
paper preset (128x128, width 1.0, 4 blocks, RGB + depth + flow) and a 224x224 racing fine-tuning
step (2-frame clips through the RGB encoder), forward and backward, with
``torch.utils.flop_counter``. What the README's estimate of a GPU run's length starts from:

    python benches/step_flops.py

Counted at a small batch on the CPU and scaled to the scale's batch (the counts are linear in
the batch but for the contrastive score matrices, a negligible part).
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import torch
from torch.utils.flop_counter import FlopCounterMode

from compass.config import PRESET_CONFIGS
from compass.data.loader import TorchClipLoader, open_dataset
from compass.models.encoders import create_encoder
from compass.models.graph import MultimodalGraph
from compass.pretrain import graph_config
from compass.synth.tartanair import default_dataset


def counted(step: object) -> float:
    """FLOPs of calling `step` (forward and backward)."""
    with FlopCounterMode(display=False) as counter:
        step()  # type: ignore[operator]
    return float(counter.get_total_flops())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=int, default=2, help="clips counted (default 2; the result is scaled to the scale's batch)")
    args = p.parse_args()

    cfg = PRESET_CONFIGS["paper"]
    loader_cfg = replace(cfg.data.loader, batch_size=args.batch, modalities=("rgb", "depth", "flow"), num_threads=2)
    loader = TorchClipLoader(open_dataset(default_dataset(), modalities=list(loader_cfg.modalities)), loader_cfg)
    try:
        batch = next(iter(loader))
    finally:
        loader.close()
    net = MultimodalGraph(graph_config(cfg))
    pre = counted(lambda: net(batch)["loss"].backward()) / args.batch
    scale_batch = cfg.data.loader.batch_size
    print(f"pretraining step (paper preset, {loader_cfg.size[0]}x{loader_cfg.size[1]}, width {cfg.width}): "
          f"{pre / 1e9:.1f} GFLOP a clip, {pre * scale_batch / 1e12:.2f} TFLOP a step of {scale_batch}")

    encoder = create_encoder("resnet18_2d3d", "rgb", width=1.0)
    clips = torch.randn(args.batch, 3, 2, 224, 224)
    fine = counted(lambda: encoder(clips).mean().backward()) / args.batch
    print(f"fine-tuning (racing, 224x224, 2-frame clips, width 1.0): {fine / 1e9:.1f} GFLOP a clip")


if __name__ == "__main__":
    main()
