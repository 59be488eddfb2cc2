"""Fleet telemetry -> one Rerun recording. Entity paths mirror the bus keys.

``autoil/{fleet}/telemetry/{scope}/{stream}`` becomes the entity subtree
``/telemetry/{scope}/{stream}``:

- every scalar ``k`` -> ``Scalars`` at ``.../{stream}/{k}`` (``k`` may hold ``/``: sub-entities);
- array ``<cam>.jpg`` -> ``EncodedImage`` at ``.../camera/<cam>``; (H,W,3|1) uint8 -> ``Image``;
- (n,3) float arrays (``eef_path``) -> ``LineStrips3D``; ``eef_pos`` -> ``Points3D`` plus the
  live trail ``.../step/eef_trail`` (cleared when the cell's ``episode`` sample arrives), and
  with ``eef_quat`` a ``Transform3D`` with axes at ``.../step/eef``; other 1-D arrays -> one
  ``Scalars`` entity with one series per element (e.g. ``action``);
- ``text`` -> ``TextLog`` at ``.../{stream}`` when it changed.

``CellStatus`` on ``reset/{cell}/status`` becomes a ``TextLog`` at ``/reset/{cell}/status``.
Time: the timeline ``wall_time`` is the bridge's receive time (clocks of other machines do not
matter). Zenoh handlers only enqueue (bounded, drops counted); :meth:`RerunBridge.pump` logs on
the caller's thread and re-sends the blueprint when new cells or services appear.
"""

from __future__ import annotations

import collections
import logging
import queue
import time
from typing import Any

import numpy as np
import rerun as rr

from bus.messages import CellStatus, Telemetry
from telemetry.blueprint import FleetLayout, fleet_blueprint

log = logging.getLogger("autoil.viewer")
CELL_STREAMS = frozenset({"camera", "step", "episode", "policy", "spool"})
_ROLE_OF_STREAM = {
    "success_rates": "success",
    "tags": "success",
    "alarms": "success",
    "train": "learners",
    "learner": "learners",
    "store": "stores",
    "operator": "resets",
}


