"""The learner role: PPO on the actors' chunks, weights back to them.

``process`` (the role: set-up, resume, one turn of its loop; the harness turns it), ``intake`` (what a chunk is worth:
duplicates, stale samples), ``exchange`` (chunks in, acks and weights out, on Zenoh),
``ppo`` (the update), ``metrics`` and ``tracking`` (metrics.csv, TensorBoard, W&B),
``checkpoint`` (the format, and ``load_policy`` for evaluation). The policy network is
``protocol.policy``'s: the actors build the same one for the weights they receive.
"""
