"""Scripted LIBERO experts driven by each task's BDDL goal, using privileged simulator state.

``LiberoExpert(env)`` turns the goal predicates of ``env`` (a ``LiberoEnv``) into primitives, in the
goal's order: ``(On|In obj target)`` -> [open the drawer if target is a closed drawer] pick(obj) +
place(obj, target) (push(obj, region) for plates on table regions); ``(Open|Close drawer_region |
microwave)`` -> pull/push the drawer handle or door; ``(Turnon|Turnoff stove)`` -> grasp the knob and
twist. Each primitive is a waypoint controller on OSC_POSE deltas (approach above, descend, grasp,
lift, move, lower, release, retreat) with the grasp yaw taken from the object's geometry; waypoints
and actions get seeded noise so demos differ. Feedback comes from the simulator (object poses, joint
states, predicates), never from images.

``expert_table`` measures success per task with cameras off and writes the Markdown table committed
as ``results/experts_libero.md`` (``python -m mindvla.sims.experts --help``).

Parts: ``common.py`` (settings, rotations), ``scene.py`` (privileged geometry), ``motion.py`` (waypoint
control), ``grasp.py`` (pick, place, push), ``articulated.py`` (drawers, doors, knobs), ``libero.py`` (the
expert: goal order and plan), ``table.py`` (the expert table).
"""

from __future__ import annotations

from mindvla.sims.experts.common import ExpertConfig
from mindvla.sims.experts.libero import LiberoExpert
from mindvla.sims.experts.table import expert_table, run_episode, write_table

__all__ = ["ExpertConfig", "LiberoExpert", "expert_table", "run_episode", "write_table"]
