"""Experiments over the whole chain: the ablation grid (ablate.py), layer-wise probes (probe.py), scales (bench.py)."""
