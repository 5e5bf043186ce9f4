"""The built-in world: synthetic data in TartanAir's own format, generated on any machine.

``python -m compass.synth tartanair --out DIR`` writes RGB, depth, optical flow (with
TartanAir's mask), segmentation and poses for every environment and difficulty; the pixels
come from the native ray caster (``compass._loader.synth_*``), so depth, flow and poses are
geometrically exact. :func:`default_dataset` is the set that commands use when given no data.
"""

from compass.synth.tartanair import TartanAirSpec, default_dataset, default_root, write_tartanair

__all__ = ["TartanAirSpec", "default_dataset", "default_root", "write_tartanair"]
