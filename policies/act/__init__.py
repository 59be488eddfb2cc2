"""ACT (Action Chunking with Transformers): :mod:`policies.act.model`."""