class RerunBridge:
    """Logs what arrives on the bus into ``rec``; ``attach(bus)``, then ``pump()`` in a loop."""

    def __init__(
        self,
        rec: rr.RecordingStream,
        queue_size: int = 20_000,
        trail_len: int = 2000,
        blueprint_every_s: float = 1.0,
    ):
        self.rec = rec
        self.layout = FleetLayout()
        self.logged = self.dropped = self.errors = 0
        self._q: queue.Queue[tuple[float, str, Any]] = queue.Queue(maxsize=queue_size)
        self._trails: dict[str, collections.deque] = {}
        self._texts: dict[str, str] = {}
        self._trail_len = trail_len
        self._sent_layout: tuple | None = None
        self._next_blueprint = 0.0
        self._blueprint_every_s = blueprint_every_s

    def attach(self, bus: Any) -> None:
        bus.subscribe(bus.keys.telemetry_all(), Telemetry, self._enqueue)
        bus.subscribe(bus.keys.cell_status_all(), CellStatus, self._enqueue)

    def _enqueue(self, key: str, msg: Any) -> None:
        try:
            self._q.put_nowait((time.time(), key, msg))
        except queue.Full:
            self.dropped += 1

    def pump(self, timeout_s: float = 0.1) -> int:
        """Log every queued sample (waiting up to ``timeout_s`` for the first); returns how many."""
        n = 0
        try:
            item = self._q.get(timeout=timeout_s)
            while True:
                self._log_one(*item)
                n += 1
                item = self._q.get_nowait()
        except queue.Empty:
            pass
        self._maybe_blueprint()
        return n

    def _log_one(self, t_wall: float, key: str, msg: Any) -> None:
        try:
            self.rec.set_time("wall_time", timestamp=t_wall)
            if isinstance(msg, CellStatus):
                self.layout.cells.setdefault(msg.cell, set())
                self._text(
                    f"reset/{msg.cell}/status",
                    f"{msg.state}" + (f" {msg.episode_id}" if msg.episode_id else ""),
                    force=True,
                )
            else:
                parts = key.split("/")
                self.log_telemetry(parts[-2], parts[-1], msg)
            self.logged += 1
        except Exception as exc:  # one bad sample must not stop the bridge
            self.errors += 1
            log.warning("cannot log %s: %s", key, exc)

    # --- one Telemetry sample --------------------------------------------------------------------
    def log_telemetry(self, scope: str, stream: str, msg: Telemetry) -> None:
        """Log ``msg`` (received on ``telemetry/{scope}/{stream}``) under its entity subtree."""
        self._note(scope, stream, msg)
        root = f"telemetry/{scope}/{stream}"
        if stream == "episode":
            self._trails.pop(scope, None)
        for k, v in msg.scalars.items():
            if not (stream in ("camera", "step") and k == "step"):
                self.rec.log(f"{root}/{k}", rr.Scalars(float(v)))
        arrays = dict(msg.arrays)
        pos, quat = arrays.pop("eef_pos", None), arrays.pop("eef_quat", None)
        if pos is not None:
            self._eef(scope, root, np.asarray(pos, np.float32).reshape(3), quat)
        for name, arr in arrays.items():
            self._array(root, name, np.asarray(arr))
        if msg.text:
            text = msg.text
            if stream == "episode":
                ok = {1.0: "success", 0.0: "failure"}.get(msg.scalars.get("success", -1.0), "?")
                text = f"episode {msg.text} {ok} in {int(msg.scalars.get('n_steps', 0))} steps"
            self._text(root, text, force=stream in ("episode", "tags", "reset", "alarms"))

    def _note(self, scope: str, stream: str, msg: Telemetry) -> None:
        if stream in CELL_STREAMS:
            cams = self.layout.cells.setdefault(scope, set())
            if stream == "camera":
                cams.update(k.removesuffix(".jpg") for k in msg.arrays)
        elif stream in _ROLE_OF_STREAM:
            getattr(self.layout, _ROLE_OF_STREAM[stream]).add(scope)

    def _eef(self, scope: str, root: str, pos: np.ndarray, quat: Any) -> None:
        trail = self._trails.setdefault(scope, collections.deque(maxlen=self._trail_len))
        trail.append(pos)
        self.rec.log(f"{root}/eef_pos", rr.Points3D([pos], radii=0.01))
        if len(trail) > 1:
            self.rec.log(f"{root}/eef_trail", rr.LineStrips3D([np.stack(trail)], radii=0.003))
        if quat is not None:
            q = np.asarray(quat, np.float32).reshape(4)
            self.rec.log(
                f"{root}/eef",
                rr.Transform3D(translation=pos, quaternion=rr.Quaternion(xyzw=q)),
                rr.TransformAxes3D(0.05),
            )

    def _array(self, root: str, name: str, arr: np.ndarray) -> None:
        if name.endswith(".jpg") and arr.dtype == np.uint8 and arr.ndim == 1:
            self.rec.log(
                f"{root}/{name[:-4]}",
                rr.EncodedImage(contents=arr.tobytes(), media_type="image/jpeg"),
            )
        elif arr.dtype == np.uint8 and arr.ndim == 3 and arr.shape[2] in (1, 3, 4):
            self.rec.log(f"{root}/{name}", rr.Image(arr))
        elif arr.ndim == 2 and arr.shape[1] == 3 and arr.dtype.kind == "f":
            if len(arr):
                self.rec.log(f"{root}/{name}", rr.LineStrips3D([arr], radii=0.004))
        elif arr.ndim <= 1 and 0 < arr.size <= 64 and arr.dtype.kind in "fiub":
            self.rec.log(f"{root}/{name}", rr.Scalars(arr.astype(np.float64).reshape(-1)))

    def _text(self, entity: str, text: str, force: bool = False) -> None:
        if force or self._texts.get(entity) != text:
            self._texts[entity] = text
            self.rec.log(entity, rr.TextLog(text))

    def _maybe_blueprint(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now < self._next_blueprint:
            return
        self._next_blueprint = now + self._blueprint_every_s
        key = self.layout.key()
        if key != self._sent_layout:
            self._sent_layout = key
            self.rec.send_blueprint(fleet_blueprint(self.layout))

    def finish(self) -> None:
        """Log what is still queued and send the final blueprint."""
        while self.pump(0.0):
            pass
        self._maybe_blueprint(force=True)
