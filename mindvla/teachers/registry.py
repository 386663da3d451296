"""Which teacher fills each slot: ``load_teachers`` turns the ``supervise build`` flags into a TeacherSet.

``--vggt PATH --vae PATH --clip PATH --sam3 PATH --parser qwen:PATH``: a slot left out gets its embedded
default (VGGT, VAE: see ``defaults.py``) or ``None`` (CLIP, SAM 3, parser: supervision building then uses
its own ranking/segmentation/parsing); a path that does not load raises a one-line ``TeacherLoadError``
naming the path and what failed. ``TeacherSet.names`` says what produced the supervision (meta.json).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mindvla.teachers.defaults import AreaPoolLatents, GeometryDescriptors
from mindvla.teachers.vggt import TeacherLoadError


@dataclass
class TeacherSet:
    """The loaded teachers; ``clip``/``sam3``/``parser`` are None when not given."""

    vggt: Any  # .canonical(rgb, depth, mask) -> [J, D]; .frames(frames, depth, mask) -> [N, J, D]
    vae: Any  # .encode_views(rgb, mask) -> [3, C, h, w]
    clip: Any = None  # .similarity(crops, phrases) -> [N, P]
    sam3: Any = None  # .segment(frame, prompts, threshold) -> [(mask, score, prompt)]
    parser: Any = None  # .parse(instruction) -> [target, ...]; .roles(instruction) -> Roles (targets, destinations)
    names: dict[str, str] = field(default_factory=dict)  # slot -> "default:..." or "<kind>:<path>"


# what each slot's teacher is, for a reader: the embedded defaults are stand-ins, not the networks they replace
SLOT_NETWORKS = {"vggt": "VGGT", "vae": "SD-VAE", "clip": "CLIP", "sam3": "SAM 3", "parser": "Qwen3-VL"}


def teacher_label(slot: str, name: str) -> str:
    """``vggt = `default:geom-descriptors-v1` (embedded geometric stand-in, not VGGT weights)``, or the loaded
    weights' name: what produced a slot's output, plainly, for tables, audits and run metadata."""
    if name.startswith("default:"):
        return f"{slot} = `{name}` (embedded geometric stand-in, not {SLOT_NETWORKS.get(slot, slot)} weights)"
    return f"{slot} = `{name}`"


def teacher_labels(names: dict[str, str] | None) -> str:
    """Every slot's ``teacher_label``, comma-separated ("unknown" without names)."""
    return ", ".join(teacher_label(k, v) for k, v in (names or {}).items()) or "unknown"


def load_teachers(vggt: str | None = None, vae: str | None = None, clip: str | None = None,
                  sam3: str | None = None, parser: str | None = None, device: str = "cpu",
                  teacher_layers: Sequence[int] = (4, 11, 17, 23), latent_grid: int = 28) -> TeacherSet:
    """Load every requested teacher (None -> embedded default or absent); fail early, one line per error.

    ``parser`` is ``"qwen:PATH"`` (a bare PATH is taken as a Qwen3-VL directory too).
    """
    names: dict[str, str] = {}
    if vggt is None:
        vggt_t: Any = GeometryDescriptors(n_levels=len(teacher_layers), dim=2048)
        names["vggt"] = GeometryDescriptors.name
    else:
        from mindvla.teachers.vggt import load_vggt

        vggt_t = load_vggt(vggt, layers=teacher_layers, device=device)
        names["vggt"] = f"vggt:{vggt}"
    if vae is None:
        vae_t: Any = AreaPoolLatents(latent_grid)
        names["vae"] = AreaPoolLatents.name
    else:
        from mindvla.teachers.vae import load_vae

        vae_t = load_vae(vae, latent_grid=latent_grid, device=device)
        names["vae"] = f"sd-vae:{vae}"
    clip_t = sam3_t = parser_t = None
    if clip is not None:
        from mindvla.teachers.clip import load_clip

        clip_t = load_clip(clip, device=device)
        names["clip"] = f"clip:{clip}"
    if sam3 is not None:
        from mindvla.teachers.sam3 import load_sam3

        sam3_t = load_sam3(sam3, device=device)
        names["sam3"] = f"sam3:{sam3}"
    if parser is not None:
        kind, sep, path = parser.partition(":")
        if not sep or (kind != "qwen" and Path(parser).exists()):
            path = parser  # a bare path is a Qwen3-VL directory
        elif kind != "qwen" or not path:
            raise TeacherLoadError(f"--parser {parser}: expected qwen:PATH (a local Qwen3-VL directory)")
        from mindvla.teachers.qwen import load_qwen_parser

        parser_t = load_qwen_parser(path, device=device)
        names["parser"] = f"qwen:{path}"
    return TeacherSet(vggt=vggt_t, vae=vae_t, clip=clip_t, sam3=sam3_t, parser=parser_t, names=names)
