"""The names a user types and a CSV holds, in one place (issue 7).

The scene parser validates against these, the CLI offers them, the timings
CSV and the report use the phase names, and the tests import them: a new
mode, exchange, traversal, compositor or phase is added here once.
"""

from __future__ import annotations

# render.shading (MODEL.md 5)
SHADING_MODES = ("none", "shadow", "exact", "phong")
# render.kernel: one ray per work item, eight in float8 lanes, or one in spans
# of samples vectorised along the ray (cl/render.cl)
RENDER_KERNELS = ("auto", "ray", "lanes", "spans")
# the modes render_lanes and render_spans are built for (with the view
# table or the exact transfer function)
LANES_SHADING = ("none", "shadow", "phong")
SPANS_SHADING = ("none", "shadow", "phong")
# shadow.exchange (paper 3.2.2): the paper's, its reviewer's, and ours
EXCHANGE_MODES = ("allreduce", "allgather", "exit-faces")
# shadow.traversal (paper 3.2.3)
TRAVERSALS = ("all-domains", "block-walk")
# shadow.method: how the local phase fills a rank's shadow grid (paper 3.2.1)
SHADOW_METHODS = ("march", "sweep")
# composite.method (paper 3.3.2)
COMPOSITORS = ("direct-send", "binary-swap", "radix-k")

# Timed phases, in the order a frame runs them (timings CSV `phase`).
SHADOW_PHASES = ("shadow.local", "shadow.exchange", "shadow.global")
SETUP_PHASES = ("build", "load", *SHADOW_PHASES)
FRAME_PHASES = ("render", "composite", "write", "total")
PHASES = (*SETUP_PHASES[:2], *SHADOW_PHASES, *FRAME_PHASES)
