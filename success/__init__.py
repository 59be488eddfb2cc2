"""Success detection (issue 6): tags every committed episode, audits detectors, watches rates.

- ``autoil success`` (:mod:`success.service`): committed event -> fetch over the bus -> the task's
  detector -> ``Tag`` on ``tags/{id}``; ``error`` tags for episodes it cannot judge; rolling
  rates (``Telemetry``) and ``StationarityAlarm`` s (:mod:`success.stationarity`).
- Detectors (:mod:`success.detectors`): ``env`` (simulator ground truth), ``pixel`` (the study's
  scripted colour-region + gripper rule), ``classifier`` (a tiny CNN trained by ``autoil success
  train``), ``human`` (labels given with ``autoil label``).
- Offline tools over a store root's files (:mod:`success.store_root`): ``autoil success train``,
  ``autoil success audit``, ``autoil label``; on the bus: ``autoil success status``.

No service package is imported: episodes come over the bus (``bus.blobs.fetch_blob``) or from
the store root's files.
"""
