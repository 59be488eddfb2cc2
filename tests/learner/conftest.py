"""Tiny CPU models run fastest single-threaded on a shared 2-core machine."""

from tests.policies.conftest import one_torch_thread  # noqa: F401 - the same autouse fixture
