"""Offline datasets by D4RL's recipe: SB3 behaviour policies, collection into
Minari datasets, and loading with a ``pomdp_envs`` mask."""
