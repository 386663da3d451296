"""Instruction-aware supervision (``mindvla supervise``): instruction → ordered targets → manipulated
instances → target geometry → canonical views → teacher features → per-step active target.

    parse.py        rule-based English instruction parser (``parse_targets``)
    candidates.py   candidate instances per demo: recorded segmentation (default) or SAM 3
    rank.py         fixed-weight ranking: semantic (CLIP or lexical), segmentation, motion
    reconstruct.py  target meshes: sim-mesh (rebuilt scene) or rgbd-fusion (masked depth, convex hull);
                    SAM 3D Objects is not available here and not implemented
    canonical.py    centre / unit sphere / principal axes / three orthographic views (numpy z-buffer)
    assign.py       grasp and push stages → m_t; phase-consistency check
    dynamic.py      dynamic-region masks for L_dyn
    build.py        ``build_supervision``: the whole pipeline, audit, rerun recording
    store.py        the on-disk cache that training reads (SupervisionStore / SupervisionWriter)
"""
