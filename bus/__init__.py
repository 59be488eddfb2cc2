"""The wire contract every autoil service shares.

Message dataclasses (:mod:`bus.messages`), their msgpack codec (:mod:`bus.codec`), the key
expressions (:mod:`bus.keys`, the only place key strings are spelled), configuration loading
(:mod:`bus.config`), the Zenoh session wrapper (:mod:`bus.session`) and liveliness with an
application heartbeat (:mod:`bus.liveness`).

This package imports no other autoil package and no torch.
"""
