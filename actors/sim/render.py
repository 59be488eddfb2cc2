"""Cheap offscreen rendering for robosuite cameras.

Default robosuite offscreen rendering spends most of its ~30-45 ms per frame on a 4096x4096 shadow
map, 4x multisampling and reflections (STACK.md). ``apply_cheap_render`` turns those three off on
one sim: about 4x faster, visually the same at 84x84. It must be called again whenever the env
builds a new sim (every hard reset), which ``RobosuiteCell`` does.

Shadow-map size and sample count are baked into the GL context when it is made, and making one
costs ~1.8 s of CPU here (llvmpipe: MuJoCo uploads the Panda's 182k faces). ``cheap_render_xml``,
an XML processor of the env (``set_xml_processor``), puts them into the model robosuite compiles,
so the context of every sim it builds later is cheap from the start; only a sim made before
(the one ``robosuite.make`` builds) has its context rebuilt. The env's own model XML (the one
saved with initial states) is unchanged: the processor edits only what is compiled.
"""

from __future__ import annotations

from typing import Any

import re

import mujoco
import numpy as np

_CHEAP_QUALITY = '<quality shadowsize="0" offsamples="0" />'


def cheap_render_xml(xml: str) -> str:
    """``xml`` with no shadow map and no multisampling in ``<visual>`` (an XML processor)."""
    if "<quality" in xml:  # the model sets its own: apply_cheap_render rebuilds the context
        return xml
    out, n = re.subn(r"<visual\s*>", "<visual>" + _CHEAP_QUALITY, xml, count=1)
    if n == 0:
        out, n = re.subn(r"</mujoco>\s*$", f"<visual>{_CHEAP_QUALITY}</visual></mujoco>", xml)
    return out if n else xml


def apply_cheap_render(sim: Any) -> None:
    """No shadows, no multisampling, no reflections on ``sim``'s offscreen render context (its
    context is rebuilt only when ``sim`` was not compiled through ``cheap_render_xml``).

    ``sim`` is a robosuite ``MjSim``. Physics is untouched.
    """
    quality = sim.model.vis.quality
    rebuild = quality.shadowsize != 0 or quality.offsamples != 0
    quality.shadowsize = 0
    quality.offsamples = 0
    ctx = sim._render_context_offscreen
    if ctx is None:
        return
    ctx.gl_ctx.make_current()  # robosuite renders into whichever context is current
    if rebuild:
        ctx.con.free()
        ctx._set_mujoco_context_and_buffers()
    ctx.scn.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    ctx.scn.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0


def release_render_context(ctx: Any) -> None:
    """Free an offscreen render context's MuJoCo and GL resources now, with it current (before
    a hard reset drops its sim); it must not be used afterwards. None: nothing to free."""
    if ctx is None:
        return
    try:
        ctx.gl_ctx.make_current()
        ctx.con.free()
        ctx.gl_ctx.free()
    except Exception:  # already freed, or the GL library is shutting down
        pass


def upright(image: np.ndarray) -> np.ndarray:
    """robosuite's OpenGL-convention (H,W,C) image, bottom row first -> (H,W,C) uint8, top first."""
    return np.ascontiguousarray(image[::-1], dtype=np.uint8)
