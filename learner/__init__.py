"""Optimisation: the PPO update, the policy network, the learner process."""
