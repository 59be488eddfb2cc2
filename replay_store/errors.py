"""The store's refusals: a :class:`bus.errors.MessageError` with a chosen stable ``code``.

Raised from a queryable handler, :class:`bus.session.Bus` counts it and answers the querier with an
``ErrorReply`` of that code. Codes: ``busy`` (transient: retry later), ``not_found``, ``conflict``
(differs from what is stored), ``out_of_order``, ``sha256`` (hash mismatch), ``io`` (disk error:
retry later), ``bad_request``, ``unauthorized`` (a checkpoint upload the learner did not sign).
"""

from __future__ import annotations

from bus.errors import MessageError


class StoreError(MessageError):
    """A request the store refuses; ``code`` says why (see the module docstring)."""

    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code = code
