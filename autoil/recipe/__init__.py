"""The recipe conductor behind ``autoil run``: stages, their state on disk, resume.

Modules: :mod:`~autoil.recipe.config` (the ``[recipe]`` table, ``DIR/state.json``),
:mod:`~autoil.recipe.procs` (child processes and their logs), :mod:`~autoil.recipe.conductor`
(services, cells, the stage loop), :mod:`~autoil.recipe.stages` (what each stage does),
:mod:`~autoil.recipe.strategies` (the study's strategies' stages), :mod:`~autoil.recipe.keys`
(stage keys and snapshots for grids).

The recipe (DESIGN.md) as stages, run in order; each finished stage is written to
``DIR/state.json`` (atomically) with what it produced, so a killed run resumes after its last
finished stage (``--resume``):

* ``human`` - N_H human demonstrations (``recipe.human``: the scripted demonstrator on the run's
  own cells, or a robomimic file imported over the bus); round 0, ``source = human``;
* ``train-0`` - algorithm A (``[train]``, ``mode = scratch``) on the human demonstrations;
* ``eval-0`` - the policy on ``eval_trials`` seeded trials (trial i starts from seed
  ``eval_seed + i``, the same starts for every policy), rolled out by the run's cells with the
  version pinned and stored as ``source = evaluation``; success = the simulator's ground truth;
* for i in 1..M: ``collect-i`` (N_A rollouts of pi_{i-1}, tagged by the success service; the
  filter F keeps the successes by default), ``guide-i`` (with ``recipe.guided``: failure-guided
  or random extra episodes), ``ensemble-i`` (with ``recipe.novelty``: the ensemble that weights
  round i), ``train-i`` (algorithm B: ``train_mode`` on the human demos plus the kept rollouts
  of round i, or of rounds 1..i with ``autonomous_data = "all"``, mixed as ``[data]`` says),
  ``eval-i`` (on rho_0, and on every ``recipe.eval_variants`` variant).

Every collection stage runs the run's K cells (``autoil actor`` processes) through the reset
service (``recipe.resets``): a fresh ``autoil reset`` per stage, its accounting file kept in the
stage's directory for the effort account. A stage interrupted half-way is redone on resume, but
episodes it already committed count: collection only adds what is missing, and an evaluation
keeps the first rollout per seed.

Services (store, success, learner) run for the whole run as local processes (``LocalServices``)
on a loopback peer network, or are already running elsewhere (``--connect``: only the cells run
here). Every service's output goes to ``DIR/logs/<name>.log``; a service that dies stops the run
with the log to read and what to do.
"""

from autoil.recipe.conductor import Conductor
from autoil.recipe.config import RecipeConfig, RecipeError, RunState
from autoil.recipe.procs import say

__all__ = ["Conductor", "RecipeConfig", "RecipeError", "RunState", "say"]
