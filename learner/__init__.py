"""The learner: builds the human/autonomous training mixture from the store's episodes, trains
(Diffusion Policy, ACT or IDQL: policies.algorithms) and writes checkpoints that actors hot-swap.

* :mod:`learner.dataset` — training windows with Diffusion Policy's padding; episode selection;
* :mod:`learner.transitions` — chunk transitions (sparse success rewards, terminals) for IDQL;
* :mod:`learner.sampler` — per-source mixture weights, plain aggregation, per-sample weights;
* :mod:`learner.train` — the training loop (scratch / finetune / pretrain_finetune), resumable;
* :mod:`learner.train_cli` — ``autoil train`` (offline, on a directory of episode files);
* :mod:`learner.service` — ``autoil learner``: train requests over the bus, episodes fetched from
  the store with filter F applied by the success tags, checkpoints uploaded and announced.

Offline ``autoil train`` applies filter F with each episode's own ``env_success`` (simulator
ground truth); TODO(#8): let it read the success tags from a store root's index as well.
"""
