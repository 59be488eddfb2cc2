"""The policy classes autoil trains and runs, by ``[policy] algorithm``.

``diffusion`` (the default: Diffusion Policy, :mod:`policies.diffusion`), ``act`` (ACT,
:mod:`policies.act`) and ``idql`` (IDQL: a Diffusion Policy actor ranked by an IQL critic,
:mod:`policies.idql`; its config subclasses Diffusion Policy's, so a config's class is matched
exactly, not by isinstance). Each has a config dataclass (the rest of the ``[policy]`` table)
and a module with ``ALGORITHM``, ``config``, ``spec``, ``model``, ``normalizer``,
``normalized_keys``, ``compute_loss(batch)`` and ``predict_action(obs, generator, sampler,
num_inference_steps)``; optionally ``NEEDS_TRANSITIONS = True`` (the learner adds
``WindowDataset.transition_batch`` to every batch) and ``after_step()`` (the learner calls it
after every optimizer step: IDQL's target networks). The checkpoint header records the
algorithm; loading builds the class it names.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

ALGORITHMS = ("diffusion", "act", "idql")


def classes(algorithm: str) -> tuple[type, type]:
    """(config class, policy class) of ``algorithm``; ValueError naming the known ones."""
    if algorithm == "diffusion":
        from policies.diffusion.policy import DiffusionConfig, DiffusionPolicy

        return DiffusionConfig, DiffusionPolicy
    if algorithm == "act":
        from policies.act.policy import ACTConfig, ACTPolicy

        return ACTConfig, ACTPolicy
    if algorithm == "idql":
        from policies.idql.policy import IDQLConfig, IDQLPolicy

        return IDQLConfig, IDQLPolicy
    raise ValueError(f"unknown policy algorithm {algorithm!r} (known: {', '.join(ALGORITHMS)})")


def algorithm_of(config: Any) -> str:
    """The algorithm a ``[policy]`` config object belongs to."""
    for name in ALGORITHMS:
        if type(config) is classes(name)[0]:
            return name
    raise TypeError(f"{type(config).__name__} is no policy config")


def set_inference(policy: Any, overrides: Mapping[str, str]) -> None:
    """Replace inference-time fields of a loaded policy's config (``autoil eval --set K=V``):
    only those its class names in ``INFERENCE_KEYS`` (IDQL: num_samples, selection,
    temperature); each value is parsed as the field's current type and the new config is
    validated as a fresh one. ValueError for any other key, naming the allowed ones."""
    import dataclasses

    allowed = tuple(getattr(type(policy), "INFERENCE_KEYS", ()))
    algorithm = getattr(type(policy), "ALGORITHM", type(policy).__name__)
    changes: dict[str, object] = {}
    for key, text in overrides.items():
        if key not in allowed:
            raise ValueError(
                f"{key!r} cannot be set at inference for algorithm {algorithm!r} "
                f"(settable: {', '.join(allowed) or 'none'})"
            )
        current = getattr(policy.config, key)
        try:
            changes[key] = type(current)(text)
        except ValueError as exc:
            raise ValueError(f"{key}={text!r} is not a valid {type(current).__name__}") from exc
    if changes:
        policy.config = dataclasses.replace(policy.config, **changes)
