"""The policy classes autoil trains and runs, by ``[policy] algorithm``.

``diffusion`` (the default: Diffusion Policy, :mod:`policies.diffusion`) and ``act`` (ACT,
:mod:`policies.act`). Each has a config dataclass (the rest of the ``[policy]`` table) and a
module with ``ALGORITHM``, ``config``, ``spec``, ``model``, ``normalizer``, ``normalized_keys``,
``compute_loss(batch)`` and ``predict_action(obs, generator, sampler, num_inference_steps)``.
The checkpoint header records the algorithm; loading builds the class it names.
"""

from __future__ import annotations

from typing import Any

ALGORITHMS = ("diffusion", "act")


def classes(algorithm: str) -> tuple[type, type]:
    """(config class, policy class) of ``algorithm``; ValueError naming the known ones."""
    if algorithm == "diffusion":
        from policies.diffusion.policy import DiffusionConfig, DiffusionPolicy

        return DiffusionConfig, DiffusionPolicy
    if algorithm == "act":
        from policies.act.policy import ACTConfig, ACTPolicy

        return ACTConfig, ACTPolicy
    raise ValueError(f"unknown policy algorithm {algorithm!r} (known: {', '.join(ALGORITHMS)})")


def algorithm_of(config: Any) -> str:
    """The algorithm a ``[policy]`` config object belongs to."""
    for name in ALGORITHMS:
        if isinstance(config, classes(name)[0]):
            return name
    raise TypeError(f"{type(config).__name__} is no policy config")
