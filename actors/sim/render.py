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

import hashlib
import re
from typing import Any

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


# What ``mjr_makeContext`` builds a context from: textures, meshes, height fields, skins and
# flexes (uploaded to GL), the visual settings (offscreen size, quality, fog and shadow scales)
# and the model's extent (fog and shadow ranges). Everything else is read per frame.
_ASSET_PREFIXES = ("tex_", "mesh_", "hfield_", "skin_", "flex_")
_ASSET_COUNTS = ("ntex", "ntexdata", "nmesh", "nmeshvert", "nmeshface", "nhfield", "nskin", "nflex")


def render_assets_key(model: Any) -> str:
    """A digest of everything in ``model`` (a ``mujoco.MjModel`` or robosuite's wrapper) that a
    MuJoCo render context is made from: two models with the same key render with one context."""
    m = getattr(model, "_model", model)
    h = hashlib.blake2b(digest_size=16)
    for name in sorted(dir(m)):
        if name.startswith(_ASSET_PREFIXES) or name in _ASSET_COUNTS:
            value = getattr(m, name)
            h.update(name.encode())
            h.update(
                np.ascontiguousarray(value).data
                if isinstance(value, np.ndarray)
                else repr(value).encode()
            )
    for part in ("global_", "quality", "headlight", "map", "scale", "rgba"):
        struct = getattr(m.vis, part)
        for field in sorted(f for f in dir(struct) if not f.startswith("_")):
            h.update(f"{part}.{field}={np.asarray(getattr(struct, field)).tolist()}".encode())
    h.update(f"extent={m.stat.extent} center={np.asarray(m.stat.center).tolist()}".encode())
    return h.hexdigest()


class RenderContextKeeper:
    """Keeps one robosuite env's offscreen render context across hard resets.

    A hard reset builds a new sim, and robosuite a new render context for it: ~1 s of CPU per
    episode on llvmpipe (MuJoCo uploads every mesh and ~20 MB of textures again), though Lift's
    cube-size draw changes nothing a context holds. When the new model's ``render_assets_key`` is
    the old one's, the old context (GL context, MuJoCo context, offscreen buffer) is bound to the
    new sim with a new scene; otherwise it is freed (``release_render_context``) and robosuite
    makes a new one. Installed by ``RobosuiteCell``; ``track`` after each reset.
    """

    def __init__(self, env: Any):
        self.env = env
        self.ctx: Any = None
        self.key: str | None = None
        self.reused = 0
        """Hard resets that kept the context."""
        original = env._initialize_sim

        def initialize_sim(xml_string: str | None = None) -> None:
            original(xml_string)
            self._rebind(env.sim)

        env._initialize_sim = initialize_sim

    def track(self) -> None:
        """Note the env's current context (call after every reset, once it is set up)."""
        sim = self.env.sim
        ctx = sim._render_context_offscreen if sim is not None else None
        if ctx is not None and ctx is not self.ctx:
            self.ctx, self.key = ctx, render_assets_key(sim.model)

    def _rebind(self, sim: Any) -> None:
        ctx, self.ctx = self.ctx, None
        if ctx is None:
            return
        if self.key != render_assets_key(sim.model):
            release_render_context(ctx)
            return
        ctx.gl_ctx.make_current()
        ctx.sim, ctx.model, ctx.data = sim, sim.model, sim.data
        ctx.scn = mujoco.MjvScene(sim.model._model, maxgeom=ctx.scn.maxgeom)
        sim.add_render_context(ctx)
        self.ctx = ctx
        self.reused += 1

    def release(self) -> None:
        """Free the kept context (the env is being closed)."""
        ctx, self.ctx = self.ctx, None
        release_render_context(ctx)
