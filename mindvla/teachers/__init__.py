"""Frozen teachers and perception backends; every one loads from a local path and runs offline.

``registry.load_teachers`` fills the slots: ``vggt`` (``vggt.py``, the VGGT aggregator written here,
official checkpoint keys) and ``vae`` (``vae.py``, diffusers AutoencoderKL), each with an embedded
deterministic default (``defaults.py``) when no weights are given; ``clip`` (``clip.py``), ``sam3``
(``sam3.py``) and ``parser`` (``qwen.py``, Qwen3-VL) are optional. ``tracking.py`` tracks points with
OpenCV Lucas-Kanade.
"""
