"""Cheap offscreen rendering for robosuite cameras.

Default robosuite offscreen rendering spends most of its ~30-45 ms per frame on a 4096x4096 shadow
map, 4x multisampling and reflections (STACK.md). ``apply_cheap_render`` turns those three off on
one sim: about 4x faster, visually the same at 84x84. It must be called again whenever the env
builds a new sim (every hard reset), which ``RobosuiteCell`` does.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np


def apply_cheap_render(sim: Any) -> None:
    """No shadows, no multisampling, no reflections on ``sim``'s offscreen render context.

    ``sim`` is a robosuite ``MjSim``. Shadow-map size and sample count are baked into the GL
    context when it is made, so an existing context is rebuilt (a few ms). Physics is untouched.
    """
    quality = sim.model.vis.quality
    quality.shadowsize = 0
    quality.offsamples = 0
    ctx = sim._render_context_offscreen
    if ctx is None:
        return
    ctx.gl_ctx.make_current()
    ctx.con.free()
    ctx._set_mujoco_context_and_buffers()
    ctx.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0


def release_render_context(ctx: Any) -> None:
    """Free an offscreen render context's MuJoCo and GL resources now (before a hard reset
    drops its sim); it must not be used afterwards."""
    try:
        ctx.con.free()
        ctx.gl_ctx.free()
    except Exception:  # already freed, or the GL library is shutting down
        pass


def upright(image: np.ndarray) -> np.ndarray:
    """robosuite's OpenGL-convention (H,W,C) image, bottom row first -> (H,W,C) uint8, top first."""
    return np.ascontiguousarray(image[::-1], dtype=np.uint8)
