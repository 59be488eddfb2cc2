"""Live telemetry: best-effort samples on ``telemetry/{scope}/{stream}`` and their Rerun bridge.

Every service publishes ``bus.messages.Telemetry`` through a :class:`telemetry.publisher.
TelemetryPublisher` (bounded queue, background thread, counted drops: it never blocks the loop
that calls it). ``scope`` is a cell id for per-cell streams (an actor's frames and path, the
reset service's plans for that cell) and the service's node id otherwise.

Streams and what they carry (``scalars`` / ``arrays`` / ``text``):

===================  ==========  =================================================================
stream               scope       content
===================  ==========  =================================================================
``camera``           cell        arrays ``<camera>.jpg`` (JPEG bytes) or ``<camera>`` (H,W,3) uint8
``step``             cell        arrays ``eef_pos`` (3,), ``eef_quat`` (4,) x,y,z,w, ``action``
                                 (Da,); scalars ``step``
``episode``          cell        end of an episode: scalars ``success`` (0/1, -1 unknown),
                                 ``n_steps``, ``wall_s``, ``steps_per_s``; arrays ``eef_path``
                                 (n,3) float32; text = episode id
``policy``           cell        text = policy version (at every episode start)
``spool``            cell        scalars ``backlog_episodes``, ``backlog_bytes`` (1 Hz)
``store``            store id    scalars ``episodes``, ``size_bytes``, ``pending``,
                                 ``ingest_episodes_per_s``, ``ingest_bytes_per_s``, ``tags`` (1 Hz)
``success_rates``    success id  scalars ``<scope>/<id>/<policy>/rate`` and ``.../n``
``tags``             success id  per tag: scalars ``success``, ``score``, ``latency_s``;
                                 text = ``<episode_id> <cell> <label>``
``alarms``           success id  per alarm change: scalars ``z``, ``active``; text = what
``reset``            cell        plan sent (text, scalars ``attempt``) / result seen (scalars
                                 ``ok``, ``verified``, ``duration_s``)
``operator``         reset id    scalars ``open_requests``; text = the newest request
``train``            learner id  scalars ``losses/train``, ``charts/lr``, ``charts/step``,
                                 ``timing/samples_per_s``
``learner``          learner id  text = state (``idle``, ``training <request>``, ``announced V``);
                                 scalars ``checkpoint_step``, ``round`` on announcements
``telemetry``        any         the publisher's own counters: ``sent``, ``dropped``,
                                 ``rate_limited``, ``errors`` (every 5 s)
===================  ==========  =================================================================
"""
