"""Rollout actors: cells (robosuite sim, real robots), demonstrators, the actor process."""
